"""A recorded (or growing) run in rerun: time series per axis, the XY path, contour
error, loop timing, and a blueprint that lays them out.

Everything goes through `rr.send_columns` in batches (one ``rr.log`` per scalar costs
tens of µs; a column costs well under one µs a sample), on the timeline ``time``: the
recording's own log_time, as ``datetime64[ns]``.

Entities, per axis A in x, y:
``axes/A/position/reference``, ``axes/A/position/measured`` (counts),
``axes/A/error_counts``, ``axes/A/torque_nm`` (command), ``axes/A/friction/estimate_n``
(F-hat) and, where the emulator's log is there, ``axes/A/friction/true_n``;
``contour/error_um``; ``timing/period_error_us``, ``timing/period_us``,
``timing/compute_us``; ``xy/reference`` (the path, static), ``xy/measured`` (the
position, every 10th cycle), in µm of table travel.
"""

from __future__ import annotations

import math
import os
import shutil
import sys

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from servohil.errors import ServohilError
from servohil.telemetry.reader import Log

XY_EVERY = 10  # cycles per XY point


def blueprint(axes: list[str]) -> rrb.Blueprint:
    per_axis = [rrb.Vertical(
        rrb.TimeSeriesView(origin=f"axes/{a}/position", name=f"{a}: reference vs position"),
        rrb.TimeSeriesView(origin=f"axes/{a}/error_counts", name=f"{a}: error [counts]"),
        rrb.TimeSeriesView(origin=f"axes/{a}/torque_nm", name=f"{a}: torque [N m]"),
        rrb.TimeSeriesView(origin=f"axes/{a}/friction", name=f"{a}: friction F-hat [N]"),
        name=f"axis {a}") for a in axes]
    side = rrb.Vertical(rrb.Spatial2DView(origin="xy", name="XY path [um]"),
                        rrb.TimeSeriesView(origin="contour", name="contour error [um]"),
                        rrb.TimeSeriesView(origin="timing", name="loop timing [us]"))
    return rrb.Blueprint(rrb.Horizontal(*per_axis, side), collapse_panels=True)


class View:
    """Sends a controller log (and optionally the emulator's) to a recording stream,
    incrementally: `send` passes only the rows it has not sent before."""

    def __init__(self, stream: rr.RecordingStream) -> None:
        self.rr = stream
        self.sent: dict[str, int] = {}
        self.static_done = False

    def _scalars(self, entity: str, t: np.ndarray, values: np.ndarray) -> None:
        self.rr.send_columns(entity, indexes=[rr.TimeColumn("time", timestamp=t)],
                             columns=rr.Scalars.columns(scalars=np.asarray(values, float)))

    def _new(self, key: str, n: int) -> slice:
        start = self.sent.get(key, 0)
        self.sent[key] = n
        return slice(start, n)

    def send(self, ctl: Log, emu: Log | None = None) -> None:
        axes = [t.rsplit("/", 1)[1] for t in ctl.channels if t.startswith("/controller/axis/")]
        if not self.static_done and axes:
            self.rr.send_blueprint(blueprint(axes))
        for a in axes:
            ch = ctl[f"/controller/axis/{a}"]
            s = self._new(ch.topic, len(ch))
            if s.start == s.stop:
                continue
            t = ch.log_time[s].astype("datetime64[ns]")
            pos = np.where(ch["measured"][s], ch["position_counts"][s], np.nan)
            self._scalars(f"axes/{a}/position/reference", t, ch["reference_counts"][s])
            self._scalars(f"axes/{a}/position/measured", t, pos)
            self._scalars(f"axes/{a}/error_counts", t, ch["error_counts"][s])
            self._scalars(f"axes/{a}/torque_nm", t, ch["command_torque_nm"][s])
            self._scalars(f"axes/{a}/friction/estimate_n", t, ch["friction_hat_n"][s])
            if emu is not None and f"/emulator/truth/{a}" in emu:
                tr = emu[f"/emulator/truth/{a}"]
                st = self._new(tr.topic, len(tr))
                self._scalars(f"axes/{a}/friction/true_n",
                              tr.log_time[st].astype("datetime64[ns]"), tr["friction_n"][st])
        if "/controller/contour" in ctl:
            c = ctl["/controller/contour"]
            s = self._new(c.topic, len(c))
            if s.stop > s.start:
                self._scalars("contour/error_um", c.log_time[s].astype("datetime64[ns]"),
                              c["contour_um"][s])
        if "/controller/timing" in ctl:
            c = ctl["/controller/timing"]
            s = self._new(c.topic, len(c))
            if s.stop > s.start:
                t = c.log_time[s].astype("datetime64[ns]")
                for f in ("period_error_us", "period_us", "compute_us"):
                    self._scalars(f"timing/{f}", t, c[f][s])
        self._xy(ctl, axes)

    def _xy(self, ctl: Log, axes: list[str]) -> None:
        if set(axes) != {"x", "y"}:
            return
        x, y = ctl["/controller/axis/x"], ctl["/controller/axis/y"]
        n = min(len(x), len(y))
        screw = {a: ctl.meta("machine", "axes", {}).get(a, {}).get("screw_constant", 1.0)
                 for a in axes}
        if not self.static_done:
            path = np.column_stack([x["reference_rad"] * screw["x"],
                                    y["reference_rad"] * screw["y"]]) * 1e6
            self.rr.log("xy/reference", rr.LineStrips2D([path[:n]]), static=True)
            self.static_done = True
        s = self._new("xy", n - n % XY_EVERY)
        idx = np.arange(s.start, s.stop, XY_EVERY)
        if not idx.size:
            return
        cpr = {a: ctl.meta("machine", "axes", {}).get(a, {}).get("encoder_counts", 1)
               for a in axes}
        to_um = {a: screw[a] * 2 * math.pi / cpr[a] * 1e6 for a in axes}
        pts = np.column_stack([x["position_counts"][idx] * to_um["x"],
                               y["position_counts"][idx] * to_um["y"]])
        self.rr.send_columns("xy/measured", indexes=[rr.TimeColumn(
            "time", timestamp=x.log_time[idx].astype("datetime64[ns]"))],
            columns=rr.Points2D.columns(positions=pts))


def viewer() -> str:
    """The rerun viewer to spawn: ``rerun`` on PATH, else the one installed beside this
    Python (a virtual environment's bin directory, which is not on PATH unless the
    environment is activated); a one-line ServohilError if there is none, or (Linux) no
    display for its window: it would start, fail to open one, and leave the stream
    connecting to nobody."""
    found = shutil.which("rerun") or shutil.which("rerun", path=os.path.dirname(sys.executable))
    if found is None:
        raise ServohilError("--rerun: no rerun viewer on PATH nor beside "
                            f"{sys.executable}; write the recording with --rerun-save "
                            "FILE.rrd and open it later with: rerun FILE.rrd")
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY")
                                                 or os.environ.get("WAYLAND_DISPLAY")):
        raise ServohilError("--rerun: no display here for the viewer's window (neither "
                            "DISPLAY nor WAYLAND_DISPLAY is set); write the recording with "
                            "--rerun-save FILE.rrd and open it where there is one: "
                            "rerun FILE.rrd")
    return found


def stream(application: str, recording_id: str, save: str | None = None,
           connect: str | None = None, spawn: bool = False) -> rr.RecordingStream:
    """A recording stream to a file, a viewer we spawn, or a viewer at ``connect``."""
    rec = rr.RecordingStream(application, recording_id=recording_id)
    if save:
        rec.save(save)
    elif connect:
        rec.connect_grpc(connect)
    elif spawn:
        rr.spawn(executable_path=viewer(), recording=rec)
    return rec
