"""Confounding and identifiability: what this run can tell apart, and the joint fit.

- `rivals`: a candidate about to be claimed is compared with every other candidate of
  its axis: one that leaves nearly as little of the residual on held-out data, and
  whose joint fit with the candidate does not do much better than the candidate alone,
  explains the same residual, and this run cannot separate the two: neither is
  claimed for that part, and `statement` says which excitation would.
- `joint_fit`: the claims of an axis refitted together on the last model's residual
  (one Gauss-Newton step of the joint problem); their values and 95 % intervals are
  the joint ones, and the condition of their joint information matrix is reported.
- `information` / `information_condition`: the condition number of the joint
  information matrix JᵀJ of the catalogue's parameters on an axis (columns scaled to
  unit RMS), the pair least separable, and the smallest change of each parameter this
  run could claim (the same figure `servohil excite` prints for a designed reference).
"""

from __future__ import annotations

import math

import numpy as np

from servohil.analysis import explain, stats
from servohil.analysis.candidates import Context, ProfileC

DEPENDS = {
    "load_torque": "nothing (a constant torque)",
    "torque_gain": "the torque the model needs (inertia and friction torque alike)",
    "inertia": "the acceleration",
    "viscous": "the speed",
    "cogging": "the motor angle",
    "encoder_cyclic_error": "the motor angle, through the acceleration of the reading error",
    "asymmetric_friction": "the direction of motion (the negative one)",
    "stribeck": "low speeds, around the Stribeck velocity",
    "position_friction": "the table position",
    "delay": "the rate of change of the torque",
}
EXCITE = {
    "load_torque": "slow moves in both directions (a load keeps its sign, friction flips "
                   "with the direction)",
    "torque_gain": "a shake (inertia torque without friction) beside constant-speed moves "
                   "(friction torque without inertia torque)",
    "inertia": "a shake: a few hertz at small amplitude, accelerations well above the "
               "friction level",
    "viscous": "constant-speed moves at several speeds up to the largest allowed",
    "cogging": "constant-speed moves over several motor revolutions",
    "encoder_cyclic_error": "an independent measurement of the table position",
    "asymmetric_friction": "long moves in both directions at several speeds",
    "stribeck": "constant-speed moves from below to well above the Stribeck velocity",
    "position_friction": "moves over the whole travel in both directions",
    "delay": "a shake at several frequencies (fast torque changes)",
}


