"""Explain: fit each candidate, score it on held-out data, decide whether it is claimed.

- Fit: linear least squares for the linear candidates; Gauss-Newton on the recomputed
  residual for the others (finite-difference Jacobian, step halving), or one analytic
  linearised step for those whose linearisation is accurate (``iterations = 0``).
- Held-out reduction: K contiguous time blocks; each is predicted by the fit on the
  others (for nonlinear candidates: the Gauss-Newton step from the full-data optimum,
  first order), ``reduction = 1 − Σ SSE_held-out(with) / Σ SSE_held-out(without)``.
- Significance: F-test of the added parameters with n_eff = n/τ samples (τ from the
  residual's autocorrelation, `stats`), Bonferroni over the candidates tried; claimed
  (``significant``) when p < alpha/m, the held-out reduction is at least
  ``min_reduction`` and the torque it explains is above ``min_torque`` (what the
  method resolves: end effects of the smoothing at reversals are ~0.03 mN·m).
- Uncertainty: cov(θ) = σ²·τ·(JᵀJ)⁻¹, carried to the TOML parameters by the delta method.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from servohil.analysis import stats
from servohil.analysis.candidates import Candidate

FOLDS = 5
ALPHA = 0.01
MIN_REDUCTION = 0.2
MIN_TORQUE = 0.05e-3  # N m RMS explained before a finding is claimed


@dataclass
class Finding:
    effect: str
    axis: str
    params: dict
    uncertainty: dict
    reduction: float  # held-out fraction of the residual's squared error removed
    reduction_fit: float  # the same on all samples (in-sample)
    p_value: float
    delta_bic: float
    n_eff: float
    rms_before: float  # N m
    rms_after: float
    explained_rms: float
    main: tuple[str, float, float]  # (parameter, value, 1-sigma)
    significant: bool = False
    note: str = ""
    candidate: Candidate | None = field(default=None, repr=False)
    theta: np.ndarray | None = field(default=None, repr=False)

    def to_json(self) -> dict:
        return {"effect": self.effect, "axis": self.axis, "params": self.params,
                "reduction": self.reduction, "significant": self.significant,
                "uncertainty": self.uncertainty, "reduction_in_sample": self.reduction_fit,
                "p_value": self.p_value, "delta_bic": self.delta_bic, "n_eff": self.n_eff,
                "torque_rms_mnm_before": self.rms_before * 1e3,
                "torque_rms_mnm_after": self.rms_after * 1e3,
                "main": {"name": self.main[0], "value": self.main[1], "sigma": self.main[2]},
                "note": self.note}

    def describe(self) -> str:
        name, v, s = self.main
        mark = "claimed" if self.significant else "not claimed"
        return (f"{self.axis}: {self.effect:<22} {name} = {v:.4g} ± {s:.2g}   held-out "
                f"reduction {self.reduction:6.1%}   p = {self.p_value:.1e}   ({mark}"
                f"{'; ' + self.note if self.note else ''})")


def _iterations(c: Candidate) -> int:
    if c.linear:
        return 0
    return 0 if c.effect in ("encoder_cyclic_error", "position_friction") else 5


def fit(c: Candidate) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(θ, r_θ on the fit samples, J = ∂r_θ/∂θ there)."""
    i = c.idx
    theta = np.asarray(c.start(), dtype=np.float64)
    if c.linear:
        return theta, c.new_residual(theta)[i], -c.X[i]
    if _iterations(c) == 0:
        return theta, c.new_residual(theta)[i], -c.X[i]
    r = c.new_residual(theta)[i]
    sse = float(r @ r)
    jac = _jacobian(c, theta, r)
    for it in range(_iterations(c)):
        if it == 2:  # Newton-chord: the Jacobian refreshed once, near the optimum
            jac = _jacobian(c, theta, r)
        step = -np.linalg.lstsq(jac, r, rcond=None)[0]
        for lam in (1.0, 0.5, 0.25, 0.125):
            t_new = theta + lam * step
            if c.check(t_new) is not None:
                continue
            r_new = c.new_residual(t_new)[i]
            if float(r_new @ r_new) < sse:
                theta, r, sse = t_new, r_new, float(r_new @ r_new)
                break
        else:
            break
        if np.all(np.abs(lam * step) < 1e-4 * np.asarray(c.scale)):
            break
    return theta, r, jac


def _jacobian(c: Candidate, theta: np.ndarray, r: np.ndarray) -> np.ndarray:
    i = c.idx
    cols = []
    for j, s in enumerate(c.scale):
        h = np.zeros_like(theta)
        h[j] = 1e-2 * s
        cols.append((c.new_residual(theta + h)[i] - r) / h[j])
    return np.column_stack(cols)


def _held_out(c: Candidate, theta: np.ndarray, r0: np.ndarray, r: np.ndarray,
              jac: np.ndarray, folds: int) -> float:
    """Held-out reduction; a fold whose fit leaves the physical range keeps the full fit."""
    n = r0.size
    block = np.arange(n) * folds // n
    sse_with = sse_without = 0.0
    for f in range(folds):
        te, tr = block == f, block != f
        d = -np.linalg.lstsq(jac[tr], r[tr], rcond=None)[0]
        if c.check(theta + d) is not None:
            d = np.zeros_like(d)
        e = r[te] + jac[te] @ d
        sse_with += float(e @ e)
        sse_without += float(r0[te] @ r0[te])
    return 1.0 - sse_with / sse_without if sse_without > 0 else 0.0


