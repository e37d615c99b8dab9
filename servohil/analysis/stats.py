"""Statistics on correlated series: effective sample size, F-test, correlation with bounds.

The residual is low-pass filtered (and structured), so its samples are not
independent; every test here counts n_eff = n / τ samples, τ = 1 + 2 Σ ρ_k the
integrated autocorrelation time (Sokal's window: sum while k < 5 τ).
"""

from __future__ import annotations

import math

import numpy as np
from scipy import stats as sps

BOUND_Z = 2.576  # 99 % two-sided, as MATLAB's resid


def autocorrelation(x: np.ndarray, max_lag: int) -> np.ndarray:
    """ρ_0..ρ_max_lag of x (mean removed), by FFT."""
    x = np.asarray(x, dtype=np.float64) - np.mean(x)
    n = x.size
    m = 1 << math.ceil(math.log2(2 * n))
    f = np.fft.rfft(x, m)
    ac = np.fft.irfft(f * np.conj(f), m)[: max_lag + 1]
    return ac / ac[0] if ac[0] > 0 else np.zeros(max_lag + 1)


def correlation_time(x: np.ndarray, max_lag: int | None = None) -> float:
    """τ = 1 + 2 Σ_{k≥1} ρ_k with Sokal's automatic window (k < 5τ), at least 1."""
    n = x.size
    max_lag = min(n - 1, max_lag or max(50, n // 20))
    rho = autocorrelation(x, max_lag)
    tau = 1.0
    for k in range(1, max_lag + 1):
        tau += 2 * rho[k]
        if k >= 5 * tau:
            break
    return max(tau, 1.0)


def effective_n(x: np.ndarray) -> float:
    return x.size / correlation_time(x)


def f_test(sse0: float, sse1: float, p: int, n_eff: float) -> tuple[float, float]:
    """(F, p-value) of p added parameters reducing SSE sse0 → sse1 with n_eff samples."""
    dof = max(n_eff - p, 1.0)
    if sse1 <= 0:
        return math.inf, 0.0
    f = max(sse0 - sse1, 0.0) / p / (sse1 / dof)
    return float(f), float(sps.f.sf(f, p, dof))


def delta_bic(sse0: float, sse1: float, p: int, n_eff: float) -> float:
    """BIC(with) − BIC(without) on n_eff samples: negative favours the added parameters."""
    if sse1 <= 0 or sse0 <= 0:
        return -math.inf
    return float(n_eff * math.log(sse1 / sse0) + p * math.log(n_eff))


def cross_correlation(e: np.ndarray, u: np.ndarray, max_lag: int) -> tuple[np.ndarray, np.ndarray]:
    """(lags, ρ_eu(k)) = corr(e_{t+k}, u_t) for k in −max_lag..max_lag."""
    e = (e - e.mean()) / (e.std() or 1.0)
    u = (u - u.mean()) / (u.std() or 1.0)
    n = e.size
    m = 1 << math.ceil(math.log2(2 * n))
    c = np.fft.irfft(np.fft.rfft(e, m) * np.conj(np.fft.rfft(u, m)), m) / n
    lags = np.arange(-max_lag, max_lag + 1)
    return lags, c[lags % m]
