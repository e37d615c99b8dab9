"""The control law of one axis, pure: measured angle in, torque out; no bus, no clock.

Per cycle k (Ts = 1 ms) with the measured angle θ(k):

    c = u₀(m) + F_LQ (x̂(m) − x₀(m)) + R·F̂(m),   m = k + d,

PTC feedforward u₀ and model state x₀ (eq. (9)-(10), `ptc`), LQ feedback F_LQ
(eq. (6)-(8), `lq`) and friction feedforward R·F̂ from the LuGre DOB (eq. (11)-(16),
`dob`).  The seed applies c at once (d = 0).  On a CAN bus with synchronous PDOs
the torque computed at SYNC k reaches the motor at SYNC k+1 (d = 1): the observer is
then fed the torque actually applied in [k, k+1) — the command of the previous cycle
— and the state is predicted d steps ahead with the commands already sent, so
feedback, feedforward and friction compensation all refer to the instant the new
command takes effect.  This delay handling is ours; the seed has none.

Torque quantisation (the bus carries per-mille of rated torque): with ``quantum`` > 0
the command is rounded to the quantum with error feedback (first-order noise shaping:
the rounding error of one cycle is added to the next command), so the mean torque is
exact and the error is pushed to high frequency; the observer is fed the quantised
torque actually sent.  ``shaped=False`` rounds plainly, for comparison.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from servohil import threadlimit
from servohil.controller import design_cache, lq
from servohil.controller import dob as dobmod
from servohil.controller.ptc import N_FRAME, Feedforward
from servohil.errors import ServohilError
from servohil.numba_start import njit, njit_no_refcount
from servohil.plant.machine import Axis
from servohil.protocol import scaling

TS = 1e-3  # Ts = Tu = Ty, seed section 5
DOB_MODES = ("none", "sym", "asym")
QUANTIZE_MODES = ("none", "round", "shaped")


@dataclass(frozen=True)
class Settings:
    dob: str = "asym"
    exact_gain: bool = False
    delay: int = 1  # cycles between measurement and the command taking effect
    quantize: str = "shaped"  # torque quantisation to the bus's per-mille steps
    discretisation: str = "exact"  # DOB model: exact ZOH (dob.py) or the seed's eq. (13)
    ts: float = TS
    lq_weights: tuple[float, float, float] = (float(lq.Q_CD[0, 0]), float(lq.Q_CD[1, 1]),
                                              float(lq.R_CD[0, 0]))  # Q = diag(θ, ω), R
    dob_weights: tuple[float, float] = (dobmod.Q_LD, dobmod.R_LD)  # Q_Ld = q·I, R_Ld

    def __post_init__(self) -> None:
        if self.dob not in DOB_MODES:
            raise ValueError(f"dob must be one of {DOB_MODES}, got {self.dob!r}")
        if self.quantize not in QUANTIZE_MODES:
            raise ValueError(f"quantize must be one of {QUANTIZE_MODES}, got {self.quantize!r}")
        if self.discretisation not in dobmod.DISCRETISATIONS:
            raise ValueError(f"discretisation must be one of {dobmod.DISCRETISATIONS}")
        if not 0 <= self.delay <= 10:
            raise ValueError(f"delay must be 0..10 cycles, got {self.delay}")
        for name, n in (("lq_weights", 3), ("dob_weights", 2)):
            w = getattr(self, name)
            if len(w) != n or not all(math.isfinite(v) and v > 0 for v in w):
                raise ValueError(f"{name} must be {n} finite numbers > 0, got {w!r}")


def default_dob(axis: Axis) -> str:
    """asym when the model has negative-direction friction levels, else sym."""
    return "asym" if axis.friction.asymmetric else "sym"


def settings_for(axis: Axis, source: str, dob: str | None, **settings: Any) -> Settings:
    """Settings for one axis of a model, the DOB by default as `default_dob` chooses."""
    dob = dob or default_dob(axis)
    if dob == "asym" and not axis.friction.asymmetric:
        raise ServohilError(f"{source}: axes.{axis.name}.friction: --dob asym needs fc_neg "
                            "and fs_neg")
    return Settings(dob=dob, **settings)


@dataclass(frozen=True)
class AxisDesign:
    """One axis' design: nominal model (eq. (6)), LQ gain (eq. (7)-(8)), observer (eq. (15))."""

    amd: np.ndarray  # (2, 2)
    bmd: np.ndarray  # (2,)
    flq: np.ndarray  # (2,)
    dob: dobmod.DobDesign


