"""Motor + ball-screw + table dynamics with LuGre friction, integrated in sub-steps.

Rigid axis (seed eq. (1) with the friction force of eq. (2) acting through the screw):

    Jt dω/dt = gain·T(t − d) + T_ext(θ) − s(x)·R·F,   Jt = J + R²M,   v = R ω,

state ``[θ rad, ω rad/s, z m, ...]`` (see STATE_SIZE).  One sub-step of length h is the
exponential midpoint rule: explicit midpoint (RK2) for θ and ω, and the bristle state
advanced with the exact exponential solution of eq. (3) at the midpoint velocity
(`friction.relax`).  The bristle state is stiff (σ0|v|/g up to ~1.6e3 1/s at
2 rad/s); the exponential update removes that limit, and the remaining stiffest mode
is pre-sliding (≈77 Hz, damping rate R²σ1/Jt ≈ 820 1/s), which the default 100 µs
sub-step resolves with |hλ| ≈ 0.05.  Second order: tests/test_plant.py shows the
error falling ~4× per halving of h.

Extra effects (servohil.plant.effects) enter as: a torque gain and a transport delay d
of the command (the command history is kept in the state), load and cogging torques,
a friction scale s(x) along the table's travel (it scales g(v), i.e. the Coulomb and
static levels), an added table mass (in Jt), an encoder reading error, and a two-mass
model (compliance: spring and damper between motor and table; backlash: a dead band in
that coupling), where the friction acts on the table side and the encoder reads the
motor.  These are our additions; the seed's plant is rigid.

The kernels are inlined into their callers (numba ``inline="always"``: a loop is one
function, not a call per term); the two-mass rates and the delay's history lookup, off
the default path, stay calls to keep the first compile short.  `advance_pair` advances
two rigid axes with their sub-steps interleaved, each to the bit as `advance` would.
"""

from __future__ import annotations

import math

import numpy as np

from servohil.numba_start import njit
from servohil.plant.friction import bristle_rate_coefficient, relax
from servohil.plant.params import (
    BACKLASH,
    CPR,
    DAMPING,
    DELAY,
    GAIN,
    JT,
    LOAD,
    LOAD_SHARE,
    S0,
    S1,
    S2,
    STIFFNESS,
    SUBSTEP_RATE,
    TAB_COGGING,
    TAB_ENCODER,
    TAB_POSITION_FRICTION,
    TWO_MASS,
    R,
)

SUBSTEPS = 10
"""Plant sub-steps per control period (100 µs at 1 kHz): the emulator, the simulator and
the analysis integrate the plant alike (convergence: tests/test_plant.py)."""
# state layout
TH, OM, Z, TH_L, OM_L, TIME, HEAD = 0, 1, 2, 3, 4, 5, 6
HISTORY = 64  # commands remembered for the transport delay (start time, torque) pairs
HIST0 = 7
STATE_SIZE = HIST0 + 2 * HISTORY


def initial_state(theta: float = 0.0) -> np.ndarray:
    """At rest at θ, bristles relaxed, no command yet."""
    s = np.zeros(STATE_SIZE)
    s[TH] = s[TH_L] = theta
    s[HIST0::2] = -np.inf  # no command has started yet
    return s


@njit(cache=True, inline="always")
def external_torque(theta: float, p: np.ndarray, tab: np.ndarray) -> float:
    """Load + cogging torque at the motor [N m] (rigid axis; see `_motor_torque`)."""
    return float(p[LOAD] + _cogging(theta, tab))


@njit(cache=True, inline="always")
def _cogging(theta: float, tab: np.ndarray) -> float:
    t = 0.0
    for i in range(tab.shape[0]):
        if tab[i, 0] == TAB_COGGING:
            t += tab[i, 1] * math.sin(tab[i, 2] * theta + tab[i, 3])
    return t


@njit(cache=True, inline="always")
def friction_scale(theta_load: float, p: np.ndarray, tab: np.ndarray) -> float:
    """s(x): piecewise linear in table position x = R·θ, held beyond the end points."""
    x = p[R] * theta_load
    prev_x = 0.0
    prev_s = 1.0
    found = False
    for i in range(tab.shape[0]):
        if tab[i, 0] != TAB_POSITION_FRICTION:
            continue
        xi, si = tab[i, 1], tab[i, 2]
        if not found:
            if x <= xi:
                return float(si)
            found = True
        elif x <= xi:
            return float(prev_s + (si - prev_s) * (x - prev_x) / (xi - prev_x))
        prev_x, prev_s = xi, si
    return float(prev_s)


@njit(cache=True, inline="always")
def _friction(omega_load: float, z: float, scale: float, p: np.ndarray) -> tuple[float, float]:
    """(F, a): LuGre force of eq. (2) with g scaled by s(x), and the decay rate σ0|v|/(s·g).

    Without a position-dependent friction s = 1 exactly, and a/1 is a: the division is
    skipped (it is on the sub-step's critical path), the result the same to the bit.
    """
    v = p[R] * omega_load
    a = bristle_rate_coefficient(v, p)
    if scale != 1.0:
        a = a / scale
    return float(p[S0] * z + p[S1] * (v - a * z) + p[S2] * v), a


