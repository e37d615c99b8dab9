"""Rigid motor + ball-screw + table dynamics with LuGre friction, integrated in sub-steps.

Motion (seed eq. (1) with the friction force of eq. (2) acting through the screw):

    Jt dω/dt = gain·T + T_ext(θ) − R·F,   Jt = J + R²M,   v = R ω,

state ``[θ rad, ω rad/s, z m]``.  One sub-step of length h is the exponential
midpoint rule: explicit midpoint (RK2) for θ and ω, and the bristle state advanced
with the exact exponential solution of eq. (3) at the midpoint velocity
(`friction.relax`).  The bristle state is stiff (σ0|v|/g up to ~1.6e3 1/s at
2 rad/s); the exponential update removes that limit, and the remaining stiffest mode
is pre-sliding (≈77 Hz, damping rate R²σ1/Jt ≈ 820 1/s), which the default 100 µs
sub-step resolves with |hλ| ≈ 0.05.  Second order: tests/test_plant.py shows the
error falling ~4× per halving of h.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from servohil.plant.friction import bristle_rate_coefficient, relax
from servohil.plant.params import CPR, GAIN, JT, LOAD, S0, S1, S2, R

TWO_PI = 2.0 * math.pi


@njit(cache=True)
def external_torque(theta: float, p, cog) -> float:
    """Torque of the extra effects that act on the motor shaft [N m]: load + cogging."""
    t = p[LOAD]
    for i in range(cog.shape[0]):
        t += cog[i, 0] * math.sin(cog[i, 1] * theta + cog[i, 2])
    return t


@njit(cache=True)
def _rates(theta, omega, z, torque, p, cog):
    """(dω/dt, F, a): acceleration, friction force and bristle decay rate σ0|v|/g."""
    v = p[R] * omega
    a = bristle_rate_coefficient(v, p)
    f = p[S0] * z + p[S1] * (v - a * z) + p[S2] * v
    return (p[GAIN] * torque + external_torque(theta, p, cog) - p[R] * f) / p[JT], f, a


@njit(cache=True)
def accel(theta: float, omega: float, z: float, torque: float, p, cog):
    """(dω/dt, F): angular acceleration and friction force at a state."""
    acc, f, _a = _rates(theta, omega, z, torque, p, cog)
    return acc, f


@njit(cache=True)
def advance(state, torque: float, dt: float, nsub: int, p, cog) -> None:
    """Advance ``state`` = [θ, ω, z] in place by dt under constant commanded torque."""
    h = dt / nsub
    th = state[0]
    om = state[1]
    z = state[2]
    r = p[R]
    for _ in range(nsub):
        acc0, _f, a0 = _rates(th, om, z, torque, p, cog)
        om_m = om + 0.5 * h * acc0
        th_m = th + 0.5 * h * om
        z_m = relax(z, r * om, a0, 0.5 * h)
        acc_m, _f, a_m = _rates(th_m, om_m, z_m, torque, p, cog)
        th = th + h * om_m
        om = om + h * acc_m
        z = relax(z, r * om_m, a_m, h)
    state[0] = th
    state[1] = om
    state[2] = z


@njit(cache=True)
def encoder_counts(theta: float, p) -> int:
    """Multi-turn integer encoder reading: floor(θ · counts/rev / 2π)."""
    return math.floor(theta * p[CPR] / TWO_PI)


def simulate_open_loop(state0, torques, dt: float, nsub: int, p, cog) -> np.ndarray:
    """States after each period for a torque sequence (for tests and the convergence study)."""
    state = np.array(state0, dtype=np.float64)
    out = np.empty((len(torques), 3))
    for k, t in enumerate(torques):
        advance(state, float(t), dt, nsub, p, cog)
        out[k] = state
    return out
