"""Explain: fit a candidate, cross-validate it over time blocks, test it, bound it.

- Fit: least squares for the linear candidates; Gauss-Newton on the recomputed
  residual for the others (the tangent-linear Jacobian of `residual.friction_along`,
  step halving, a few iterations).
- Held-out reduction: K contiguous time blocks; each block is predicted by the fit on
  the others, refitted there (exactly for the linear candidates, one Gauss-Newton step
  from the full fit for the others, whose held-out error is taken to first order);
  ``reduction = 1 − Σ SSE_held-out(with) / Σ SSE_held-out(without)``.  A block whose
  refit is singular or leaves the physical range makes the candidate *not validated*.
- Uncertainty: the residual is filtered and, in closed loop, correlated, so the
  parameters' covariance is the sandwich (JᵀJ)⁻¹ Ω (JᵀJ)⁻¹ with Ω the long-run
  covariance of the scores J_t·e_t (Bartlett kernel, Andrews' AR(1) bandwidth: HAC);
  intervals and the Wald test use Student's t / Fisher's F with the degrees of freedom
  that bandwidth leaves (`stats.hac`).  Added to it: the run's floor as an error of
  unknown structure (`covariance`) and, for a delay, the sub-step the method resolves.
- Claimed (``significant``) when validated, the Wald test's p < alpha/m (Bonferroni
  over the candidates tried and the harmonics searched), the held-out reduction at
  least ``min_reduction``, and the torque explained above the run's floor (`floor`);
  the prediction test of the written model is `diagnose`'s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from servohil.analysis import stats
from servohil.analysis.candidates import Candidate

FOLDS = 5
ALPHA = 0.01
MIN_REDUCTION = 0.2
FLOOR_FACTOR = 3.0  # a claim explains at least this many times the run's noise floor RMS
MAX_ITERATIONS = 6
CONFIDENCE = 0.95


@dataclass
class Fit:
    theta: np.ndarray
    r: np.ndarray  # residual on the fit samples at θ
    jac: np.ndarray  # X = −∂r/∂θ on the fit samples at θ
    problem: str | None = None  # why the fit is not usable
    linearised: bool = False  # the first step only: it explains too little to iterate


def fit(c: Candidate, screen: float = 0.0) -> Fit:
    """Least squares / Gauss-Newton from θ = 0 (a delay from its grid search).

    A nonlinear candidate whose first, linearised step explains less than ``screen``
    [N m RMS] is not iterated: it cannot be claimed, and its linearised fit is kept."""
    i = c.idx
    r0 = c.ctx.r[i]
    start = getattr(c, "start", None)
    x0 = c.X[i]
    try:
        theta = (np.asarray(start(), dtype=np.float64) if start is not None else
                 np.linalg.lstsq(x0, r0, rcond=None)[0])
    except np.linalg.LinAlgError:
        return Fit(np.zeros(c.size), r0, x0, "singular")
    if c.linear:
        return Fit(theta, r0 - x0 @ theta, x0, c.check(theta))
    if start is None:
        r_lin = r0 - x0 @ theta
        if math.sqrt(max(float(r0 @ r0 - r_lin @ r_lin), 0.0) / r0.size) < screen:
            return Fit(theta, r_lin, x0, c.check(theta), linearised=True)
    lam = 1.0
    while c.check(theta) is not None and lam > 1e-3:  # the first step, shortened into range
        lam *= 0.5
        theta = theta * 0.5
    if c.check(theta) is not None:
        return Fit(theta, r0, x0, c.check(theta))
    r = c.new_residual(theta)[i]
    sse = float(r @ r)
    jac = c.jacobian(theta)[i]
    for _ in range(MAX_ITERATIONS):
        try:
            step = np.linalg.lstsq(jac, r, rcond=None)[0]
        except np.linalg.LinAlgError:
            break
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
        if np.all(np.abs(lam * step) < 1e-3 * np.asarray(c.scale)):
            break
        if not c.chord:
            jac = c.jacobian(theta)[i]
    return Fit(theta, r, jac if c.chord else c.jacobian(theta)[i], None)


def fold_blocks(n: int, folds: int) -> np.ndarray:
    """Contiguous fold number of each of n samples."""
    return np.arange(n) * folds // n


def held_out(c: Candidate, ft: Fit, r0: np.ndarray, folds: int
             ) -> tuple[float, list[np.ndarray] | None, str | None]:
    """(held-out reduction, θ of each fold, why not validated)."""
    block = fold_blocks(r0.size, folds)
    sse_with = sse_without = 0.0
    thetas = []
    for f in range(folds):
        te, tr = block == f, block != f
        jtr = ft.jac[tr]
        if np.linalg.matrix_rank(jtr) < jtr.shape[1]:
            return 0.0, None, f"fold {f + 1} of {folds}: the fit is singular without it"
        d = np.linalg.lstsq(jtr, ft.r[tr], rcond=None)[0]
        th = ft.theta + d
        why = c.check(th)
        if why is not None:
            return 0.0, None, f"fold {f + 1} of {folds}: {why}"
        e = ft.r[te] - ft.jac[te] @ d
        sse_with += float(e @ e)
        sse_without += float(r0[te] @ r0[te])
        thetas.append(th)
    red = 1.0 - sse_with / sse_without if sse_without > 0 else 0.0
    return red, thetas, None


@dataclass
class Finding:
    effect: str
    axis: str
    params: dict
    uncertainty: dict  # 1-sigma (HAC) of each parameter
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
    validated: bool = True
    interval: dict = field(default_factory=dict)  # 95 % (lo, hi) of each parameter
    dof: float = math.inf
    floor: float = 0.0  # the run's noise floor on this axis [N m RMS]
    prediction: dict = field(default_factory=dict)  # held-out prediction, before/after
    confounded: list = field(default_factory=list)  # rivals this run cannot tell apart
    own_left: float | None = None  # squared residual left along its own model's motion
    candidate: Candidate | None = field(default=None, repr=False)
    theta: np.ndarray | None = field(default=None, repr=False)
    cov: np.ndarray | None = field(default=None, repr=False)
    fold_thetas: list | None = field(default=None, repr=False)
    fit: Fit | None = field(default=None, repr=False)

    def to_json(self) -> dict:
        name, v, s = self.main
        return {"effect": self.effect, "axis": self.axis, "params": self.params,
                "reduction": self.reduction, "significant": self.significant,
                "claimed": self.significant, "validated": self.validated,
                "uncertainty": self.uncertainty, "interval_95": self.interval,
                "reduction_in_sample": self.reduction_fit,
                "p_value": self.p_value, "delta_bic": self.delta_bic, "n_eff": self.n_eff,
                "torque_rms_mnm_before": self.rms_before * 1e3,
                "torque_rms_mnm_after": self.rms_after * 1e3,
                "explained_rms_mnm": self.explained_rms * 1e3,
                "floor_mnm": self.floor * 1e3,
                "main": {"name": name, "value": v, "sigma": s,
                         "interval_95": main_of(self.interval, name)},
                "prediction": self.prediction, "confounded_with": self.confounded,
                "not_determined": sorted(self.candidate.derived) if self.candidate else [],
                "left_along_own_motion": self.own_left,
                "note": self.note}

    def describe(self) -> str:
        name, v, s = self.main
        mark = "claimed" if self.significant else "not claimed"
        return (f"{self.axis}: {self.effect:<22} {name} = {v:.4g} ± {s:.2g}   held-out "
                f"reduction {self.reduction:6.1%}   p = {self.p_value:.1e}   ({mark}"
                f"{'; ' + self.note if self.note else ''})")


def covariance(jac: np.ndarray, r: np.ndarray, floor: float) -> tuple[np.ndarray, float]:
    """(cov θ̂, degrees of freedom): the HAC covariance of the noise plus the run's floor as
    an error of unknown structure: a residual error of RMS ``floor`` shifts θ̂ by
    (JᵀJ)⁻¹Jᵀe, at most floor²·n·(JᵀJ)⁻¹ in covariance (all of it along J)."""
    cov, dof = stats.hac(jac, r)
    try:
        sys_cov = floor**2 * jac.shape[0] * np.linalg.inv(jac.T @ jac)
    except np.linalg.LinAlgError:
        return np.full_like(cov, np.inf), dof
    return cov + sys_cov, dof


def _flat(params: dict) -> np.ndarray:
    return np.concatenate([np.atleast_1d(np.asarray(v, dtype=float)) for v in params.values()])


def _unflat(c: Candidate, theta: np.ndarray, values: np.ndarray) -> dict:
    out, k = {}, 0
    for name, v in c.params(theta).items():
        m = len(v) if isinstance(v, list) else 1
        out[name] = [float(x) for x in values[k:k + m]] if isinstance(v, list) else \
            float(values[k])
        k += m
    return out


def param_jacobian(c: Candidate, theta: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """∂(TOML parameters)/∂θ by finite differences (the delta method's G)."""
    base = _flat(c.params(theta))
    g = np.empty((base.size, theta.size))
    for j, s in enumerate(c.scale):
        h = max(1e-6 * s, 1e-4 * math.sqrt(max(cov[j, j], 0.0)))
        t = theta.copy()
        t[j] += h
        g[:, j] = (_flat(c.params(t)) - base) / h
    return g


def uncertainty(c: Candidate, theta: np.ndarray, cov: np.ndarray, dof: float
                ) -> tuple[dict, dict]:
    """(1-sigma, 95 % interval) of the TOML parameters, by the delta method."""
    if not np.isfinite(cov).all():
        return {}, {}
    g = param_jacobian(c, theta, cov)
    sd = np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", g, cov, g), 0.0))
    val = _flat(c.params(theta))
    t = stats.t_quantile(CONFIDENCE, dof)
    lo, hi = val - t * sd, val + t * sd
    sig = _unflat(c, theta, sd)
    lo_d, hi_d = _unflat(c, theta, lo), _unflat(c, theta, hi)
    interval: dict[str, list | None] = {k: ([[a, b] for a, b in zip(lo_d[k], hi_d[k], strict=True)]
                    if isinstance(lo_d[k], list) else [lo_d[k], hi_d[k]]) for k in lo_d}
    for k in c.derived:  # moved with the fit, not determined by this run
        sig[k], interval[k] = math.inf, None
    return sig, interval


def main_of(d: dict, name: str) -> Any:
    """The entry of the main parameter ``name`` (``key[i]``: element i; a list
    parameter's main value is its first element)."""
    key, i = (name.rstrip("]").split("[") if "[" in name else (name, "0"))
    v = d.get(key)
    if v is None:
        return None
    if not isinstance(v, list):
        return v
    if v and isinstance(v[0], list):  # a list parameter's intervals
        return v[int(i)]
    if "[" in name or (v and key in _LIST_KEYS):
        return v[int(i)]
    return v  # a scalar parameter's [lo, hi]


_LIST_KEYS = frozenset({"amplitude", "harmonic", "phase", "position", "scale"})


def main_sigma(unc: dict, name: str) -> float:
    v = main_of(unc, name)
    return math.nan if v is None else float(v)


def evaluate(c: Candidate, n_tried: int = 1, alpha: float = ALPHA,
             min_reduction: float = MIN_REDUCTION, floor: float = 0.0,
             folds: int = FOLDS, baseline: np.ndarray | None = None,
             screen: float = 0.0) -> Finding | None:
    """Fit, cross-validate, test and bound one candidate; None when it cannot be fitted.

    ``baseline``: the residual of the model as it is, when the candidate's context
    reconstructed the motion with the candidate in it (its reductions are against it);
    ``screen``: a nonlinear candidate whose linearised fit explains less [N m RMS] is
    not iterated (it cannot be the best: another candidate explains more)."""
    ctx = c.ctx
    r0 = (ctx.r if baseline is None else baseline)[c.idx]
    ft = fit(c, screen=max(0.5 * FLOOR_FACTOR * floor, screen))
    if ft.problem is not None:
        return None
    theta, r, jac = ft.theta, ft.r, ft.jac
    p = theta.size
    sse0, sse1 = float(r0 @ r0), float(r @ r)
    red, thetas, why = held_out(c, ft, r0, folds)
    cov, dof = covariance(jac, r, floor)
    if c.resolution is not None:  # a uniform error over the step the method resolves
        cov = cov + np.diag(np.square(c.resolution) / 12.0)
    _wald, pval = stats.wald(theta, cov, dof)
    pval = min(1.0, pval * c.searched)
    unc, interval = uncertainty(c, theta, cov, dof)
    params = c.params(theta)
    name, value = c.main(params)
    explained = math.sqrt(max(sse0 - sse1, 0.0) / r.size)
    n_eff = dof
    finding = Finding(c.effect, ctx.name, params, unc, red, 1 - sse1 / sse0 if sse0 else 0.0,
                      pval, stats.delta_bic(sse0, sse1, p, max(n_eff, p + 1.0)), n_eff,
                      math.sqrt(sse0 / r.size), math.sqrt(sse1 / r.size), explained,
                      (name, value, main_sigma(unc, name)), validated=why is None,
                      interval=interval, dof=dof, floor=floor, candidate=c, theta=theta,
                      cov=cov, fold_thetas=thetas, fit=ft)
    notes = []
    if why is not None:
        notes.append(f"not validated ({why})")
    if pval >= alpha / max(n_tried, 1):
        notes.append("not significant")
    if red < min_reduction:
        notes.append(f"held-out reduction below {min_reduction:.0%}")
    if explained < FLOOR_FACTOR * floor:
        notes.append(f"explains {explained * 1e3:.4f} mN·m RMS, under {FLOOR_FACTOR:g}× this "
                     f"run's floor ({floor * 1e3:.4f} mN·m)")
    finding.significant = not notes
    finding.note = "; ".join(notes)
    return finding


def order(findings: list[Finding]) -> list[Finding]:
    """Claimable first, then by the squared torque they explain."""
    return sorted(findings, key=lambda f: (not f.significant, -f.explained_rms))
