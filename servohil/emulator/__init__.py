"""The drive-emulator process: CiA 402 drive nodes, each driving a plant axis.

- `process`: the single-threaded bus loop that routes frames to the nodes;
- `drive`: one drive node, composed of services on the node (no I/O):
  `node` (outbox, NMT slave), the SDO server (`protocol.sdo`), `pdo_service`,
  `heartbeat`, `watchdogs`, `emcy_producer`, `cia402_device`, `plant_axis`, and `units`
  between the plant's SI and the dictionary's units;
- `dictionary`: which EDS a drive runs on, the checks, what the emulator stores in it;
- `clock`: plant time per SYNC interval, lockstep or realtime;
- `events`: the per-node event log;
- `faults`: the faults the loop injects.
"""
