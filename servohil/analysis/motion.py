"""The motion between the encoder's counts, reconstructed with the model and the torque.

The bristle state z of the LuGre law (eq. (2)-(3)) is stiff: in pre-sliding one count
of motion (8 nm of table travel) is worth σ0·R·8 nm ≈ 0.07 mN·m of friction torque,
and the decay σ0|v|z/g of eq. (3) depends on |v|, including the sub-count vibration
that the quantised torque command excites (its steps are 0.64 mN·m, the pre-sliding
mode is at ~77 Hz).  That vibration never shows in the counts, so z integrated along a
velocity derived from the counts misses its hysteresis losses and drifts by several
counts' worth of torque after every velocity reversal.

The motion is therefore reconstructed as an observer does it: the model's own plant
kernel (`plant.dynamics.advance`, the equations the emulator integrates, with its
sub-steps), driven by the torque the drive applied plus an estimated disturbance
torque d, corrected towards the measured angle with a low-bandwidth gain (a
Luenberger observer of the states θ, ω and d; ``BANDWIDTH_HZ``).  The correction pins
the low-frequency motion to the counts; the motion above the observer's bandwidth,
the vibration included, comes from the model driven by the known torque.  The
sub-step velocities are kept: the friction of any candidate model is integrated along
them (`residual.friction_along`).  The seed's DOB (eq. (13)) is an observer of the
same kind; this one differs in running offline, at the plant's sub-steps, with a
disturbance state instead of the bristle correction.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from servohil.numba_start import njit
from servohil.plant import dynamics
from servohil.plant import params as P

BANDWIDTH_HZ = 30.0  # the observer's triple pole: above it the model's own motion counts
SUBSTEPS = dynamics.SUBSTEPS  # per cycle, as the emulator integrates the plant


@functools.lru_cache(maxsize=64)
def observer_gain(jt: float, ts: float, bandwidth_hz: float) -> tuple[float, float, float]:
    """Gains (θ, ω, d) placing the error poles of the (θ, ω, d) model at one real triple
    pole e^{−2π·f·Ts} (Ackermann's formula for the observer of a double integrator driven
    by a constant disturbance torque d)."""
    a = np.array([[1.0, ts, ts * ts / (2 * jt)], [0.0, 1.0, ts / jt], [0.0, 0.0, 1.0]])
    c = np.array([[1.0, 0.0, 0.0]])
    pole = math.exp(-2 * math.pi * bandwidth_hz * ts)
    eye = np.eye(3)
    phi = (a - pole * eye) @ (a - pole * eye) @ (a - pole * eye)
    obs = np.vstack([c, c @ a, c @ a @ a])
    gain = phi @ np.linalg.solve(obs, np.array([0.0, 0.0, 1.0]))
    return float(gain[0]), float(gain[1]), float(gain[2])


@njit(cache=True)
def _reading_error(theta, tab):
    e = 0.0
    for i in range(tab.shape[0]):
        if tab[i, 0] == P.TAB_ENCODER:
            e += tab[i, 1] * math.sin(tab[i, 2] * theta + tab[i, 3])
    return e


@njit(cache=True)
def substep_torque(u, k, j, nsub, lag):
    """The mean command over sub-step j of cycle k when the command that acts at time t
    is the one that started at t − lag [cycles]: a switch inside the sub-step is shared
    by the time on each side of it (commands before the first count as zero)."""
    a = k + j / nsub - lag
    m = math.floor(a)
    frac = (a + 1.0 / nsub) - (m + 1)  # of the sub-step after the next command starts
    n = u.size
    cur = u[min(m, n - 1)] if m >= 0 else 0.0
    if frac <= 0.0:
        return cur
    nxt = u[min(m + 1, n - 1)] if m + 1 >= 0 else 0.0
    f = frac * nsub
    return (1.0 - f) * cur + f * nxt


@njit(cache=True, nogil=True)
def _start(state, theta_m, dt, k):
    """The observer's state at rest-free start k: at the reading, moving at the speed of
    the next readings, bristles relaxed (their start is masked: `residual.MEMORY`)."""
    for i in range(dynamics.STATE_SIZE):
        state[i] = 0.0
    for i in range(dynamics.HISTORY):
        state[dynamics.HIST0 + 2 * i] = -np.inf
    n = theta_m.size
    j = min(k + 5, n - 1)
    while j > k and np.isnan(theta_m[j]):
        j -= 1
    om = (theta_m[j] - theta_m[k]) / ((j - k) * dt[k]) if j > k else 0.0
    state[dynamics.TH] = state[dynamics.TH_L] = theta_m[k]
    state[dynamics.OM] = state[dynamics.OM_L] = om


@njit(cache=True, nogil=True)
def _observe(theta_m, u, restart, dt, nsub, p, p_nodelay, tab, gain, th_out, om_out, d_out,
             v_sub):
    """Run the observer; v_sub[k, j] is the mean (load-side) velocity of sub-step j of
    cycle k, th_out/om_out/d_out the corrected estimates at each sample.  At a restart
    (the first sample of a segment of a log) the state starts again from the reading."""
    n = theta_m.size
    state = np.zeros(dynamics.STATE_SIZE)
    d = 0.0
    delay = p[P.DELAY]
    started = False
    for k in range(n):
        y = theta_m[k]
        if (restart[k] or not started) and not np.isnan(y):
            _start(state, theta_m, dt, k)
            started = True
        elif started and not np.isnan(y):
            e = y - (state[dynamics.TH] + _reading_error(state[dynamics.TH], tab))
            state[dynamics.TH] += gain[0] * e
            state[dynamics.TH_L] += gain[0] * e
            state[dynamics.OM] += gain[1] * e
            state[dynamics.OM_L] += gain[1] * e
            d += gain[2] * e
        th_out[k] = state[dynamics.TH]
        om_out[k] = state[dynamics.OM]
        d_out[k] = d
        h = dt[k] / nsub
        for j in range(nsub):
            cmd = u[k] if delay == 0.0 else substep_torque(u, k, j, nsub, delay / dt[k])
            om0 = state[dynamics.OM_L]
            dynamics.advance(state, cmd + d, h, 1, p_nodelay, tab)
            v_sub[k, j] = 0.5 * (om0 + state[dynamics.OM_L])


@dataclass
class Motion:
    """The reconstructed motion of one axis under one model."""

    theta: np.ndarray  # θ̂ at each sample [rad]
    omega: np.ndarray  # ω̂ at each sample [rad/s]
    disturbance: np.ndarray  # d̂, torque the observer added to the command [N m]
    v_sub: np.ndarray  # (n, nsub) mean load-side velocity per sub-step [rad/s]
    dt: np.ndarray  # cycle lengths [s]
    restart: np.ndarray  # True at the first sample of each segment of the log

    @property
    def nsub(self) -> int:
        return self.v_sub.shape[1]


def reconstruct(theta_m: np.ndarray, applied: np.ndarray, dt: np.ndarray, p: np.ndarray,
                tab: np.ndarray, bandwidth_hz: float = BANDWIDTH_HZ,
                nsub: int = SUBSTEPS, restart: np.ndarray | None = None) -> Motion:
    """The observer run over one axis' log; ``theta_m`` is NaN where a cycle was missed,
    ``restart`` marks the first sample of each segment (a log analysed in pieces)."""
    n = theta_m.size
    ts = float(np.median(dt))
    gain = np.array(observer_gain(float(p[P.JT]), ts, bandwidth_hz))
    p0 = p.copy()
    p0[P.DELAY] = 0.0
    th, om, d = np.empty(n), np.empty(n), np.empty(n)
    v_sub = np.empty((n, nsub))
    restart = np.zeros(n, bool) if restart is None else np.asarray(restart, bool)
    _observe(np.ascontiguousarray(theta_m, dtype=np.float64),
             np.ascontiguousarray(applied, dtype=np.float64), restart,
             np.ascontiguousarray(dt, dtype=np.float64), nsub, p, p0, tab, gain, th, om, d,
             v_sub)
    return Motion(th, om, d, v_sub, np.asarray(dt, dtype=np.float64), restart)