@njit(cache=True, inline="always")
def _rates(theta: float, omega: float, z: float, torque: float, p: np.ndarray,
           tab: np.ndarray) -> tuple[float, float, float]:
    """(dω/dt, F, a) of the rigid axis."""
    scale = friction_scale(theta, p, tab)
    f, a = _friction(omega, z, scale, p)
    return float((p[GAIN] * torque + external_torque(theta, p, tab) - p[R] * f) / p[JT]), f, a


@njit(cache=True, inline="always")
def accel(theta: float, omega: float, z: float, torque: float, p: np.ndarray,
          cog: np.ndarray) -> tuple[float, float]:
    """(dω/dt, F): angular acceleration and friction force at a state (rigid axis)."""
    acc, f, _a = _rates(theta, omega, z, torque, p, cog)
    return acc, f


@njit(cache=True, inline="always")
def coupling_torque(dtheta: float, domega: float, p: np.ndarray) -> float:
    """Spring and damper between motor and table, with the backlash dead band."""
    half = 0.5 * p[BACKLASH]
    if dtheta > half:
        return float(p[STIFFNESS] * (dtheta - half) + p[DAMPING] * domega)
    if dtheta < -half:
        return float(p[STIFFNESS] * (dtheta + half) + p[DAMPING] * domega)
    return 0.0


@njit(cache=True)
def _two_mass_rates(thm: float, omm: float, thl: float, oml: float, z: float, torque: float,
                    p: np.ndarray, tab: np.ndarray) -> tuple[float, float, float, float]:
    """(motor accel, load accel, F, a) of the two-mass axis."""
    jl = p[LOAD_SHARE] * p[JT]
    jm = p[JT] - jl
    tc = coupling_torque(thm - thl, omm - oml, p)
    f, a = _friction(oml, z, friction_scale(thl, p, tab), p)
    acc_m = float((p[GAIN] * torque + _cogging(thm, tab) - tc) / jm)
    acc_l = float((tc + p[LOAD] - p[R] * f) / jl)
    return acc_m, acc_l, f, a


@njit(cache=True)
def _command_at(state: np.ndarray, tau: float) -> float:
    """The command acting at plant time τ: the newest one started at or before τ."""
    best_t = -np.inf
    best_u = 0.0
    for i in range(HISTORY):
        t_i = state[HIST0 + 2 * i]
        if best_t < t_i <= tau:
            best_t = t_i
            best_u = state[HIST0 + 2 * i + 1]
    return float(best_u) if best_t > -np.inf else 0.0


@njit(cache=True, inline="always")
def push_command(state: np.ndarray, torque: float) -> None:
    """Record ``torque`` as commanded from now on (the delay effect's history)."""
    head = int(state[HEAD]) % HISTORY
    state[HIST0 + 2 * head] = state[TIME]
    state[HIST0 + 2 * head + 1] = torque
    state[HEAD] = head + 1


@njit(cache=True, inline="always")
def _rigid_midpoint(th: float, om: float, z: float, u: float, h: float, p: np.ndarray,
                    tab: np.ndarray) -> tuple[float, float, float]:
    """(θ, ω, z) at the middle of a rigid sub-step of length h: θ and ω by eq. (1) with
    the rates at its start, z by eq. (3) solved exactly (`friction.relax`)."""
    acc0, _f, a0 = _rates(th, om, z, u, p, tab)
    return th + 0.5 * h * om, om + 0.5 * h * acc0, relax(z, p[R] * om, a0, 0.5 * h)


@njit(cache=True, inline="always")
def _rigid_substep(th: float, om: float, z: float, mid: tuple[float, float, float], u: float,
                   h: float, p: np.ndarray, tab: np.ndarray) -> tuple[float, float, float]:
    """(θ, ω, z) after the rigid sub-step from (θ, ω, z), given its midpoint ``mid``: the
    rates of eq. (1) and the decay rate of eq. (3) taken there."""
    th_m, om_m, z_m = mid
    acc_m, _f, a_m = _rates(th_m, om_m, z_m, u, p, tab)
    return th + h * om_m, om + h * acc_m, relax(z, p[R] * om_m, a_m, h)


@njit(cache=True, inline="always")
def substeps(dt: float, nsub: int, p: np.ndarray) -> int:
    """The number of sub-steps `advance` makes of a period dt."""
    return max(nsub, math.ceil(float(dt * p[SUBSTEP_RATE])))


def pairable(dt: float, nsub: int, pa: np.ndarray, pb: np.ndarray) -> bool:
    """Whether `advance_pair` may advance these two axes: rigid, no transport delay, the
    same number of sub-steps."""
    return (all(p[TWO_MASS] == 0.0 and p[DELAY] <= 0.0 for p in (pa, pb))
            and substeps(dt, nsub, pa) == substeps(dt, nsub, pb))


