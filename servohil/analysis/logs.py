"""A `Measurement` from the controller's recording (telemetry/controller_log.py).

Read: ``/controller/axis/<x|y>`` (cycle, position_counts, measured, command_permille,
command_torque_nm, reference_rad), ``/controller/timing`` and the ``run`` and
``machine`` metadata.  Nothing of the emulator's file (its ground truth) is opened.
The torque per per-mille step is the one the controller learnt from the drive (the
ratio command_torque_nm / command_permille), else the model's rated_torque / 1000.
"""

from __future__ import annotations

import os
from typing import TYPE_CHECKING

import numpy as np

from servohil.analysis.measurement import AxisMeasurement, Measurement
from servohil.errors import ServohilError
from servohil.plant import machine as machine_mod
from servohil.protocol import scaling

if TYPE_CHECKING:
    from servohil.telemetry.reader import ChannelData

NEEDED = ("cycle", "position_counts", "measured", "command_permille")


def measurement_from_log(path: str | os.PathLike[str],
                         model: machine_mod.Machine | None = None) -> Measurement:
    from servohil.telemetry import reader

    file = reader.run_file(path, "controller")
    log = reader.read(file)
    topics = {t.rsplit("/", 1)[1]: t for t in log.channels if t.startswith("/controller/axis/")}
    if not topics:
        raise ServohilError(f"{file}: no /controller/axis/<x|y> channels: not a controller log")
    recorded = log.meta("machine", "toml")
    if model is None:
        if not recorded:
            raise ServohilError(f"{file}: no machine description in the log's metadata; "
                                "give one with --model")
        model = machine_mod.parse(recorded, source=f"{file} (recorded model)")
    log_axes = log.meta("machine", "axes", {}) or {}
    axes = {}
    for name in sorted(topics):
        ch = log[topics[name]]
        names: tuple[str, ...] = (ch.data.dtype.names or ()) if isinstance(ch.data, np.ndarray) \
            else (tuple(ch.data[0]) if ch.data else ())
        lack = [k for k in NEEDED if k not in names]
        if lack:
            raise ServohilError(f"{file}: {topics[name]} lacks {', '.join(lack)}")
        if len(ch) < 2:
            raise ServohilError(f"{file}: {topics[name]} has {len(ch)} cycles")
        if name not in model.axes:
            raise ServohilError(f"{model.source}: no axis {name!r}, the log has it")
        node = (log_axes.get(name) or {}).get("node_id")
        if node is not None and node != model.axis(name).node_id:
            raise ServohilError(f"{file}: a log of another machine: axis {name} is node {node} "
                                f"there, node {model.axis(name).node_id} in {model.source}")
        axes[name] = _axis(ch, model.axis(name), names)
    ts = log.cycle_s()
    timing = {}
    if "/controller/timing" in log:
        t = log["/controller/timing"]
        if isinstance(t.data, np.ndarray):
            timing = {k: np.asarray(t.data[k], dtype=np.float64)
                      for k in t.data.dtype.names or ()}
    return Measurement(axes, ts, model, timing, source=file)


def _axis(ch: ChannelData, axis: machine_mod.Axis, names: tuple[str, ...]) -> AxisMeasurement:
    k = np.asarray(ch["cycle"], dtype=np.int64)
    k0 = int(k.min())
    n = int(k.max()) - k0 + 1
    pos = k - k0
    counts = np.full(n, np.nan)
    measured = np.asarray(ch["measured"], dtype=bool)
    counts[pos[measured]] = np.asarray(ch["position_counts"], dtype=np.float64)[measured]
    permille = np.asarray(ch["command_permille"], dtype=np.float64)
    quantum = scaling.quantum_nm(axis.rated_torque)
    if "command_torque_nm" in names:
        nm = np.asarray(ch["command_torque_nm"], dtype=np.float64)
        nz = (permille != 0) & np.isfinite(nm)
        if nz.any():
            quantum = float(np.median(nm[nz] / permille[nz]))
    command = np.full(n, np.nan)
    command[pos] = permille * quantum
    have = np.isfinite(command)
    last = np.maximum.accumulate(np.where(have, np.arange(n), 0))
    command = command[last]  # a cycle not recorded: the drive held the previous torque
    ref = None
    if "reference_rad" in names:
        ref = np.full(n, np.nan)
        ref[pos] = np.asarray(ch["reference_rad"], dtype=np.float64)
    return AxisMeasurement(counts, command, ref, delay=1, first_cycle=k0)
