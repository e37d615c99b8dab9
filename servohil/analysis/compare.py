"""Compare: the model driven by the recorded torque against the measured motion.

- simulation: the model's plant kernel (`plant.dynamics.advance`, as the emulator runs
  it) from rest, fed the torque the drive applied, u_k = c_{k−1};
- k-step-ahead prediction: from the measured state at k (smoothed θ, ω; the model's
  bristle state along the measured motion) H cycles ahead with the recorded torque;
- fit % as MATLAB's ``compare``: 100·(1 − ‖y − ŷ‖/‖y − mean y‖), RMS in counts;
- residual tests as MATLAB's ``resid``: autocorrelation of the torque residual and its
  cross-correlation with the input, with 99 % bounds ±2.58/√N, on the residual
  sampled at the filter's Nyquist rate (so N counts independent samples of noise).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from servohil.analysis import stats
from servohil.analysis.residual import Residual, Signals
from servohil.plant import dynamics
from servohil.plant.machine import Axis

CLOSED_LOOP_WARNING = ("closed-loop data: the torque depends on past errors, so residual and "
                       "input correlate at negative lags (input after residual) even for a "
                       "perfect model; read only the lags >= 0")
PREDICTION_NSUB = 2  # plant sub-steps per cycle in simulation and predictions (exact
# bristles, RK2 at 0.5 ms: the pre-sliding mode at |hλ| ≈ 0.4)


@njit(cache=True, nogil=True)
def _simulate(u, ts, nsub, p, tab, out):
    state = np.zeros(dynamics.STATE_SIZE)
    for i in range(dynamics.HISTORY):
        state[dynamics.HIST0 + 2 * i] = -np.inf
    for k in range(u.size):
        out[k] = state[0]
        dynamics.advance(state, u[k], ts, nsub, p, tab)


@njit(cache=True, nogil=True)
def _predict(theta, omega, z, u, starts, horizon, ts, nsub, p, tab, out):
    for j in range(starts.size):
        k = starts[j]
        state = np.zeros(dynamics.STATE_SIZE)
        for i in range(dynamics.HISTORY):
            state[dynamics.HIST0 + 2 * i] = -np.inf
        if p[dynamics.DELAY] > 0.0:  # the commands already on their way
            m0 = max(0, k - dynamics.HISTORY + 1)
            for m in range(m0, k):
                state[dynamics.TIME] = m * ts
                dynamics.push_command(state, u[m])
        state[dynamics.TIME] = k * ts
        state[0] = state[3] = theta[k]
        state[1] = state[4] = omega[k]
        state[2] = z[k]
        for m in range(k, k + horizon):
            dynamics.advance(state, u[m], ts, nsub, p, tab)
        out[j] = state[0]


def fit_percent(y: np.ndarray, yhat: np.ndarray) -> float:
    d = np.linalg.norm(y - y.mean())
    return float(100.0 * (1.0 - np.linalg.norm(y - yhat) / d)) if d > 0 else math.nan


def simulation(axis: Axis, applied: np.ndarray, ts: float) -> np.ndarray:
    """θ [rad] of the model from rest, driven by the applied torque."""
    p, tab = axis.kernel_params()
    out = np.empty(applied.size)
    _simulate(np.ascontiguousarray(applied, dtype=np.float64), ts, PREDICTION_NSUB, p, tab, out)
    return out


def prediction(axis: Axis, sig: Signals, res: Residual, applied: np.ndarray, horizon: int,
               max_starts: int = 20_000) -> tuple[np.ndarray, np.ndarray]:
    """(end indices, predicted θ there) of H-step predictions from the masked samples."""
    p, tab = axis.kernel_params()
    ok = np.flatnonzero(sig.mask[: sig.n - horizon])
    starts = ok[:: max(1, -(-ok.size // max_starts))].astype(np.int64)
    out = np.empty(starts.size)
    _predict(sig.theta_f, sig.omega, res.z, np.ascontiguousarray(applied, dtype=np.float64),
             starts, horizon, sig.ts, PREDICTION_NSUB, p, tab, out)
    return starts + horizon, out


def resid_tests(r: np.ndarray, u: np.ndarray, mask: np.ndarray, fc: float, ts: float,
                lags: int = 25) -> dict:
    """Whiteness of r and its cross-correlation with u (MATLAB ``resid``), 99 % bounds."""
    step = max(1, round(1.0 / (2.0 * fc * ts)))
    idx = np.flatnonzero(mask)[::step]
    e, x = r[idx], u[idx]
    n = e.size
    bound = stats.BOUND_Z / math.sqrt(n)
    ac = stats.autocorrelation(e, lags)
    lag, xc = stats.cross_correlation(e, x, lags)
    pos, neg = xc[lag >= 0], xc[lag < 0]
    return {"lag_s": step * ts, "bound": bound,
            "autocorrelation": [float(v) for v in ac],
            "white": bool(np.all(np.abs(ac[1:]) <= bound)),
            "outside_bound_autocorrelation": int(np.sum(np.abs(ac[1:]) > bound)),
            "cross_correlation": [float(v) for v in xc],
            "cross_lags": [int(v) for v in lag],
            "independent_of_input": bool(np.all(np.abs(pos) <= bound)),
            "outside_bound_cross_nonneg_lags": int(np.sum(np.abs(pos) > bound)),
            "outside_bound_cross_neg_lags": int(np.sum(np.abs(neg) > bound)),
            "warning": CLOSED_LOOP_WARNING}


def compare(axis: Axis, sig: Signals, res: Residual, applied: np.ndarray, counts_per_rad: float,
            horizon: int) -> dict:
    """The compare figures of one axis (counts, mN·m, fit %)."""
    sim = simulation(axis, applied, sig.ts)
    m = sig.mask
    y = sig.theta
    ends, pred = prediction(axis, sig, res, applied, horizon)
    e_pred = (y[ends] - pred) * counts_per_rad
    e_sim = (y[m] - sim[m]) * counts_per_rad
    dy = (y[ends] - sig.theta_f[ends - horizon]) * counts_per_rad
    return {
        "simulation_rms_counts": float(np.sqrt(np.mean(e_sim**2))),
        "simulation_fit_percent": fit_percent(y[m], sim[m]),
        "prediction_horizon_cycles": horizon,
        "prediction_rms_counts": float(np.sqrt(np.mean(e_pred**2))),
        "prediction_fit_percent": fit_percent(y[ends], pred),
        "prediction_increment_fit_percent": fit_percent(dy, dy - e_pred),
        "torque_rms_mnm": res.rms(m) * 1e3,
        "resid": resid_tests(res.r, sig.u_f, m, sig.fc, sig.ts),
        "_simulation": sim, "_prediction": (ends, pred),
    }
