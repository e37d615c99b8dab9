"""The drive-emulator process: two CiA 402 drive nodes, each driving a plant."""
