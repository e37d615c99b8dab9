"""`servohil excite`: an identification reference within the model file's safety limits.

What each catalogue effect needs from the motion (the regressor it lives in):

- friction levels in both directions (asymmetric_friction, load_torque against it):
  constant-speed moves both ways, at several speeds;
- the Stribeck curve (stribeck) and viscous friction (viscous): speeds from well below
  the Stribeck velocity vs to several times it (the seed's g(v), eq. (4));
- reversals, with a short dwell: the pre-sliding regime of eq. (3);
- inertia, torque_gain and delay: a shake (sines of 3-23 Hz, one after the other, each
  with the velocity limit's swing: the acceleration torque grows with the frequency) at
  rest, and riding on a move each way (the friction then keeps its sign, so a gain,
  which scales every torque, and an inertia, which scales the acceleration torque only,
  separate);
- position_friction: the moves span the whole travel allowed;
- cogging, encoder_cyclic_error: the moves turn the motor through many revolutions.

Limits, per axis: the travel of ``[axes.<name>.safety]`` (position_min/max, less a tenth
of the span for the tracking error), a velocity limit (the file has none: `--max-velocity`,
default the range the controller's disturbance observer is designed over,
`dob.GAIN_RANGE`, beyond which its gain and discretisation are held at the edge's and
the loop is not stable; capped at `VS_MULTIPLE` × vs / R, where the Stribeck term has
decayed to e^-5), and the torque limit (safety.torque_limit, else max_torque): the
feed-forward torque the reference needs by the model, J_t·θ̈ + R·F(v) + the model's
extra torques (eq. (1)-(4), steady-state friction), is kept below `TORQUE_SHARE` of it,
the rest left to the feedback.  Every segment starts and ends at rest, the first at θ = 0 (where the
controller starts the axis).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from servohil.controller import dob
from servohil.errors import ServohilError
from servohil.plant.machine import AXIS_NAMES, Axis, Machine

if TYPE_CHECKING:
    from servohil.analysis.measurement import Measurement
    from servohil.controller.references import Reference

VS_MULTIPLE = 5.0
TORQUE_SHARE = 0.5
TRAVEL_MARGIN = 0.1  # of the travel's span, each side
SPEED_STEPS = (1.0, 1 / 3, 1 / 10, 1 / 30, 1 / 100)  # of the velocity limit
SWEEP_TIME = (0.4, 0.15, 0.15, 0.15, 0.15)  # the sweeps' time: the fastest travels furthest
SHAKE_HZ = (3.0, 7.0, 13.0, 23.0)  # below the analysis' 50 Hz low-pass
DWELL_S = 0.1
RAMP_S = 0.1  # acceleration to full speed takes at least this long
ROW_S = 0.002  # CSV row spacing (the reference is a cubic spline through the rows)
SHARES = {"sweeps": 0.6, "shake": 0.2, "shake_on_move": 0.2}


@dataclass(frozen=True)
class Limits:
    low: float  # rad, the travel the reference may use
    high: float
    velocity: float  # rad/s
    torque: float  # N m, the feed-forward budget

    def to_json(self) -> dict:
        return {"position_min_rad": self.low, "position_max_rad": self.high,
                "velocity_rad_s": self.velocity, "feedforward_torque_nm": self.torque}


def limits(axis: Axis, max_velocity: float | None = None) -> Limits:
    s = axis.safety
    if not s.position_min < 0 < s.position_max:
        raise ServohilError(f"axis {axis.name}: the safety window [{s.position_min}, "
                            f"{s.position_max}] rad does not hold 0, where every run starts")
    span = s.position_max - s.position_min
    low, high = s.position_min + TRAVEL_MARGIN * span, s.position_max - TRAVEL_MARGIN * span
    if not low < 0 < high:  # 0 within the margin of an edge: half the way to it
        low, high = min(low, s.position_min / 2), max(high, s.position_max / 2)
    v = max_velocity or min(dob.GAIN_RANGE, VS_MULTIPLE * axis.friction.vs / axis.screw_constant)
    return Limits(low, high, v, TORQUE_SHARE * axis.torque_limit)


def steady_friction(axis: Axis, omega: np.ndarray) -> np.ndarray:
    """F(v) of the model in steady sliding, eq. (2)-(5) with ż = 0: sign(v)·g(v) + σ2·v."""
    f = axis.friction
    v = axis.screw_constant * omega
    fc = np.where(v < 0, f.fc_pos if f.fc_neg is None else f.fc_neg, f.fc_pos)
    fs = np.where(v < 0, f.fs_pos if f.fs_neg is None else f.fs_neg, f.fs_pos)
    g = fc + (fs - fc) * np.exp(-np.abs(v / f.vs))
    return np.sign(v) * g + f.sigma2 * v


def feedforward(axis: Axis, t: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """The torque the model needs to follow ``pos`` [N m] (eq. (1) with the friction)."""
    vel = np.gradient(pos, t)
    acc = np.gradient(vel, t)
    terms = axis.terms()
    fric = axis.screw_constant * steady_friction(axis, vel)
    return (axis.total_inertia * acc + fric - terms.load_torque) / terms.torque_gain


class _Path:
    """A position path built segment by segment on a fixed time grid."""

    def __init__(self, dt: float) -> None:
        self.dt = dt
        self.x: list[np.ndarray] = [np.zeros(1)]
        self.segments: list[dict] = []

    @property
    def end(self) -> float:
        return float(self.x[-1][-1])

    @property
    def t_end(self) -> float:
        return (sum(a.size for a in self.x) - 1) * self.dt

    def add(self, x: np.ndarray) -> None:
        if x.size:
            self.x.append(x)

    def dwell(self, seconds: float) -> None:
        self.add(np.full(max(1, round(seconds / self.dt)), self.end))

    def move(self, target: float, v: float, ramp: float) -> None:
        """To ``target`` at cruise speed v, raised-cosine ramps of ``ramp`` s (slower if
        the move is too short to reach v)."""
        d = target - self.end
        dist = abs(d)
        if dist == 0:
            return
        if dist < v * ramp:  # no cruise: the speed such that two ramps cover the distance
            v = dist / ramp
        cruise = (dist - v * ramp) / v
        n_r = max(2, round(ramp / self.dt))
        n_c = math.ceil(cruise / self.dt)  # the rescale below then slows, never speeds
        tau = (np.arange(n_r) + 0.5) / n_r
        up = v * (1 - np.cos(math.pi * tau)) / 2
        vel = np.concatenate([up, np.full(n_c, v), up[::-1]])
        steps = vel * self.dt
        steps *= dist / steps.sum()
        self.add(self.end + math.copysign(1.0, d) * np.cumsum(steps))

    def shake(self, seconds: float, amp: float, hz: float, drift: float = 0.0) -> None:
        """A sine under a Hann taper (it starts and ends at rest), riding on a drift of
        ``drift`` rad/s with raised-cosine start and stop."""
        n = max(4, round(seconds / self.dt))
        tt = np.arange(1, n + 1) * self.dt
        x = np.sin(math.pi * tt / tt[-1]) ** 2 * amp * np.sin(2 * math.pi * hz * tt)
        if drift:
            ramp = min(3 * RAMP_S, tt[-1] / 4)
            w = np.clip(np.minimum(tt, tt[-1] - tt) / ramp, 0, 1)
            x += np.cumsum(drift * (1 - np.cos(math.pi * w)) / 2) * self.dt
        self.add(self.end + x)

    def array(self) -> np.ndarray:
        return np.concatenate(self.x)


def _axis_path(axis: Axis, lim: Limits, duration: float, dt: float) -> tuple[np.ndarray, list]:
    p = _Path(dt)
    segments = []
    jt = axis.total_inertia
    f_max = float(np.max(np.abs(steady_friction(axis, np.array([-lim.velocity, -1e-9,
                                                                 1e-9, lim.velocity])))))
    budget = lim.torque - axis.screw_constant * f_max - abs(axis.terms().load_torque)
    if budget <= 0:
        raise ServohilError(f"axis {axis.name}: the torque limit {axis.torque_limit:g} N m "
                            "leaves no torque beyond the friction for accelerating")
    a_max = budget / jt
    ramp = max(RAMP_S, lim.velocity / a_max * math.pi / 2)

    def mark(kind, detail, t0):
        segments.append({"segment": kind, **detail, "start_s": t0, "end_s": p.t_end})

    # constant-speed sweeps: both directions, slowest first
    for share, weight in reversed(list(zip(SPEED_STEPS, SWEEP_TIME, strict=True))):
        v = share * lim.velocity
        per = SHARES["sweeps"] * duration * weight
        t0 = p.t_end
        avail = per - 4 * DWELL_S - 4 * ramp
        d_hi = min(lim.high, max(v * avail / 4, 0.0))
        d_lo = max(lim.low, -d_hi)
        for target in (d_hi, d_lo, 0.0):
            p.move(target, v, ramp)
            p.dwell(DWELL_S)
        mark("sweep", {"speed_rad_s": v, "travel_rad": [d_lo, d_hi]}, t0)
    # a shake at rest, one frequency after the other: acceleration torque well above the
    # friction's, the velocity within the limit (the taper's peak is the sine's)
    seconds = SHARES["shake"] * duration / len(SHAKE_HZ)
    for f in SHAKE_HZ:
        t0 = p.t_end
        amp = min(0.8 * lim.velocity / (2 * math.pi * f), a_max / (2 * math.pi * f) ** 2)
        p.shake(seconds, amp, f)
        mark("shake", {"hz": f, "amplitude_rad": amp}, t0)
    # a shake riding on a move up and back down the same way: friction keeps its sign
    # while the acceleration swings, in each direction
    seconds = SHARES["shake_on_move"] * duration / 2
    f = SHAKE_HZ[-1]
    drift = min(lim.velocity / 2, 0.8 * lim.high / seconds)
    amp = min(0.4 * lim.velocity / (2 * math.pi * f), a_max / (2 * math.pi * f) ** 2)
    for sign in (1.0, -1.0):
        t0 = p.t_end
        p.shake(seconds, amp, f, drift=sign * drift)
        mark("shake_on_move", {"hz": f, "amplitude_rad": amp, "drift_rad_s": sign * drift},
             t0)
    p.move(0.0, lim.velocity / 3, ramp)  # what the drifts left (none but rounding)
    return p.array(), segments


@dataclass
class Design:
    t: np.ndarray
    pos: np.ndarray  # (n, axes) rad
    names: list[str]
    limits: dict[str, Limits]
    segments: dict[str, list]
    checks: dict[str, dict] = field(default_factory=dict)

    def to_json(self) -> dict:
        return {"duration_s": float(self.t[-1]), "rows": int(self.t.size),
                "axes": {n: {"limits": self.limits[n].to_json(), "segments": self.segments[n],
                             **self.checks[n]} for n in self.names}}


def design(model: Machine, duration: float, max_velocity: float | None = None,
           dt: float = ROW_S) -> Design:
    """The reference of every axis of ``model`` (x and y alike, each within its limits)."""
    if duration < 10:
        raise ServohilError(f"--duration {duration:g}: an identification reference needs at "
                            "least 10 s (five speeds both ways and two shakes)")
    names = [n for n in AXIS_NAMES if n in model.axes]
    lims = {n: limits(model.axis(n), max_velocity) for n in names}
    paths, segs = {}, {}
    for n in names:
        paths[n], segs[n] = _axis_path(model.axis(n), lims[n], duration, dt)
    m = max(a.size for a in paths.values())
    pos = np.column_stack([np.concatenate([a, np.full(m - a.size, a[-1])])
                           for a in paths.values()])
    t = np.arange(m) * dt
    d = Design(t, pos, names, lims, segs)
    for i, n in enumerate(names):
        d.checks[n] = check(model.axis(n), lims[n], t, pos[:, i])
    return d


def check(axis: Axis, lim: Limits, t: np.ndarray, x: np.ndarray) -> dict:
    """What the reference asks of the axis against its limits (one-line error if too much)."""
    vel = np.gradient(x, t)
    ff = feedforward(axis, t, x)
    out = {"max_position_rad": float(x.max()), "min_position_rad": float(x.min()),
           "max_velocity_rad_s": float(np.abs(vel).max()),
           "max_feedforward_torque_nm": float(np.abs(ff).max()),
           "torque_limit_nm": axis.torque_limit,
           "revolutions": float(np.abs(np.diff(x)).sum() / (2 * math.pi))}
    s = axis.safety
    if x.min() < s.position_min or x.max() > s.position_max:
        raise ServohilError(f"axis {axis.name}: the design leaves the safety window")
    if out["max_feedforward_torque_nm"] > axis.torque_limit:
        raise ServohilError(f"axis {axis.name}: the design needs "
                            f"{out['max_feedforward_torque_nm']:.3g} N m, above the torque "
                            f"limit {axis.torque_limit:g} N m")
    return out


def write_csv(path: str, d: Design) -> None:
    cols = [d.t] + [d.pos[:, i] for i in range(len(d.names))]
    if len(d.names) == 1:  # the reference CSV always has x and y
        cols.append(np.zeros_like(d.t))
    try:
        with open(path, "w", encoding="utf-8") as f:
            f.write("t,x,y\n")
            np.savetxt(f, np.column_stack(cols), delimiter=",", fmt="%.9g")
    except OSError as exc:
        raise ServohilError(f"{path}: cannot write the reference: {exc.strerror}") from None


def information(model: Machine, reference: Reference, duration: float) -> dict:
    """Per axis, the condition of the candidates' joint information on ``reference``: the
    offline loop with the model as its own plant (`servohil simulate --delay 1`), its
    counts and commands analysed as a log is (`measurement_information`)."""
    from servohil import simulation
    from servohil.analysis.measurement import Measurement
    from servohil.controller.law import settings_for

    settings = {n: settings_for(model.axis(n), model.source, None) for n in model.axes}
    run = simulation.simulate(model, model, reference, settings, duration)
    return measurement_information(Measurement.from_run(run, model))


def measurement_information(meas: Measurement) -> dict:
    """Per axis of a log: the condition of the information matrix XᵀX of every candidate's
    regressors (columns scaled to unit RMS; the most general form of each effect) and the
    pair of regressors least separable (their cosine)."""
    from servohil.analysis.confounding import information_condition

    return information_condition(meas)
