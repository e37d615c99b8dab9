"""The inverse-dynamics torque residual: recorded torque minus the torque the model needs.

Rigid axis of the plant (`plant.dynamics`) with the model's extra terms:

    g·u(t − d) = Jt·ω̇ + R·F(v, z) − T_ext(θ),   v = R·ω,   F, z: LuGre eq. (2)-(3)

(position_friction scales g(v) of eq. (3) by s(x)), so the residual
r = u − (Jt·ω̇ + R·F − T_ext)/g is zero for a perfect model.

- ω̇ from the counts: the equation is sampled with the central second difference,
  which is exactly the triangular-weighted mean of ω̇ over [k−1, k+1]; every other
  term is averaged with the same weights (for the zero-order-held torque that is
  (u_{k−1}+u_k)/2), so the sampled equation holds without a discretisation error.
  One count is 2.5e-5 rad: the raw second differences are noisy, so the whole equation
  is passed through one zero-phase low-pass S (Butterworth, forward-backward).  S is
  linear and time-invariant, hence S[Jt·D²θ] = Jt·D²(Sθ) exactly, and every term of
  the filtered equation has the same bandwidth.
- F and z along the motion `motion.reconstruct` gives (the model driven by the
  recorded torque, pinned to the counts), with eq. (3) solved exactly per sub-step
  (`plant.friction.relax`): the bristle state needs the sub-count vibration that the
  counts cannot show.  `friction_along` also gives the friction's sensitivities to the
  LuGre levels, the Stribeck velocity, σ2 and a friction scale along the travel, in
  the same pass (tangent-linear recursion of eq. (3)).

Samples near the ends, near missing cycles and near cycles of irregular length are
masked, as the filter's transients and the uniform-step differences are wrong there;
so are the samples before the bristle state has forgotten its unknown value at the
start of the log (``MEMORY`` e-foldings of eq. (3)'s decay): while the axis sticks,
a constant torque and a bristle deflection are the same thing.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from scipy import signal

from servohil.analysis.motion import SUBSTEPS, Motion, substep_torque
from servohil.numba_start import njit
from servohil.plant import params as P
from servohil.plant.machine import Axis

DEFAULT_BANDWIDTH_HZ = 50.0  # S: the equation filter
IRREGULAR_PERIOD = 0.05  # a cycle longer or shorter than Ts by this fraction is masked
MEMORY = 5.0  # e-foldings of the bristle state's unknown start before a sample is used

# friction sensitivities computed by `friction_along`, in this order, then the knots
SENS_FC_POS, SENS_FS_POS, SENS_FC_NEG, SENS_FS_NEG, SENS_LOG_VS, SENS_SIGMA2 = range(6)
N_SENS_LUGRE = 6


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
    """The model-independent part: measured and smoothed motion and torque of one axis."""

    ts: float
    fc: float
    theta: np.ndarray  # measured angle [rad] (gaps interpolated)
    theta_f: np.ndarray  # S θ
    omega: np.ndarray  # D S θ [rad/s]
    alpha: np.ndarray  # D² S θ [rad/s²]
    u: np.ndarray  # (u_{k−1} + u_k)/2 [N m], unfiltered
    u_f: np.ndarray  # S u
    mask: np.ndarray  # samples fit for analysis
    reversals: np.ndarray  # sample indices where the smoothed velocity changes sign
    measured: np.ndarray  # the measured angle, NaN where a cycle was missed
    applied: np.ndarray  # u_k, the torque acting during [k, k+1) [N m]
    dt: np.ndarray  # length of cycle k [s]
    restart: np.ndarray  # True at the first sample of each segment of a log cut in pieces

    @property
    def n(self) -> int:
        return self.theta.size

    @property
    def t(self) -> np.ndarray:
        return np.arange(self.n) * self.ts


def irregular(dt: np.ndarray, ts: float) -> np.ndarray:
    """The cycles whose real length is off Ts by more than `IRREGULAR_PERIOD` (masked)."""
    return np.abs(dt - ts) > IRREGULAR_PERIOD * ts


def rms(x: np.ndarray) -> float:
    """RMS of x; NaN for no samples (nothing was compared)."""
    return float(np.sqrt(np.mean(x**2))) if x.size else math.nan


def _near(bad: np.ndarray, g: int) -> np.ndarray:
    if not bad.any():
        return np.zeros(bad.size, bool)
    return np.convolve(bad.astype(float), np.ones(2 * g + 1), mode="same") > 0


def signals(theta: np.ndarray, applied: np.ndarray, ts: float,
            fc: float = DEFAULT_BANDWIDTH_HZ, dt: np.ndarray | None = None,
            restart: np.ndarray | None = None) -> Signals:
    """Smooth and differentiate one axis; ``theta`` may have NaN for missing cycles,
    ``dt`` the cycles' real lengths (a realtime log), else Ts each; ``restart`` marks
    the first sample of each segment of a log analysed in pieces (the samples near a
    cut are masked like those near a gap)."""
    measured = np.asarray(theta, dtype=np.float64)
    theta = measured.copy()
    n = theta.size
    g = guard_samples(fc, ts)
    dt = np.full(n, ts) if dt is None else np.asarray(dt, dtype=np.float64)
    restart = np.zeros(n, bool) if restart is None else np.asarray(restart, bool)
    missing = ~np.isfinite(theta)
    mask = ~_near(missing | restart | irregular(dt, ts), g)
    if missing.all():  # no position at all: nothing to interpolate, every sample masked
        theta[:] = 0.0
    elif missing.any():
        idx = np.arange(n)
        theta[missing] = np.interp(idx[missing], idx[~missing], theta[~missing])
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
    return Signals(ts, fc, theta, thf, omega, alpha, u_mid, lowpass(u_mid, fc, ts), mask, rev,
                   measured, u, dt, restart)


def derivatives(theta: np.ndarray, ts: float) -> tuple[np.ndarray, np.ndarray]:
    """(ω, ω̇): central first and second differences (ends copied from their neighbours)."""
    omega = np.gradient(theta, ts)
    alpha = np.empty(theta.size)
    alpha[1:-1] = (theta[2:] - 2 * theta[1:-1] + theta[:-2]) / ts**2
    alpha[0], alpha[-1] = alpha[1], alpha[-2]
    return omega, alpha


@njit(cache=True, inline="always")
def _segment(x, xs):
    """(i, w): x lies between xs[i] and xs[i+1] at fraction w (held beyond the ends)."""
    m = xs.size
    if x <= xs[0]:
        return 0, 0.0
    if x >= xs[m - 1]:
        return m - 2, 1.0
    i = 0
    while x > xs[i + 1]:
        i += 1
    return i, (x - xs[i]) / (xs[i + 1] - xs[i])


@njit(cache=True, nogil=True)
def _friction_along(v_sub, theta, dt, restart, p, xs, ss, knots, nsens, z0, f_out, z_out,
                    df_out, mem_out):
    """F̄_k (the triangular mean of F over [k−1, k+1]) and z_k along the sub-step
    velocities; with nsens > 0 also ∂F̄/∂q for q = (fc+, fs+, fc−, fs−, ln vs, σ2,
    friction scale at each knot); mem_out[k] = ∫ σ0|v|/(s·g) dt up to sample k, how
    many e-foldings of the bristle state's initial value are forgotten.  At a restart
    (a segment's first sample) z starts again from zero, and so does its memory."""
    n, nsub = v_sub.shape
    mem = 0.0
    r = p[P.R]
    s0, s1, s2, vs = p[P.S0], p[P.S1], p[P.S2], p[P.VS]
    nk = nsens - N_SENS_LUGRE if nsens > 0 else 0
    z = z0
    dz = np.zeros(max(nsens, 1))
    da = np.zeros(max(nsens, 1))
    prev_a = np.zeros(max(nsens, 1))  # Σ_j w_j ∂F_j of the previous cycle
    cur_a = np.zeros(max(nsens, 1))
    cur_b = np.zeros(max(nsens, 1))
    prev_f = 0.0
    inv = 1.0 / nsub
    for k in range(n):
        first = k == 0 or restart[k]
        if restart[k] and k > 0:
            z = 0.0
            mem = 0.0
            for q in range(nsens):
                dz[q] = 0.0
        z_out[k] = z
        mem_out[k] = mem
        h = dt[k] * inv
        th = theta[k]
        fa = 0.0  # Σ (j+.5)/nsub·F_j: the weights of the window of sample k+1
        fb = 0.0  # Σ (1 − (j+.5)/nsub)·F_j: the window of sample k
        for q in range(nsens):
            cur_a[q] = 0.0
            cur_b[q] = 0.0
        for j in range(nsub):
            vj = v_sub[k, j]
            w = r * vj
            x = r * (th + 0.5 * h * vj)
            th += h * vj
            scale = 1.0
            if xs.size > 0:
                if xs.size == 1:
                    scale = ss[0]
                else:
                    i, t = _segment(x, xs)
                    scale = ss[i] + (ss[i + 1] - ss[i]) * t
            av = abs(w)
            if w > 0.0:
                fc, fs = p[P.FCP], p[P.FSP]
            else:
                fc, fs = p[P.FCN], p[P.FSN]
            e_s = math.exp(-av / vs)
            g = fc + (fs - fc) * e_s
            a = s0 * av / (scale * g) if av > 0.0 else 0.0
            ah = a * h
            mem += ah
            if ah < 1e-9:
                zn = z + w * h * (1.0 - 0.5 * ah)
                e = -ah
            else:
                e = math.expm1(-ah)
                zn = z + e * z - w * e / a
            f = s0 * 0.5 * (z + zn) + s1 * (zn - z) / h + s2 * w
            wa = (j + 0.5) * inv
            fa += wa * f
            fb += (1.0 - wa) * f
            if nsens > 0:
                # ∂z'/∂z and ∂z'/∂a of the exact update z' = z(1+e) − w·e/a, e = expm1(−ah)
                if ah < 1e-4:
                    dzdz = 1.0 - ah
                    dzda = -h * z + w * (-0.5 * h * h + a * h * h * h / 3.0)
                else:
                    dzdz = 1.0 + e
                    dzda = -h * (1.0 + e) * z + w * (ah * (1.0 + e) + e) / (a * a)
                for q in range(nsens):
                    da[q] = 0.0
                if a > 0.0:
                    ag = -a / g
                    if w > 0.0:
                        da[SENS_FC_POS] = ag * (1.0 - e_s)
                        da[SENS_FS_POS] = ag * e_s
                    else:
                        da[SENS_FC_NEG] = ag * (1.0 - e_s)
                        da[SENS_FS_NEG] = ag * e_s
                    da[SENS_LOG_VS] = ag * (fs - fc) * e_s * av / vs
                    if nk == 1:
                        da[N_SENS_LUGRE] = -a
                    elif nk > 1:
                        i, t = _segment(x, knots)
                        da[N_SENS_LUGRE + i] = -a * (1.0 - t)
                        da[N_SENS_LUGRE + i + 1] = -a * t
                for q in range(nsens):
                    dzn = dzdz * dz[q] + dzda * da[q]
                    dfq = s0 * 0.5 * (dz[q] + dzn) + s1 * (dzn - dz[q]) / h
                    if q == SENS_SIGMA2:
                        dfq += w
                    cur_a[q] += wa * dfq
                    cur_b[q] += (1.0 - wa) * dfq
                    dz[q] = dzn
            z = zn
        # sample k: the second half of cycle k−1's window and the first half of cycle k's
        f_out[k] = 2.0 * fb * inv if first else (prev_f + fb) * inv
        for q in range(nsens):
            df_out[k, q] = 2.0 * cur_b[q] * inv if first else (prev_a[q] + cur_b[q]) * inv
            prev_a[q] = cur_a[q]
        prev_f = fa


def scale_points(tab: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    rows = tab[tab[:, 0] == P.TAB_POSITION_FRICTION]
    return rows[:, 1].copy(), rows[:, 2].copy()


def friction_along(motion: Motion, p: np.ndarray, tab: np.ndarray,
                   knots: np.ndarray | None = None, sensitivities: bool = False,
                   span: tuple[int, int] | None = None, z0: float = 0.0,
                   memory: bool = False) -> tuple[np.ndarray, ...]:
    """(F̄ [N], z [m], ∂F̄/∂q) of a model's friction along the reconstructed motion
    (over the samples ``span`` = (k0, k1), starting from z0, if given).

    ``knots`` [m]: the table positions of a multiplicative friction scale whose
    sensitivities are wanted (`SENS_*`, then one per knot); ``memory``: also the
    e-foldings of z's initial value forgotten by each sample."""
    xs, ss = scale_points(tab)
    knots = np.zeros(0) if knots is None else np.asarray(knots, dtype=np.float64)
    nsens = N_SENS_LUGRE + knots.size if sensitivities else 0
    k0, k1 = span or (0, motion.theta.size)
    n = k1 - k0
    f, z, mem = np.empty(n), np.empty(n), np.empty(n)
    df = np.empty((n, nsens))
    _friction_along(motion.v_sub[k0:k1], motion.theta[k0:k1], motion.dt[k0:k1],
                    motion.restart[k0:k1], p, xs, ss, knots, nsens, z0, f, z, df, mem)
    if memory:
        return f, z, df, mem
    return f, z, df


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


@njit(cache=True, nogil=True)
def _delayed(u, lag, nsub, out):
    n = u.size
    prev = 0.0
    for k in range(n):
        fa = fb = 0.0
        for j in range(nsub):
            tau = substep_torque(u, k, j, nsub, lag)
            w = (j + 0.5) / nsub
            fa += w * tau
            fb += (1.0 - w) * tau
        out[k] = (prev + fb) / nsub if k > 0 else 2.0 * fb / nsub
        prev = fa


def delayed_torque(applied: np.ndarray, delay: float, ts: float,
                   nsub: int = SUBSTEPS) -> np.ndarray:
    """The triangular mean over [k−1, k+1] of the torque acting with a transport delay
    [s] (for no delay: (u_{k−1}+u_k)/2), sub-step by sub-step as `motion` integrates it."""
    out = np.empty(applied.size)
    _delayed(np.ascontiguousarray(applied, dtype=np.float64), delay / ts, nsub, out)
    return out


@dataclass
class Residual:
    """The filtered torque residual of one axis under one model, with its parts."""

    r: np.ndarray  # S[u(t−d)] − S[need]  [N m]
    need: np.ndarray  # S[need]
    friction: np.ndarray  # F̄ along the motion [N] (unfiltered)
    z: np.ndarray  # bristle state [m]
    friction_f: np.ndarray  # S[R·F̄]/g  [N m]
    gain: float
    motion: Motion  # the motion the friction was computed along
    theta: np.ndarray | None = None  # the true angle the model infers from the reading
    determined: np.ndarray | None = None  # samples where z no longer depends on its start

    def rms(self, mask: np.ndarray) -> float:
        """RMS of the residual on ``mask``; NaN where it selects nothing."""
        return rms(self.r[mask])


def friction_torque(sig: Signals, f: np.ndarray, p: np.ndarray) -> np.ndarray:
    """S[R·F̄]/g [N m]."""
    return lowpass(p[P.R] * f, sig.fc, sig.ts) / p[P.GAIN]


def friction_residual(sig: Signals, base: Residual, axis: Axis) -> np.ndarray:
    """The residual of ``axis`` when it differs from base's model in its friction alone
    (LuGre parameters, position_friction): only F̄ is recomputed, along base's motion."""
    p, tab = axis.kernel_params()
    f, _z, _df = friction_along(base.motion, p, tab)
    return base.r + base.friction_f - friction_torque(sig, f, p)


def residual(sig: Signals, axis: Axis, motion: Motion) -> Residual:
    """r = S[u(t − d)] − S[(Jt ω̇ + R F̄ − T_ext)/g] for the model ``axis``."""
    p, tab = axis.kernel_params()
    theta, alpha = sig.theta_f, sig.alpha
    if (tab[:, 0] == P.TAB_ENCODER).any():  # the model's reading error: θ = θ_m − e(θ)
        th = theta - encoder_error(theta, tab)
        theta = theta - encoder_error(th, tab)  # one fixed-point step more
        alpha = derivatives(theta, sig.ts)[1]
    f, z, _df, mem = friction_along(motion, p, tab, memory=True)
    gain = p[P.GAIN]
    fr_f = friction_torque(sig, f, p)
    need = p[P.JT] * alpha / gain + fr_f - lowpass(external_torque(theta, p, tab), sig.fc,
                                                   sig.ts) / gain
    u = sig.u_f if p[P.DELAY] == 0 else lowpass(
        delayed_torque(sig.applied, p[P.DELAY], sig.ts), sig.fc, sig.ts)
    return Residual(u - need, need, f, z, fr_f, gain, motion, theta, mem >= MEMORY)
