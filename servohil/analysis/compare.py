"""Compare: the model driven by the recorded torque against the measured motion.

- k-step-ahead prediction: from the reconstructed state at k (`motion`: θ̂, ω̂; the
  model's bristle state along the motion) H cycles ahead with the recorded torque,
  compared with the reading at k + H;
- windowed simulation: the same over windows of ``WINDOW_S``, the error taken along the
  whole window (a friction axis fed the torque of a closed loop drifts without bound
  from rest, so a free run says little about the model; the free run from rest is
  still given, ``simulation_*``);
- fit % as MATLAB's ``compare``: 100·(1 − ‖y − ŷ‖/‖y − mean y‖), RMS in counts;
- residual tests as MATLAB's ``resid``: autocorrelation of the torque residual and its
  cross-correlation with the input, with 99 % bounds ±2.58/√N, on the residual
  sampled at the filter's Nyquist rate (so N counts independent samples of noise).
"""

from __future__ import annotations

import math

import numpy as np

from servohil.analysis import stats
from servohil.analysis.motion import Motion
from servohil.analysis.residual import Residual, Signals, rms
from servohil.numba_start import njit
from servohil.plant import dynamics
from servohil.plant import params as P
from servohil.plant.machine import Axis

CLOSED_LOOP_WARNING = ("closed-loop data: the torque depends on past errors, so residual and "
                       "input correlate at negative lags (input after residual) even for a "
                       "perfect model; read only the lags >= 0")
PREDICTION_NSUB = 5  # plant sub-steps per cycle in simulation and predictions
WINDOW_S = 0.2  # windowed simulation
MAX_STARTS = 2000  # k-step predictions per evaluation
MAX_WINDOWS = 100


@njit(cache=True, nogil=True)
def _simulate(u, ts, nsub, p, tab, out):
    state = np.zeros(dynamics.STATE_SIZE)
    for i in range(dynamics.HISTORY):
        state[dynamics.HIST0 + 2 * i] = -np.inf
    for k in range(u.size):
        out[k] = state[0]
        dynamics.advance(state, u[k], ts, nsub, p, tab)


@njit(cache=True, nogil=True)
def _paths(theta, omega, z, u, meas, starts, horizon, ts, nsub, p, tab, end_err, path_sse,
           path_n):
    """From each start: the reading error at the end and the summed squared reading
    error along the path (NaN readings skipped)."""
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
        sse = 0.0
        cnt = 0
        e = np.nan
        for m in range(k, k + horizon):
            dynamics.advance(state, u[m], ts, nsub, p, tab)
            y = meas[m + 1]
            if not np.isnan(y):
                th = state[0]
                for i in range(tab.shape[0]):
                    if tab[i, 0] == P.TAB_ENCODER:
                        th += tab[i, 1] * math.sin(tab[i, 2] * state[0] + tab[i, 3])
                e = y - th
                sse += e * e
                cnt += 1
            else:
                e = np.nan
        end_err[j] = e
        path_sse[j] = sse
        path_n[j] = cnt


def fit_percent(y: np.ndarray, yhat: np.ndarray) -> float:
    if y.size == 0:
        return math.nan
    d = np.linalg.norm(y - y.mean())
    return float(100.0 * (1.0 - np.linalg.norm(y - yhat) / d)) if d > 0 else math.nan


def simulation(axis: Axis, applied: np.ndarray, ts: float) -> np.ndarray:
    """θ [rad] of the model from rest, driven by the applied torque (two sub-steps a
    cycle: a free run drifts away from the motion anyway)."""
    p, tab = axis.kernel_params()
    out = np.empty(applied.size)
    _simulate(np.ascontiguousarray(applied, dtype=np.float64), ts, 2, p, tab, out)
    return out


