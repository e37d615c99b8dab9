"""The inverse-dynamics torque residual: recorded torque minus the torque the model needs.

Rigid axis of DESIGN.md section 3 with the model's extra terms (`plant.dynamics`):

    g·u(t − d) = Jt·ω̇ + R·F(v, z) − T_ext(θ),   v = R·ω,   F, z: LuGre eq. (2)-(3)

(position_friction scales g(v) of eq. (3) by s(x)), so the residual
r = u − (Jt·ω̇ + R·F − T_ext)/g is zero for a perfect model.  ω̇ from
quantised counts is noisy (one count is 2.5e-5 rad: raw double differences carry
~0.2 mN·m of noise per sample, the torque quantum is 0.64 mN·m), so the whole equation
is passed through one zero-phase low-pass S (Butterworth, forward-backward): S is
linear and time-invariant, hence S[Jt·ω̇] = Jt·D²(Sθ) exactly, and the terms that are
nonlinear in the motion (friction, cogging) are evaluated on the smoothed motion and
then filtered by S too, so every term of the filtered equation has the same bandwidth.
The model's bristle state z is integrated along the smoothed measured velocity with the
exact exponential update of eq. (3) (`plant.friction.relax`).  Samples near the ends
and near missing cycles are masked, as the filter's transients live there.

Alignment: u_k acts during [k, k+1); the central double difference at k sees the mean
acceleration of [k−1, k) and [k, k+1), so the torque that matches it is (u_{k−1}+u_k)/2.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from numba import njit
from scipy import signal

from servohil.plant import params as P
from servohil.plant.friction import bristle_rate_coefficient, relax
from servohil.plant.machine import Axis

DEFAULT_BANDWIDTH_HZ = 50.0  # S: the equation filter
RATE_BANDWIDTH_FACTOR = 5.0  # the decay rate σ0|v|/g needs |v| through reversals (250 Hz)


@functools.lru_cache(maxsize=16)
def _sos(fc: float, ts: float) -> np.ndarray:
    return signal.butter(2, fc, fs=1.0 / ts, output="sos")


def lowpass(x: np.ndarray, fc: float, ts: float) -> np.ndarray:
    """S: zero-phase low-pass (2nd-order Butterworth run forward and backward) along axis 0."""
    return signal.sosfiltfilt(_sos(fc, ts), x, axis=0)


def guard_samples(fc: float, ts: float) -> int:
    """Samples the filter's end transients reach (about three time constants of S)."""
    return math.ceil(3.0 / (fc * ts))


@dataclass
class Signals:
    """The model-independent part: smoothed motion and torque of one axis."""

    ts: float
    fc: float
    theta: np.ndarray  # measured angle [rad] (gaps interpolated)
    theta_f: np.ndarray  # S θ
    omega: np.ndarray  # D S θ [rad/s]
    omega_rate: np.ndarray  # velocity for the bristle decay rate (wider band than S)
    alpha: np.ndarray  # D² S θ [rad/s²]
    u: np.ndarray  # (u_{k−1} + u_k)/2 [N m], unfiltered
    u_f: np.ndarray  # S u
    mask: np.ndarray  # samples fit for analysis
    reversals: np.ndarray  # sample indices where the smoothed velocity changes sign

    @property
    def n(self) -> int:
        return self.theta.size

    @property
    def t(self) -> np.ndarray:
        return np.arange(self.n) * self.ts


def signals(theta: np.ndarray, applied: np.ndarray, ts: float,
            fc: float = DEFAULT_BANDWIDTH_HZ, fc_rate: float | None = None) -> Signals:
    """Smooth and differentiate one axis; ``theta`` may have NaN for missing cycles."""
    theta = np.asarray(theta, dtype=np.float64).copy()
    n = theta.size
    g = guard_samples(fc, ts)
    missing = ~np.isfinite(theta)
    mask = np.ones(n, bool)
    if missing.any():
        idx = np.arange(n)
        theta[missing] = np.interp(idx[missing], idx[~missing], theta[~missing])
        near = np.convolve(missing.astype(float), np.ones(2 * g + 1), mode="same") > 0
        mask &= ~near
    mask[:g] = False
    mask[n - g:] = False
    thf = lowpass(theta, fc, ts)
    omega, alpha = derivatives(thf, ts)
    u = np.asarray(applied, dtype=np.float64)
    u_mid = np.empty(n)
    u_mid[0] = u[0]
    u_mid[1:] = 0.5 * (u[1:] + u[:-1])
    s = np.signbit(omega)
    rev = np.flatnonzero(s[1:] != s[:-1]) + 1
    fc_rate = fc_rate or min(RATE_BANDWIDTH_FACTOR * fc, 0.4 / ts)
    omega_rate = np.gradient(lowpass(theta, fc_rate, ts), ts)
    return Signals(ts, fc, theta, thf, omega, omega_rate, alpha, u_mid, lowpass(u_mid, fc, ts),
                   mask, rev)


def derivatives(theta: np.ndarray, ts: float) -> tuple[np.ndarray, np.ndarray]:
    """(ω, ω̇): central first and second differences (ends copied from their neighbours)."""
    omega = np.gradient(theta, ts)
    alpha = np.empty(theta.size)
    alpha[1:-1] = (theta[2:] - 2 * theta[1:-1] + theta[:-2]) / ts**2
    alpha[0], alpha[-1] = alpha[1], alpha[-2]
    return omega, alpha