_DOB_FIELDS = tuple(f.name for f in fields(dobmod.DobDesign))
_DESIGN_ARRAYS = frozenset(("amd", "bmd", "flq", *(f"dob.{n}" for n in _DOB_FIELDS)))
_DESIGN_CODE = ("servohil.controller.law", "servohil.controller.dob", "servohil.controller.lq",
                "servohil.controller.riccati", "servohil.controller.design_cache",
                "servohil.plant.friction", "servohil.plant.params", "servohil.plant.machine")


def design(axis: Axis, settings: Settings) -> AxisDesign:
    """The axis' design for these settings, from the design cache if it was made before.

    The cache's key is everything the design reads: the model axis' parameters, Ts,
    the weights and grid, the DOB mode, gain kind and discretisation, and the code.
    """
    parts = ("axis-design", axis.kernel_params()[0], axis.screw_constant, axis.total_inertia,
             axis.friction.sigma2, settings.ts, settings.dob, settings.exact_gain,
             settings.discretisation, *map(float, settings.lq_weights),
             *map(float, settings.dob_weights), dobmod.GAIN_RANGE, dobmod.POLY_DEGREE,
             dobmod.TABLE_POINTS, design_cache.code_version(_DESIGN_CODE))
    arrays = design_cache.cached("axis-design", parts, _DESIGN_ARRAYS,
                                 lambda: _design_arrays(axis, settings))
    dob = dobmod.DobDesign(**{n: _value(arrays[f"dob.{n}"]) for n in _DOB_FIELDS})
    return AxisDesign(arrays["amd"], arrays["bmd"], arrays["flq"], dob)


def _value(a: np.ndarray) -> Any:
    """A 0-d array's Python scalar (the design's ints and floats); other arrays as they are."""
    return a.item() if a.ndim == 0 else a


def _design_arrays(axis: Axis, settings: Settings) -> dict[str, np.ndarray]:
    """A fresh design as C-contiguous arrays (the layout a cached one comes back in)."""
    (q_theta, q_omega, r_u), (q_ld, r_ld) = settings.lq_weights, settings.dob_weights
    with threadlimit.limited():
        amd, bmd = lq.NominalModel.of(axis).discrete(settings.ts)
        flq = lq.lq_gain(amd, bmd, np.diag([q_theta, q_omega]), np.array([[r_u]]))[0]
        d = dobmod.design(axis, settings.dob, settings.ts, settings.exact_gain,
                          settings.discretisation, q=q_ld, r=r_ld)
    arrays = {"amd": amd, "bmd": bmd[:, 0], "flq": flq,
              **{f"dob.{n}": getattr(d, n) for n in _DOB_FIELDS}}
    return {k: np.array(v, order="C") for k, v in arrays.items()}


@njit(cache=True, inline="always")
def _command(x: np.ndarray, m: int, u0: np.ndarray, x0: np.ndarray, flq: np.ndarray, r: float,
             tmax: float, mode: int, fric: np.ndarray, out: np.ndarray) -> float:
    fhat = dobmod.friction_estimate(x, mode, fric)
    c = u0[m] + flq[0] * (x[0] - x0[m, 0]) + flq[1] * (x[1] - x0[m, 1]) + r * fhat
    out[1] = fhat
    out[2] = x[0]
    out[3] = x[1]
    out[4] = x[2]
    return float(min(max(c, -tmax), tmax))


@njit(cache=True, inline="always")
def _quantize(c: float, quantum: float, shaped: bool, qerr: np.ndarray, tmax: float) -> float:
    if quantum <= 0.0:
        return c
    v = c + qerr[0] if shaped else c
    q = quantum * math.floor(v / quantum + 0.5)
    if abs(q) > tmax:
        q = math.copysign(quantum * math.floor(tmax / quantum), q)
    if shaped:
        qerr[0] = min(max(v - q, -quantum), quantum)
    return q


