"""Statistics on correlated series: autocorrelation, the HAC covariance of a least-squares
fit, Wald tests and t quantiles, and correlation with bounds.

The residual is low-pass filtered and, in closed loop, correlated, so its samples are not
independent: a fit's covariance is the sandwich with the long-run covariance of its
scores (`hac`), and where a single number of independent samples is wanted, n_eff = n/τ
with τ = 1 + 2 Σ ρ_k the integrated autocorrelation time (Sokal's window: k < 5 τ).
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


def t_quantile(confidence: float, dof: float) -> float:
    """Two-sided Student t quantile for the given confidence and degrees of freedom."""
    return float(sps.t.ppf(0.5 + 0.5 * confidence, max(dof, 1.0)))


def _andrews_bandwidth(s: np.ndarray) -> float:
    """Andrews' (1991) AR(1) plug-in bandwidth of the Bartlett kernel for the scores s."""
    num = den = 0.0
    for a in range(s.shape[1]):
        x = s[:, a] - s[:, a].mean()
        d = float(x[:-1] @ x[:-1])
        if d <= 0:
            continue
        rho = min(max(float(x[1:] @ x[:-1]) / d, -0.99), 0.99)
        var = float(np.mean((x[1:] - rho * x[:-1]) ** 2))
        num += 4 * rho**2 * var**2 / ((1 - rho) ** 6 * (1 + rho) ** 2)
        den += var**2 / (1 - rho) ** 4
    alpha = num / den if den > 0 else 0.0
    return 1.1447 * (alpha * s.shape[0]) ** (1.0 / 3.0)


def hac(jac: np.ndarray, e: np.ndarray) -> tuple[np.ndarray, float]:
    """(cov θ̂, degrees of freedom) of a least-squares fit with correlated errors.

    The sandwich (JᵀJ)⁻¹ Ω (JᵀJ)⁻¹, Ω the long-run covariance of the sum of the scores
    s_t = J_t e_t, estimated as the mean outer product of their moving sums over m
    samples (the Bartlett kernel's estimator), m from Andrews' plug-in rule.  The
    degrees of freedom, 1.5·n/m, are those of a Bartlett estimator at that bandwidth.
    """
    n, p = jac.shape
    s = jac * e[:, None]
    m = int(min(max(math.ceil(_andrews_bandwidth(s)) + 1, 2), max(n // 4, 2)))
    c = np.vstack([np.zeros((1, p)), np.cumsum(s, axis=0)])
    mov = c[m:] - c[:-m]
    omega = (n / m) * (mov.T @ mov) / mov.shape[0]
    try:
        bread = np.linalg.inv(jac.T @ jac)
    except np.linalg.LinAlgError:
        return np.full((p, p), np.inf), 1.0
    return bread @ omega @ bread, max(1.5 * n / m, 2.0)


def wald(theta: np.ndarray, cov: np.ndarray, dof: float) -> tuple[float, float]:
    """(F statistic, p-value) of θ = 0 given its covariance, F(p, dof)."""
    p = theta.size
    try:
        w = float(theta @ np.linalg.solve(cov, theta)) / p
    except np.linalg.LinAlgError:
        return 0.0, 1.0
    if not math.isfinite(w):
        return 0.0, 1.0
    return w, float(sps.f.sf(w, p, max(dof, 1.0)))