@njit(cache=True, nogil=True)
def _bristles(theta_raw, omega, theta, p, xs, ss, ts):
    """(F, z) along the measured motion: eq. (3) exactly per sample, F of eq. (2).

    The bristle state is driven by the measured displacement itself (raw increments of
    θ: in pre-sliding z is the displacement since the reversal, and differencing
    nothing but counts keeps its timing exact); only the decay rate σ0|v|/(s(x)·g(v))
    uses the smoothed velocity, where the quantisation noise of |v| would bias it.
    """
    n = omega.size
    f = np.empty(n)
    zs = np.empty(n)
    r = p[P.R]
    z = 0.0
    for k in range(n):
        scale = 1.0 if xs.size == 0 else np.interp(r * theta[k], xs, ss)
        a = bristle_rate_coefficient(r * omega[k], p) / scale
        lo, hi = max(k - 1, 0), min(k + 1, n - 1)
        v = r * (theta_raw[hi] - theta_raw[lo]) / ((hi - lo) * ts)
        f[k] = p[P.S0] * z + p[P.S1] * (v - a * z) + p[P.S2] * v
        zs[k] = z
        if k + 1 < n:
            vm = r * (theta_raw[k + 1] - theta_raw[k]) / ts
            am = bristle_rate_coefficient(0.5 * r * (omega[k] + omega[k + 1]), p) / scale
            z = _relax_rate(z, vm, am, ts)
    return f, zs


@njit(cache=True)
def _relax_rate(z, v, a, h):
    """`friction.relax` for a drive v and decay rate a that need not match in sign/size."""
    return relax(z, v, a, h)


def _scale_points(tab: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    rows = tab[tab[:, 0] == P.TAB_POSITION_FRICTION]
    return rows[:, 1].copy(), rows[:, 2].copy()


def external_torque(theta: np.ndarray, p: np.ndarray, tab: np.ndarray) -> np.ndarray:
    """Load + cogging torque T_ext(θ) [N m] (vectorised `plant.dynamics.external_torque`)."""
    t = np.full(theta.shape, p[P.LOAD])
    for kind, a, h, ph in tab:
        if kind == P.TAB_COGGING:
            t += a * np.sin(h * theta + ph)
    return t


def encoder_error(theta: np.ndarray, tab: np.ndarray) -> np.ndarray:
    e = np.zeros_like(theta)
    for kind, a, h, ph in tab:
        if kind == P.TAB_ENCODER:
            e += a * np.sin(h * theta + ph)
    return e


def shifted(x: np.ndarray, delay_samples: float) -> np.ndarray:
    """x(t − d) for a (smooth) sampled signal, linear interpolation, held at the start."""
    if delay_samples == 0:
        return x
    idx = np.arange(x.size) - delay_samples
    return np.interp(idx, np.arange(x.size), x)


@dataclass
class Residual:
    """The filtered torque residual of one axis under one model, with its parts."""

    r: np.ndarray  # S[u(t−d)] − S[need]  [N m]
    need: np.ndarray  # S[need]
    friction: np.ndarray  # F along the motion [N] (unfiltered)
    z: np.ndarray  # bristle state [m]
    friction_f: np.ndarray  # S[R·F]/g  [N m]
    gain: float

    def rms(self, mask: np.ndarray) -> float:
        return float(np.sqrt(np.mean(self.r[mask] ** 2)))


def friction_residual(sig: Signals, base: Residual, axis: Axis) -> np.ndarray:
    """The residual of ``axis`` when it differs from base's model in its friction alone
    (LuGre parameters, position_friction): only F is recomputed."""
    p, tab = axis.kernel_params()
    xs, ss = _scale_points(tab)
    f, _z = _bristles(sig.theta, sig.omega_rate, sig.theta_f, p, xs, ss, sig.ts)
    return base.r + base.friction_f - lowpass(p[P.R] * f, sig.fc, sig.ts) / base.gain


def residual(sig: Signals, axis: Axis) -> Residual:
    """r = S[u(t − d)] − S[(Jt ω̇ + R F − T_ext)/g] for the model ``axis``."""
    p, tab = axis.kernel_params()
    theta, omega, alpha = sig.theta_f, sig.omega, sig.alpha
    if (tab[:, 0] == P.TAB_ENCODER).any():  # the model's reading error: θ = θ_m − e(θ)
        th = theta - encoder_error(theta, tab)
        theta = theta - encoder_error(th, tab)  # one fixed-point step more
        omega, alpha = derivatives(theta, sig.ts)
    xs, ss = _scale_points(tab)
    theta_raw = sig.theta if theta is sig.theta_f else sig.theta - (sig.theta_f - theta)
    omega_rate = sig.omega_rate if theta is sig.theta_f else omega
    f, z = _bristles(theta_raw, omega_rate, theta, p, xs, ss, sig.ts)
    gain = p[P.GAIN]
    fr_f = lowpass(p[P.R] * f, sig.fc, sig.ts) / gain
    need = p[P.JT] * alpha / gain + fr_f - lowpass(external_torque(theta, p, tab), sig.fc,
                                                   sig.ts) / gain
    u = shifted(sig.u_f, p[P.DELAY] / sig.ts)
    return Residual(u - need, need, f, z, fr_f, gain)
