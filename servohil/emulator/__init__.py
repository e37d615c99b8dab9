"""The drive-emulator process: two CiA 402 drive nodes, each driving a plant.

- `drive`: one drive node's logic (NMT, SDO, PDO, SYNC, watchdogs, EMCY, its plant), no I/O
- `clock`: plant time per SYNC interval, lockstep or realtime
- `events`: the per-node event log (summary now, MCAP later)
- `process`: the single-threaded bus loop that routes frames to the nodes
- `main`: the `servohil emulate` command
"""