@njit_no_refcount(cache=True)
def law_step(theta: float, k: int, xhat: np.ndarray, pend: np.ndarray, qerr: np.ndarray,
             out: np.ndarray, u0: np.ndarray, x0: np.ndarray, flq: np.ndarray, r: float,
             tmax: float, delay: int, quantum: float, shaped: bool, mode: int, gain_kind: int,
             disc_kind: int, fric: np.ndarray, amd: np.ndarray, bmd: np.ndarray,
             bmgd1: np.ndarray, bmgd2: np.ndarray, ts: float, poly: np.ndarray, grid: np.ndarray,
             table: np.ndarray, ad_table: np.ndarray, bd_table: np.ndarray) -> float:
    """One cycle; returns the torque command to apply at cycle k + delay.

    ``out`` receives [command, F̂, θ̂, ω̂, ẑ] of the state the command was computed from.
    Allocates nothing, so it is compiled without numba's reference counting (whose atomic
    counter updates, per array argument of every call, would cost more than the step).
    """
    innovation = theta - xhat[0]
    if delay == 0:
        c = _quantize(_command(xhat, k, u0, x0, flq, r, tmax, mode, fric, out),
                      quantum, shaped, qerr, tmax)
        dobmod.observer_update(xhat, c, innovation, mode, gain_kind, disc_kind, fric, amd, bmd,
                               bmgd1, bmgd2, ts, poly, grid, table, ad_table, bd_table)
    else:
        dobmod.observer_update(xhat, pend[0], innovation, mode, gain_kind, disc_kind, fric,
                               amd, bmd, bmgd1, bmgd2, ts, poly, grid, table, ad_table,
                               bd_table)
        xp = xhat
        if delay > 1:  # predicted in out[2:5], where `_command` leaves the state it used
            xp = out[2:]
            xp[0], xp[1], xp[2] = xhat[0], xhat[1], xhat[2]
            for j in range(1, delay):
                dobmod.observer_update(xp, pend[j], 0.0, mode, gain_kind, disc_kind, fric, amd,
                                       bmd, bmgd1, bmgd2, ts, poly, grid, table, ad_table,
                                       bd_table)
        c = _quantize(_command(xp, k + delay, u0, x0, flq, r, tmax, mode, fric, out),
                      quantum, shaped, qerr, tmax)
        for j in range(delay - 1):
            pend[j] = pend[j + 1]
        pend[delay - 1] = c
    out[0] = c
    return c


class AxisLaw:
    """PTC + DOB for one axis of a model, planned for a reference sampled at Ts."""

    def __init__(self, axis: Axis, settings: Settings) -> None:
        if settings.dob == "asym" and not axis.friction.asymmetric:
            raise ValueError(f"axis {axis.name}: dob asym needs fc_neg and fs_neg in the model")
        self.axis = axis
        self.settings = settings
        d = design(axis, settings)
        self.amd, self.bmd, self.flq, self.dob = d.amd, d.bmd, d.flq, d.dob
        self.feedforward = Feedforward(self.amd, self.bmd)
        self.quantum = scaling.quantum_nm(axis.rated_torque) if settings.quantize != "none" else 0.0
        self.u0 = np.zeros(0)
        self.x0 = np.zeros((0, 2))
        self.reset(0.0)

    def plan(self, pos: np.ndarray, vel: np.ndarray) -> None:
        """Feedforward for a reference given at frame instants (every N_FRAME·Ts)."""
        self.u0, self.x0 = self.feedforward.plan(np.column_stack([pos, vel]))

    @staticmethod
    def frame_times(n_samples: int, delay: int, ts: float = TS) -> np.ndarray:
        """Frame instants covering samples 0 .. n_samples + delay."""
        frames = (n_samples + delay) // N_FRAME + 2
        return np.arange(frames + 1) * N_FRAME * ts

    def reset(self, theta0: float) -> None:
        """Observer at the measured angle, at rest, bristles relaxed; nothing pending."""
        self.xhat = np.array([theta0, 0.0, 0.0])
        self.pend = np.zeros(max(self.settings.delay, 1))
        self.qerr = np.zeros(1)
        self.out = np.zeros(5)

    def kernel_args(self) -> tuple[Any, ...]:
        """Arguments of `law_step` after (θ, k, xhat, pend, qerr, out)."""
        return (self.u0, self.x0, self.flq, self.axis.screw_constant, self.axis.torque_limit,
                self.settings.delay, self.quantum, self.settings.quantize == "shaped",
                *self.dob.arrays())

    def warm_up(self) -> None:
        """Compile (or load from numba's cache) the kernel now, not in the first cycle."""
        law_step(0.0, 0, self.xhat.copy(), self.pend.copy(), self.qerr.copy(), self.out.copy(),
                 *self.kernel_args())

    def step(self, theta: float, k: int) -> float:
        """Torque for cycle k + delay from the angle measured at cycle k."""
        return float(law_step(theta, k, self.xhat, self.pend, self.qerr, self.out,
                              *self.kernel_args()))