def _common(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions in a and in b of the samples both use."""
    _c, ia, ib = np.intersect1d(a, b, assume_unique=True, return_indices=True)
    return ia, ib


def _basis(x: np.ndarray, rtol: float = 1e-8) -> np.ndarray:
    """An orthonormal basis of the column space of x (directions of no size dropped)."""
    u, s, _vt = np.linalg.svd(x, full_matrices=False)
    return u[:, s > rtol * s[0]] if s.size and s[0] > 0 else u[:, :0]


def canonical_correlation(xa: np.ndarray, xb: np.ndarray) -> float:
    """The largest canonical correlation of two column spaces (1: a shared direction)."""
    qa, qb = _basis(xa), _basis(xb)
    if not qa.shape[1] or not qb.shape[1]:
        return 0.0
    s = np.linalg.svd(qa.T @ qb, compute_uv=False)
    return float(min(s.max(), 1.0))


def _joint_step(f: explain.Finding, g: explain.Finding
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """f and g fitted together, one Gauss-Newton step from f's fit, on the samples both
    use: (their positions in f's and g's samples, f's residual there, the step for f's
    and g's parameters, the residual left)."""
    assert f.fit is not None and g.fit is not None and f.candidate is not None \
        and g.candidate is not None
    ia, ib = _common(f.candidate.idx, g.candidate.idx)
    ra = f.fit.r[ia]
    x = np.hstack([f.fit.jac[ia], g.fit.jac[ib]])
    coef = np.linalg.lstsq(x, ra, rcond=None)[0]
    return ia, ib, ra, coef, ra - x @ coef


def rivals(rnd, f: explain.Finding, floor: float) -> list[dict]:
    """The rivals of finding f on its axis that this run cannot separate from it.

    A rival is another effect whose fit leaves nearly as little of the residual (at most
    twice as much, or as much plus the floor's share, and explains at least half as much:
    along each model's own motion where both were judged so, else on held-out data),
    and whose joint fit with f leaves no less than half of what f alone leaves: the two
    then explain the same part.  Effects that change a parameter
    in common (the static level of both friction forms) are alternatives of one change,
    not rivals."""
    out = []
    threshold = explain.FLOOR_FACTOR * floor
    ctx = rnd.contexts[f.axis]
    noise = (threshold / f.rms_before) ** 2 if f.rms_before > 0 else 0.0
    for g in rnd.findings:
        if g is f or g.axis != f.axis or g.effect == f.effect or g.fit is None:
            continue
        if not g.validated or set(f.params) & set(g.params):
            continue
        if f.own_left is not None and g.own_left is not None:  # both on equal terms
            s_a, s_b = f.own_left, g.own_left
        else:
            s_a, s_b = max(1.0 - f.reduction, 0.0), max(1.0 - g.reduction, 0.0)
        if s_b > max(2.0 * s_a, s_a + noise) or g.reduction < 0.5 * f.reduction:
            continue
        ia, ib, ra, _coef, e = _joint_step(f, g)
        r0 = ctx.r[f.candidate.idx][ia]
        n0, na, nab = float(r0 @ r0), float(ra @ ra), float(e @ e)
        if nab < 0.5 * na:
            continue  # the two explain different parts: both may be real
        out.append({"rival": g.effect, "held_out_left": s_a, "rival_held_out_left": s_b,
                    "joint_left": nab / n0 if n0 > 0 else 0.0,
                    "canonical_correlation": canonical_correlation(f.fit.jac[ia],
                                                                   g.fit.jac[ib])})
    return out


DEPENDENT_SHARE = 0.8  # f depends on an effect that, jointly, leaves less than this of f's


def dependence(rnd, f: explain.Finding, floor: float) -> list[dict]:
    """The other effects on f's axis on which f's value depends: each, alone, removes a
    claimable share of the held-out residual, and fitted together with f (one Gauss-Newton
    step from f's fit) explains a real part of what f leaves (more than the claim
    threshold, and at least 1 − `DEPENDENT_SHARE` of it) and moves f's
    parameters outside f's own 95 % region.  f alone then reports a value that holds only
    if that effect is absent (e.g. a load torque folded into the negative-direction
    friction of a run that moves mostly one way), so it is not claimed alone."""
    from scipy.stats import chi2

    out: list[dict] = []
    if f.fit is None or f.cov is None or f.candidate is None:
        return out
    nf = f.fit.jac.shape[1]
    if f.cov.shape != (nf, nf):
        return out
    threshold = explain.FLOOR_FACTOR * floor
    for g in rnd.findings:
        if g is f or g.axis != f.axis or g.effect == f.effect or g.fit is None:
            continue
        if not g.validated or g.candidate is None or set(f.params) & set(g.params):
            continue
        if g.reduction < explain.MIN_REDUCTION:  # held out, g alone explains too little
            continue
        _ia, _ib, ra, coef, e = _joint_step(f, g)
        na, nab = float(ra @ ra), float(e @ e)
        beyond = math.sqrt(max(na - nab, 0.0) / max(ra.size, 1))
        if beyond < threshold or nab > DEPENDENT_SHARE * na:
            continue
        d = coef[:nf]
        try:
            m = float(d @ np.linalg.solve(f.cov, d))
        except np.linalg.LinAlgError:
            continue
        if m > float(chi2.ppf(0.95, nf)):
            out.append({"rival": g.effect, "beyond_mnm": beyond * 1e3, "shift": d,
                        "left_jointly": nab / na if na > 0 else 0.0})
    return out


def dependence_statement(axis: str, effect: str, dep: dict) -> dict:
    """The user-facing sentence for a finding whose value depends on an unclaimed effect."""
    b = dep["rival"]
    msg = (f"{effect} {axis} is not claimed alone: {b} {axis} explains a further "
           f"{dep['beyond_mnm']:.4f} mN·m RMS of what it leaves, and fitted together the two "
           f"move {effect}'s parameters outside its own 95 % interval; this run cannot give "
           f"{effect} a value without knowing {b}")
    return _pair(axis, effect, b, msg, {"rival": b, "beyond_mnm": dep["beyond_mnm"],
                                        "left_jointly": dep["left_jointly"]})


def _pair(axis: str, effect: str, b: str, msg: str, detail: dict) -> dict:
    """A statement of two effects this run does not tell apart, with the excitation that
    would."""
    excite = f"{EXCITE.get(effect, '?')}, and {EXCITE.get(b, '?')}"
    return {"axis": axis, "effects": [effect, b], "message": msg,
            "excitation": f"a reference with {excite} would separate them", "detail": detail}


def beyond_claims(rnd, f: explain.Finding, claims: list[explain.Finding], floor: float
                  ) -> tuple[float, float]:
    """(RMS [N m], p-value) of what finding f explains beyond the effects already claimed
    on its axis: its Jacobian orthogonalised to theirs (refined on this round's model),
    fitted to this round's residual (HAC Wald test with the floor's systematic term).  A
    second claim must explain a part the first ones cannot."""
    ctx = rnd.contexts[f.axis]
    i = f.candidate.idx
    ia, ib = _common(i, ctx.idx)
    xa = f.fit.jac[ia]
    xb = np.hstack([c.candidate.rebind_claimed(ctx).X[ctx.idx][ib] for c in claims])
    qb = _basis(xb)
    z = xa - qb @ (qb.T @ xa)
    z = _basis(z, rtol=1e-6 * max(float(np.linalg.norm(xa)), 1e-300) / max(
        float(np.linalg.norm(z)), 1e-300)) if np.any(z) else z[:, :0]
    if not z.shape[1]:
        return 0.0, 1.0
    r = ctx.r[i][ia]
    g = z.T @ r
    e = r - z @ g
    cov, dof = explain.covariance(z, e, floor)
    _w, p = stats.wald(g, cov, dof)
    return math.sqrt(max(float(r @ r - e @ e), 0.0) / r.size), p


def statement(axis: str, effect: str, clash: dict) -> dict:
    """The user-facing sentence for a pair this run cannot separate."""
    b = clash["rival"]
    msg = (f"{effect} {axis} and {b} {axis} explain the same residual; this run cannot "
           f"separate them ({effect} varies with {DEPENDS.get(effect, '?')}, {b} with "
           f"{DEPENDS.get(b, '?')}; held-out residual left {clash['held_out_left']:.1%} and "
           f"{clash['rival_held_out_left']:.1%}, jointly {clash['joint_left']:.1%})")
    return _pair(axis, effect, b, msg, clash)


def _normalised(x: np.ndarray) -> np.ndarray:
    s = np.sqrt(np.mean(x**2, axis=0))
    return x / np.where(s > 0, s, 1.0)


def condition(x: np.ndarray) -> float:
    """Condition number of the information matrix XᵀX, columns scaled to unit RMS."""
    if x.shape[1] == 0:
        return 1.0
    s = np.linalg.svd(_normalised(x), compute_uv=False)
    return float((s[0] / s[-1]) ** 2) if s[-1] > 0 else math.inf


def joint_fit(rnd, added: list[explain.Finding], floor: dict[str, float]
              ) -> tuple[dict, dict[str, list]]:
    """Per axis with claims: the joint refit of its claims on the last residual.

    Returns (report, {axis: [(candidate, Δθ), ...]}) and updates each claim's
    parameters, uncertainty and interval to the joint ones."""
    report, steps = {}, {}
    for axis in dict.fromkeys(f.axis for f in added):
        claims = [f for f in added if f.axis == axis]
        ctx = rnd.contexts[axis]
        cands = [f.candidate.rebind_claimed(ctx) for f in claims]
        i = ctx.idx
        x = np.hstack([c.X[i] for c in cands])
        r = ctx.r[i]
        try:
            delta = np.linalg.lstsq(x, r, rcond=None)[0]
        except np.linalg.LinAlgError:
            continue
        e = r - x @ delta
        cov, dof = explain.covariance(x, e, floor[axis])
        res = np.concatenate([np.asarray(c.resolution or (0.0,) * c.size) for c in cands])
        cov = cov + np.diag(res**2 / 12.0)
        k = 0
        steps[axis] = []
        for f, c in zip(claims, cands, strict=True):
            m = c.size
            d, cv = delta[k:k + m], cov[k:k + m, k:k + m]
            k += m
            if c.check(d) is not None or isinstance(f.candidate, ProfileC):
                d = np.zeros(m)  # a profiled fit is its own optimum; the step is first order
            steps[axis].append((c, d))
            f.params = c.params(d)
            f.uncertainty, f.interval = explain.uncertainty(c, d, cv, dof)
            name, value = c.main(f.params)
            f.main = (name, value, explain.main_sigma(f.uncertainty, name))
            f.dof = dof
        report[axis] = {"claims": [f"{f.effect}" for f in claims],
                        "condition": condition(x), "dof": dof,
                        "residual_rms_mnm": float(np.sqrt(np.mean(e**2))) * 1e3}
    return report, steps


PARAMETERS = ("fc_pos", "fs_pos", "fc_neg", "fs_neg", "log_vs", "sigma2")  # the friction
# sensitivities of `residual.friction_along`, in its order


def parameter_columns(ctx: Context) -> tuple[list[str], np.ndarray]:
    """One column per physical parameter of the catalogue on this axis, −∂r/∂q at the
    model on the fit samples: the LuGre levels, the Stribeck velocity (log), σ2, the
    friction scale at each knot but the last (a uniform scale is the levels' own
    change), the load torque, the torque gain (relative), the added mass, the delay."""
    from servohil.analysis.candidates import DelayC, InertiaC, LoadTorqueC, TorqueGainC

    i = ctx.idx
    nk = ctx.knots.size
    fj = ctx.friction_jacobian()[i][:, :len(PARAMETERS) + max(nk - 1, 0)]
    names = list(PARAMETERS) + [f"scale@{x * 1e3:.3g}mm" for x in ctx.knots[:-1]]
    cols = [fj]
    for cls, name in ((LoadTorqueC, "torque"), (TorqueGainC, "gain"),
                      (InertiaC, "added_mass")):
        cols.append(cls(ctx).X[i])
        names.append(name)
    delay = DelayC.__new__(DelayC)
    delay.ctx = ctx
    cols.append(delay.jacobian(np.array([0.0]))[i])
    names.append("delay")
    return names, np.hstack(cols)


def information(ctx: Context, floor: float | None = None) -> dict:
    """The joint information of the catalogue's parameters on one axis: its condition
    number (columns scaled to unit RMS), the least separable pair, and (with the floor)
    the smallest change of each parameter this run could claim on its own."""
    names, x = parameter_columns(ctx)
    keep = np.isfinite(x).all(axis=0) & np.any(x, axis=0)
    out = {"condition": condition(x[:, keep]), "columns": [n for n, k in zip(names, keep,
                                                                            strict=True) if k]}
    xn = _normalised(x[:, keep])
    cor = xn.T @ xn / xn.shape[0]  # the cosines of the columns (regressors, no intercept)
    np.fill_diagonal(cor, 0.0)
    a, b = np.unravel_index(np.argmax(np.abs(cor)), cor.shape)
    kept = out["columns"]
    if len(kept) > 1:
        out["least_separable"] = {"columns": [kept[a], kept[b]],
                                  "correlation": float(cor[a, b])}
    if floor is not None:
        rms = np.sqrt(np.mean(x**2, axis=0))
        out["smallest_claimable"] = {
            n: (explain.FLOOR_FACTOR * floor / v if v > 0 else math.inf)
            for n, v in zip(names, rms, strict=True)}
        out["units"] = {"fc_pos": "N", "fs_pos": "N", "fc_neg": "N", "fs_neg": "N",
                        "log_vs": "ln", "sigma2": "N s/m", "torque": "N m",
                        "gain": "relative", "added_mass": "kg", "delay": "s"}
    return out


def information_condition(meas, model=None, bandwidth: float | None = None) -> dict:
    """Per axis of a measurement (a log, or the offline loop of a designed reference):
    `information` of the catalogue's parameters on it, with this run's floor."""
    from servohil.analysis import floor as floor_mod
    from servohil.analysis import motion as motion_mod
    from servohil.analysis.candidates import context
    from servohil.analysis.residual import DEFAULT_BANDWIDTH_HZ

    if model is not None:
        meas = meas.with_model(model)
    out = {}
    for name in meas.axes:
        axis = meas.model.axis(name)
        sig = meas.signals(name, bandwidth or DEFAULT_BANDWIDTH_HZ)
        p, tab = axis.kernel_params()
        mo = motion_mod.reconstruct(sig.measured, sig.applied, sig.dt, p, tab,
                                    restart=sig.restart)
        out[name] = information(context(name, axis, sig, mo), floor_mod.noise_floor(axis, sig))
    return out
