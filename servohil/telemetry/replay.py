"""`servohil replay LOG`: a recorded run into rerun, back onto a bus, or through a model.

- `to_rerun`: the controller's log (and the emulator's ground-truth friction, when the
  run directory has it) on the recorded timeline.
- `to_bus`: the frames of one process and one direction, sent with their recorded
  spacing divided by ``speed`` (sleep, then spin the last 300 µs), like canplayer.
- `through_model`: the model's plants driven with the recorded torque commands, as
  the emulator would (the command of cycle k, per mille of the model's rated torque,
  clamped to its max torque, acts from the SYNC after it was computed for one period);
  measured vs model position: fit % (100·(1 − ‖y − ŷ‖/‖y − ȳ‖)), RMS in counts, and the
  k-step-ahead error (at every ``stride``-th cycle restart the model from its own state
  moved to the measured angle, predict ``horizon`` cycles; the velocity and bristle
  state stay the model's, since a 1-count encoder gives no usable velocity per cycle).
"""

from __future__ import annotations

import math
import os
import time

import numpy as np

from servohil.errors import ServohilError
from servohil.telemetry import reader
from servohil.telemetry.export import frames

SPIN_S = 3e-4
SUBSTEPS = 10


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


def _applied(ch, limit: int, quantum: float, nsync: int) -> np.ndarray:
    """Torque over each SYNC interval (j, j+1): the command of the cycle at SYNC j − 1."""
    out = np.zeros(nsync + 1)
    permille = np.clip(ch["command_permille"].astype(np.int64), -limit, limit)
    out[ch["sync_index"].astype(np.int64) + 1] = permille * quantum
    return out


def through_model(log: str, model_name: str, horizon: int = 50, stride: int = 10) -> dict:
    from servohil.plant import dynamics, machine

    if horizon < 1 or stride < 1:
        raise ServohilError("--horizon and --stride must be >= 1")
    ctl = reader.read(reader.run_file(log, "controller"))
    ts = ctl.cycle_s()  # the cycle the run was recorded at
    model = machine.load(model_name)
    out: dict = {"file": ctl.path, "model": model.source, "horizon_cycles": horizon,
                 "axes": {}, "truncated": ctl.truncated}
    for name, axis in model.axes.items():
        topic = f"/controller/axis/{name}"
        if topic not in ctl or not len(ctl[topic]):
            continue
        ch = ctl[topic]
        sync = ch["sync_index"].astype(np.int64)
        nsync = int(sync[-1]) + 1
        rated = round(axis.rated_torque * 1000)
        limit = min(0xFFFF, math.floor(axis.max_torque / axis.rated_torque * 1000))
        torque = _applied(ch, limit, (rated / 1000.0) / 1000.0, nsync)
        p, tab = axis.kernel_params()
        state = dynamics.initial_state()
        pred = np.zeros(nsync, np.int64)
        states = {}
        starts = set(sync[::stride].tolist())
        for j in range(nsync):
            if j > 0:
                dynamics.advance(state, torque[j - 1], ts, SUBSTEPS, p, tab)
            pred[j] = dynamics.read_encoder(state, p, tab)
            if j in starts:
                states[j] = state.copy()
        meas = ch["position_counts"].astype(np.float64)
        ok = ch["measured"].astype(bool)
        y, yhat = meas[ok], pred[sync[ok]].astype(np.float64)
        err = y - yhat
        spread = np.linalg.norm(y - y.mean())
        fit = 100.0 * (1 - np.linalg.norm(err) / spread) if spread > 0 else math.nan
        kstep = _k_step(states, pred, torque, sync, meas, ok, horizon, axis, p, tab, ts)
        out["axes"][name] = {"cycles": int(ok.sum()), "fit_percent": float(fit),
                             "rms_counts": float(np.sqrt(np.mean(err**2))),
                             "max_abs_counts": float(np.max(np.abs(err))),
                             "k_step_rms_counts": kstep}
    if not out["axes"]:
        raise ServohilError(f"{ctl.path}: no axis of {model.source} in this log")
    return out


def _k_step(states, pred, torque, sync, meas, ok, horizon, axis, p, tab, ts) -> float | None:
    """RMS of (measured − predicted) ``horizon`` cycles after each restart: the model's own
    free-run state with its angle moved by the measured − model counts at the restart."""
    from servohil.plant import dynamics

    index = {int(s): i for i, s in enumerate(sync)}
    q = 2 * math.pi / axis.encoder_counts
    errs = []
    for j, st in states.items():
        i = index[j]
        end = index.get(j + horizon)
        if end is None or not (ok[i] and ok[end]):
            continue
        s = st.copy()
        shift = (meas[i] - pred[j]) * q
        s[dynamics.TH] += shift
        s[dynamics.TH_L] += shift
        for jj in range(j, j + horizon):
            dynamics.advance(s, torque[jj], ts, SUBSTEPS, p, tab)
        errs.append(meas[end] - dynamics.read_encoder(s, p, tab))
    return float(np.sqrt(np.mean(np.square(errs)))) if errs else None