def starts_in(mask: np.ndarray, horizon: int, lo: int, hi: int, count: int) -> np.ndarray:
    """Up to ``count`` evenly spread starts k in [lo, hi − horizon) whose whole path
    k..k+horizon is masked-in (no gap, cut or end on the way)."""
    c = np.concatenate([[0], np.cumsum(~mask)])
    k = np.arange(lo, max(hi - horizon - 1, lo))
    ok = k[c[k + horizon + 1] - c[k] == 0]
    if ok.size == 0:
        return ok.astype(np.int64)
    return ok[:: max(1, -(-ok.size // count))].astype(np.int64)


def paths(axis: Axis, motion: Motion, z: np.ndarray, sig: Signals, starts: np.ndarray,
          horizon: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(end error, path SSE, path samples) [rad, rad², 1] of predictions from ``starts``."""
    p, tab = axis.kernel_params()
    end = np.empty(starts.size)
    sse = np.empty(starts.size)
    cnt = np.empty(starts.size, np.int64)
    _paths(motion.theta, motion.omega, np.ascontiguousarray(z), sig.applied, sig.measured,
           starts, horizon, sig.ts, PREDICTION_NSUB, p, tab, end, sse, cnt)
    return end, sse, cnt


def prediction_errors(axis: Axis, motion: Motion, z: np.ndarray, sig: Signals,
                      horizon: int, lo: int = 0, hi: int | None = None,
                      max_starts: int = MAX_STARTS, max_windows: int = MAX_WINDOWS,
                      mask: np.ndarray | None = None) -> dict:
    """k-step and windowed-simulation squared errors [rad²] from starts in [lo, hi)."""
    hi = sig.n if hi is None else hi
    mask = sig.mask if mask is None else mask
    window = max(round(WINDOW_S / sig.ts), horizon)
    ks = starts_in(mask, horizon, lo, hi, max_starts)
    e, _s, _c = paths(axis, motion, z, sig, ks, horizon)
    e = e[np.isfinite(e)]
    ws = starts_in(mask, window, lo, hi, max_windows)
    ws = ws[np.concatenate([[True], np.diff(ws) >= window])] if ws.size else ws
    _e, s, c = paths(axis, motion, z, sig, ws, window)
    return {"kstep_sse": float(e @ e), "kstep_n": int(e.size),
            "window_sse": float(s.sum()), "window_n": int(c.sum())}


def resid_tests(r: np.ndarray, u: np.ndarray, mask: np.ndarray, fc: float, ts: float,
                lags: int = 25) -> dict:
    """Whiteness of r and its cross-correlation with u (MATLAB ``resid``), 99 % bounds."""
    step = max(1, round(1.0 / (2.0 * fc * ts)))
    idx = np.flatnonzero(mask)[::step]
    e, x = r[idx], u[idx]
    n = e.size
    if n < lags + 2:
        return {"lag_s": step * ts, "bound": math.nan, "autocorrelation": [],
                "white": False, "outside_bound_autocorrelation": 0, "cross_correlation": [],
                "cross_lags": [], "independent_of_input": False,
                "outside_bound_cross_nonneg_lags": 0, "outside_bound_cross_neg_lags": 0,
                "warning": CLOSED_LOOP_WARNING}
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


def compare(axis: Axis, sig: Signals, res: Residual, counts_per_rad: float,
            horizon: int) -> dict:
    """The compare figures of one axis (counts, mN·m, fit %)."""
    sim = simulation(axis, sig.applied, sig.ts)
    m = sig.mask if res.determined is None else sig.mask & res.determined
    if m.sum() < 50:  # the bristle state never known (the axis did not move)
        m = sig.mask
    y = sig.theta
    ks = starts_in(m, horizon, 0, sig.n, MAX_STARTS)
    e, _s, _c = paths(axis, res.motion, res.z, sig, ks, horizon)
    ok = np.isfinite(e)
    ends = ks[ok] + horizon
    e_pred = e[ok] * counts_per_rad
    pred = y[ends] - e[ok]
    dy = (y[ends] - res.motion.theta[ends - horizon]) * counts_per_rad
    pe = prediction_errors(axis, res.motion, res.z, sig, horizon, mask=m)
    e_sim = (y[m] - sim[m]) * counts_per_rad
    return {
        "simulation_rms_counts": rms(e_sim),
        "simulation_fit_percent": fit_percent(y[m], sim[m]),
        "window_simulation_rms_counts": (math.sqrt(pe["window_sse"] / pe["window_n"])
                                         * counts_per_rad if pe["window_n"] else math.nan),
        "window_s": WINDOW_S,
        "prediction_horizon_cycles": horizon,
        "prediction_rms_counts": rms(e_pred),
        "prediction_fit_percent": fit_percent(y[ends], pred),
        "prediction_increment_fit_percent": fit_percent(dy, dy - e_pred),
        "torque_rms_mnm": res.rms(m) * 1e3,
        "resid": resid_tests(res.r, sig.u_f, m, sig.fc, sig.ts),
        "_simulation": sim, "_prediction": (ends, pred),
    }
