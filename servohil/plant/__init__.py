"""The physics of one ball-screw axis, shared by emulator, controller design and analysis."""