@njit(cache=True, inline="always")
def advance_pair(sa: np.ndarray, ua: float, pa: np.ndarray, taba: np.ndarray, sb: np.ndarray,
                 ub: float, pb: np.ndarray, tabb: np.ndarray, dt: float, nsub: int) -> None:
    """`advance` of two `pairable` axes at once, their sub-steps interleaved.

    Each sub-step is one long chain of dependent operations; the two axes' chains are
    independent, so with their halves side by side the processor overlaps them.  Each
    axis' arithmetic is `advance`'s, to the bit.
    """
    push_command(sa, ua)
    push_command(sb, ub)
    n = substeps(dt, nsub, pa)
    h = dt / n
    tha, oma, za = sa[TH], sa[OM], sa[Z]
    thb, omb, zb = sb[TH], sb[OM], sb[Z]
    for _i in range(n):
        mida = _rigid_midpoint(tha, oma, za, ua, h, pa, taba)
        midb = _rigid_midpoint(thb, omb, zb, ub, h, pb, tabb)
        tha, oma, za = _rigid_substep(tha, oma, za, mida, ua, h, pa, taba)
        thb, omb, zb = _rigid_substep(thb, omb, zb, midb, ub, h, pb, tabb)
    for s, th, om, z in ((sa, tha, oma, za), (sb, thb, omb, zb)):
        s[TH] = s[TH_L] = th
        s[OM] = s[OM_L] = om
        s[Z] = z
        s[TIME] = s[TIME] + dt


@njit(cache=True, inline="always")
def advance(state: np.ndarray, torque: float, dt: float, nsub: int, p: np.ndarray,
            tab: np.ndarray) -> None:
    """Advance ``state`` in place by dt with a new command held from now on."""
    push_command(state, torque)
    delay = p[DELAY]
    n = substeps(dt, nsub, p)
    h = dt / n
    t0 = state[TIME]
    r = p[R]
    if p[TWO_MASS] == 0.0:
        th, om, z = state[TH], state[OM], state[Z]
        u = torque
        for i in range(n):
            if delay > 0.0:
                u = _command_at(state, t0 + (i + 0.5) * h - delay)
            mid = _rigid_midpoint(th, om, z, u, h, p, tab)
            th, om, z = _rigid_substep(th, om, z, mid, u, h, p, tab)
        state[TH] = state[TH_L] = th
        state[OM] = state[OM_L] = om
        state[Z] = z
    else:
        thm, omm, thl, oml, z = state[TH], state[OM], state[TH_L], state[OM_L], state[Z]
        u = torque
        for i in range(n):
            if delay > 0.0:
                u = _command_at(state, t0 + (i + 0.5) * h - delay)
            am0, al0, _f, a0 = _two_mass_rates(thm, omm, thl, oml, z, u, p, tab)
            omm_m = omm + 0.5 * h * am0
            oml_m = oml + 0.5 * h * al0
            thm_m = thm + 0.5 * h * omm
            thl_m = thl + 0.5 * h * oml
            z_m = relax(z, r * oml, a0, 0.5 * h)
            am, al, _f, a_m = _two_mass_rates(thm_m, omm_m, thl_m, oml_m, z_m, u, p, tab)
            thm = thm + h * omm_m
            thl = thl + h * oml_m
            omm = omm + h * am
            oml = oml + h * al
            z = relax(z, r * oml_m, a_m, h)
        state[TH], state[OM], state[TH_L], state[OM_L], state[Z] = thm, omm, thl, oml, z
    state[TIME] = t0 + dt


@njit(cache=True, inline="always")
def friction_force(state: np.ndarray, p: np.ndarray, tab: np.ndarray) -> float:
    """The friction force F [N] at a state (ground truth)."""
    f, _a = _friction(state[OM_L], state[Z], friction_scale(state[TH_L], p, tab), p)
    return f


@njit(cache=True, inline="always")
def encoder_counts(theta: float, p: np.ndarray) -> int:
    """Multi-turn integer encoder reading: floor(θ · counts/rev / 2π)."""
    return math.floor(theta * float(p[CPR]) / math.tau)


@njit(cache=True, inline="always")
def read_encoder(state: np.ndarray, p: np.ndarray, tab: np.ndarray) -> int:
    """What the motor encoder reports: its angle plus the cyclic reading error, quantised."""
    theta = state[TH]
    for i in range(tab.shape[0]):
        if tab[i, 0] == TAB_ENCODER:
            theta += tab[i, 1] * math.sin(tab[i, 2] * state[TH] + tab[i, 3])
    return encoder_counts(theta, p)


def simulate_open_loop(state0: np.ndarray, torques: np.ndarray, dt: float, nsub: int,
                       p: np.ndarray, tab: np.ndarray) -> np.ndarray:
    """[θ, ω, z] after each period for a torque sequence (tests, convergence study)."""
    state = initial_state()
    state[: len(state0)] = state0
    if len(state0) >= 2:
        state[TH_L], state[OM_L] = state[TH], state[OM]
    out = np.empty((len(torques), 3))
    for k, t in enumerate(torques):
        advance(state, float(t), dt, nsub, p, tab)
        out[k] = state[:3]
    return out
