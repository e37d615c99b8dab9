"""`servohil replay LOG`: a recorded run into rerun or back onto a bus.

- `to_rerun`: the controller's log (and the emulator's ground-truth friction, when the
  run directory has it) on the recorded timeline.
- `to_bus`: the frames of one process and one direction, sent with their recorded
  spacing divided by ``speed`` (sleep, then spin the last 300 µs), like canplayer.

Through a model (``replay --through-model``) is the analysis' compare
(`servohil.analysis.compare`), the figures `diagnose` prints.
"""

from __future__ import annotations

import os
import time

import numpy as np

from servohil.errors import ServohilError
from servohil.telemetry import reader
from servohil.telemetry.export import frames

SPIN_S = 3e-4


def _logs(log: str) -> tuple[reader.Log, reader.Log | None]:
    ctl = reader.read(reader.run_file(log, "controller"))
    emu = None
    if os.path.isdir(log) and os.path.exists(os.path.join(log, "emulator.mcap")):
        emu = reader.read(os.path.join(log, "emulator.mcap"))
    return ctl, emu


def to_rerun(log: str, save: str | None = None, connect: str | None = None,
             spawn: bool = False) -> dict:
    from servohil.telemetry.rerun_view import View, stream

    ctl, emu = _logs(log)
    if not any(t.startswith("/controller/axis/") for t in ctl.channels):
        raise ServohilError(f"{ctl.path}: no per-cycle controller signals to show")
    run_id = ctl.meta("run", "run_id", os.path.basename(os.path.dirname(ctl.path)))
    rec = stream("servohil", str(run_id), save=save, connect=connect, spawn=spawn)
    View(rec).send(ctl, emu)
    rec.flush()
    rec.disconnect()
    return {"file": ctl.path, "rrd": save, "cycles": len(ctl[next(
        t for t in ctl.channels if t.startswith("/controller/axis/"))]),
        "truncated": ctl.truncated}


def to_bus(log: str, spec: str, direction: str = "tx", source: str = "controller",
           speed: float = 1.0) -> dict:
    """Send the recorded frames of ``source``'s ``direction`` onto the bus ``spec``."""
    from servohil.protocol.bus import open_bus

    lg = reader.read(reader.run_file(log, source))
    msgs = frames(lg, direction)
    if not msgs:
        raise ServohilError(f"{lg.path}: no {direction} frames to replay")
    bus = open_bus(spec)
    late = []
    span = msgs[-1].timestamp - msgs[0].timestamp
    try:
        t_log0 = msgs[0].timestamp
        t0 = time.perf_counter() + 0.05
        for m in msgs:
            due = t0 + (m.timestamp - t_log0) / speed
            while (left := due - time.perf_counter()) > SPIN_S:
                time.sleep(left - SPIN_S)
            while time.perf_counter() < due:
                pass
            bus.send(m)
            late.append(time.perf_counter() - due)
    finally:
        bus.shutdown()
    lat = np.array(late) * 1e6
    return {"file": lg.path, "frames": len(msgs), "direction": direction, "speed": speed,
            "recorded_s": span, "wall_s": time.perf_counter() - t0,
            "send_late_us": {"p50": float(np.percentile(lat, 50)),
                             "p99": float(np.percentile(lat, 99)), "max": float(lat.max())}}