def _flat(params: dict) -> np.ndarray:
    return np.concatenate([np.atleast_1d(np.asarray(v, dtype=float)) for v in params.values()])


def _uncertainty(c: Candidate, theta: np.ndarray, cov: np.ndarray) -> dict:
    base = _flat(c.params(theta))
    g = np.empty((base.size, theta.size))
    for j, s in enumerate(c.scale):
        h = max(1e-6 * s, 1e-4 * math.sqrt(max(cov[j, j], 0.0)))
        t = theta.copy()
        t[j] += h
        g[:, j] = (_flat(c.params(t)) - base) / h
    sd = np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", g, cov, g), 0.0))
    out, k = {}, 0
    for name, v in c.params(theta).items():
        m = len(v) if isinstance(v, list) else 1
        out[name] = [float(x) for x in sd[k:k + m]] if isinstance(v, list) else float(sd[k])
        k += m
    return out


def evaluate(c: Candidate, n_tried: int = 1, alpha: float = ALPHA,
             min_reduction: float = MIN_REDUCTION, min_torque: float = MIN_TORQUE,
             folds: int = FOLDS) -> Finding | None:
    """Fit, cross-validate and test one candidate; None when its fit is not physical."""
    ctx = c.ctx
    r0 = ctx.r[c.idx]
    try:
        theta, r, jac = fit(c)
    except np.linalg.LinAlgError:
        return None
    problem = c.check(theta)
    if problem is not None:
        return None
    p = theta.size
    sse0, sse1 = float(r0 @ r0), float(r @ r)
    tau = stats.correlation_time(r)
    n_eff = r.size / tau
    _f, pval = stats.f_test(sse0, sse1, p, n_eff)
    red = _held_out(c, theta, r0, r, jac, folds)
    try:
        cov = np.linalg.inv(jac.T @ jac) * (sse1 / max(r.size - p, 1)) * tau
    except np.linalg.LinAlgError:
        cov = np.full((p, p), np.inf)
    params = c.params(theta)
    unc = _uncertainty(c, theta, cov) if np.isfinite(cov).all() else {}
    name, value = c.main(params)
    sigma = _main_sigma(unc, name)
    explained = math.sqrt(max(sse0 - sse1, 0.0) / r.size)
    finding = Finding(c.effect, ctx.name, params, unc, red, 1 - sse1 / sse0 if sse0 else 0.0,
                      pval, stats.delta_bic(sse0, sse1, p, n_eff), n_eff,
                      math.sqrt(sse0 / r.size), math.sqrt(sse1 / r.size), explained,
                      (name, value, sigma), candidate=c, theta=theta)
    notes = []
    if pval >= alpha / max(n_tried, 1):
        notes.append("not significant")
    if red < min_reduction:
        notes.append(f"held-out reduction below {min_reduction:.0%}")
    if explained < min_torque:
        notes.append(f"explains {explained * 1e3:.3f} mN·m RMS, below the "
                     f"{min_torque * 1e3:.2f} mN·m resolution")
    finding.significant = not notes
    finding.note = "; ".join(notes)
    return finding


def _main_sigma(unc: dict, name: str) -> float:
    if name in unc:
        v = unc[name]
        return float(v[0] if isinstance(v, list) else v)
    if "[" in name:
        key, i = name.rstrip("]").split("[")
        if key in unc:
            return float(unc[key][int(i)])
    return math.nan


def rank(cands: list[Candidate], **kw) -> list[Finding]:
    """All candidates of all axes evaluated, one per effect and axis, best held-out first."""
    best: dict[tuple[str, str], Finding] = {}
    for c in cands:
        f = evaluate(c, n_tried=len(cands), **kw)
        if f is None:
            continue
        key = (f.effect, f.axis)
        if key not in best or f.delta_bic < best[key].delta_bic:
            best[key] = f
    return order(list(best.values()))


PARSIMONY = 0.02  # held-out reductions this close count as a tie: fewer parameters first


def order(findings: list[Finding]) -> list[Finding]:
    """Claimed first, then by held-out reduction; near-ties go to the simpler explanation,
    and the finding notes what it is confounded with."""
    out = sorted(findings, key=lambda f: (not f.significant, -f.reduction))
    for i in range(len(out) - 1):
        a, b = out[i], out[i + 1]
        if a.significant == b.significant and a.reduction - b.reduction < PARSIMONY \
                and b.theta.size < a.theta.size:
            out[i], out[i + 1] = b, a
    if len(out) > 1 and out[0].significant:
        close = [f"{f.effect} ({f.reduction:.1%})" for f in out[1:]
                 if f.axis == out[0].axis and out[0].reduction - f.reduction < 0.05]
        if close:
            out[0].note = "nearly as good: " + ", ".join(close)
    return out
