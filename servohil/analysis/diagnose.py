"""`servohil diagnose`: compare, locate, explain, and claim one effect at a time.

Per axis the motion is reconstructed with the model (`motion`), the torque residual
computed along it (`residual`), and every candidate of the catalogue fitted, cross-
validated and tested on it (`explain`).  Claims are made by forward selection: the
best candidate that passes every test is added to the model, the residual of its axis
is recomputed with it, and the next claim must pass the same tests on what is left;
selection stops when none does.  A candidate is claimed only when

- its fit is validated on every held-out time block and significant (HAC Wald test,
  Bonferroni over the candidates and harmonics tried),
- it removes at least ``min_reduction`` of the held-out squared residual and explains
  more than `explain.FLOOR_FACTOR` times this run's noise floor (`floor`),
- no other candidate explains the same part of the residual (`confounding`), and
- the model with it, refitted without each time block, predicts that block better,
  both k steps ahead and over windowed simulations (`compare`).

The last model's claims are refitted jointly (`confounding.joint_fit`): their values
and 95 % intervals are the joint ones.  An axis whose prediction the written model
would make worse gets none of its claims written.
"""

from __future__ import annotations

import math
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace

import numpy as np
from scipy import signal as sps

from servohil import threadlimit
from servohil.analysis import compare as cmp
from servohil.analysis import confounding, explain, floor, locate
from servohil.analysis import motion as motion_mod
from servohil.analysis import residual as res_mod
from servohil.analysis.candidates import NOT_CANDIDATES, Context, ProfileC, candidates, context
from servohil.analysis.measurement import Measurement
from servohil.analysis.residual import DEFAULT_BANDWIDTH_HZ, Signals
from servohil.plant.machine import Axis, Machine

MAX_CLAIMS = 6
WARM_UP_S = 1.0  # friction integrated this long before a held-out block's predictions


@dataclass
class Options:
    bandwidth: float = DEFAULT_BANDWIDTH_HZ
    horizon: int = 10  # cycles of the k-step-ahead prediction
    iterate: int = MAX_CLAIMS  # most claims the forward selection makes
    alpha: float = explain.ALPHA
    min_reduction: float = explain.MIN_REDUCTION
    folds: int = explain.FOLDS
    observer_hz: float = motion_mod.BANDWIDTH_HZ
    substeps: int = motion_mod.SUBSTEPS
    analysed_s: float = 60.0  # a longer log is analysed on segments of it, this long in all
    segment_s: float = 10.0
    progress: bool = False


class Progress:
    """A one-line bar on stderr (only when enabled): ``diagnose [####......]  40% text``."""

    def __init__(self, total: int, enabled: bool) -> None:
        self.total, self.done, self.enabled = max(total, 1), 0, enabled
        self.t0 = time.monotonic()

    def step(self, text: str = "") -> None:
        self.done += 1
        if not self.enabled:
            return
        f = min(self.done / self.total, 1.0)
        bar = "#" * int(30 * f) + "." * (30 - int(30 * f))
        sys.stderr.write(f"\rdiagnose [{bar}] {f:4.0%} {time.monotonic() - self.t0:5.1f} s "
                         f"{text[:40]:<40}")
        sys.stderr.flush()

    def close(self) -> None:
        if self.enabled:
            self.done = self.total - 1
            self.step("done")
            sys.stderr.write("\n")
            sys.stderr.flush()


@dataclass
class Round:
    model: Machine
    contexts: dict[str, Context]
    figures: dict[str, dict]  # per axis compare figures
    findings: list[explain.Finding]  # every candidate fitted, claimable first
    n_tried: int = 0


@dataclass
class Diagnosis:
    measurement: Measurement
    signals: dict[str, Signals]
    rounds: list[Round]
    added: list[explain.Finding]  # the claims, in the order they were made
    final: Round
    unexplained: dict
    located: dict[str, dict]  # per axis, of the first round's residual
    options: Options
    seconds: float = 0.0
    extra: dict = field(default_factory=dict)
    floors: dict[str, float] = field(default_factory=dict)  # N m RMS per axis
    confounded: list[dict] = field(default_factory=list)
    joint: dict = field(default_factory=dict)
    unobservable: list[dict] = field(default_factory=list)
    information: dict = field(default_factory=dict)
    written: Machine | None = None
    withheld: list[dict] = field(default_factory=list)  # claims not written, and why
    steps: list[list] = field(default_factory=list)  # the claims made in each round
    segments: list = field(default_factory=list)  # cycles analysed, when the log was cut

    @property
    def model(self) -> Machine:
        """The model to write: the claims added, except those of an axis whose prediction
        they would make worse."""
        return self.written or self.final.model

    def waterfall(self) -> list[dict]:
        """Errors of the model after each round of claims (round 0: the model as given)."""
        steps = [None, *self.steps]
        return [{"added": None if s is None else ", ".join(f"{f.effect} ({f.axis})" for f in s),
                 **_errors(r.figures)} for s, r in zip(steps, self.rounds, strict=True)]

    def to_json(self) -> dict:
        base = _errors(self.rounds[0].figures)
        findings = [f.to_json() for f in self.added]
        seen = {(f.effect, f.axis) for f in self.added}
        findings += [f.to_json() for f in self.final.findings
                     if (f.effect, f.axis) not in seen]
        return {
            "baseline": base,
            "findings": findings,
            "claims": [f"{f.effect} ({f.axis})" for f in self.added],
            "unexplained": self.unexplained,
            "waterfall": self.waterfall(),
            "axes": {n: _public(fig) for n, fig in self.rounds[0].figures.items()},
            "axes_final": {n: _public(fig) for n, fig in self.final.figures.items()},
            "located": {n: {"best": loc["best"], "explained": locate.summary(loc)}
                        for n, loc in self.located.items()},
            "confounded": self.confounded,
            "unobservable": self.unobservable,
            "information": self.information,
            "joint_fit": self.joint,
            "floor_mnm": {n: v * 1e3 for n, v in self.floors.items()},
            "not_written": self.withheld,
            "not_candidates": NOT_CANDIDATES,
            "model_written": None,
            "settings": {"bandwidth_hz": self.options.bandwidth,
                         "horizon_cycles": self.options.horizon,
                         "iterate": self.options.iterate, "alpha": self.options.alpha,
                         "min_reduction": self.options.min_reduction,
                         "floor_factor": explain.FLOOR_FACTOR,
                         "observer_hz": self.options.observer_hz,
                         "substeps": self.options.substeps,
                         "folds": self.options.folds, "model": self.measurement.model.source,
                         "log": self.measurement.source,
                         "duration_s": self.measurement.n * self.measurement.ts,
                         "analysed_s": next(iter(self.signals.values())).n
                         * self.measurement.ts,
                         "segments_s": [[a * self.measurement.ts, b * self.measurement.ts]
                                        for a, b in self.segments]},
            "seconds": self.seconds,
            **self.extra,
        }


def _public(fig: dict) -> dict:
    return {k: v for k, v in fig.items() if not k.startswith("_")}


def _errors(figures: dict[str, dict]) -> dict:
    """Errors over all axes: RMS of the per-axis RMS values, mean fit.

    ``fit_percent`` is the k-step prediction's fit to the measured H-cycle increments
    (the open-loop simulation of a friction axis drifts without bound, so its fit, also
    given, says little)."""
    def rms(key):
        return float(math.sqrt(np.mean([f[key] ** 2 for f in figures.values()])))

    def mean(key):
        return float(np.mean([f[key] for f in figures.values()]))
    return {"prediction_rms_counts": rms("prediction_rms_counts"),
            "window_simulation_rms_counts": rms("window_simulation_rms_counts"),
            "torque_rms_mnm": rms("torque_rms_mnm"),
            "fit_percent": mean("prediction_increment_fit_percent"),
            "simulation_fit_percent": mean("simulation_fit_percent"),
            "simulation_rms_counts": rms("simulation_rms_counts")}


UNCHANGED = 0.005  # a prediction error this much larger counts as unchanged (refinements)
OWN_MOTION_LEADS = 4  # leading findings per axis judged along their own model's motion
SCREEN = 0.7  # a nonlinear candidate explaining less than this share of the best linear
# one's RMS at first order is not iterated
MECHANICAL = ("torque_gain", "inertia", "delay")  # effects that change the motion's fine
# structure (the vibration the quantised torque excites), so the motion is reconstructed
# again with them before they are judged


@dataclass
class _Axis:
    """One axis' analysis under one model (the unit a round recomputes)."""

    ctx: Context
    figures: dict
    findings: list


def _motion(axis: Axis, sig: Signals, opts: Options) -> motion_mod.Motion:
    p, tab = axis.kernel_params()
    return motion_mod.reconstruct(sig.measured, sig.applied, sig.dt, p, tab, opts.observer_hz,
                                  opts.substeps, sig.restart)


def _analysed(meas: Measurement, opts: Options) -> Measurement:
    """What is analysed of a measurement: a log longer than ``analysed_s``, on segments."""
    if meas.n * meas.ts > opts.analysed_s:
        return meas.segmented(opts.analysed_s, opts.segment_s)
    return meas


def _floors(meas: Measurement, sigs: dict[str, Signals]) -> dict[str, float]:
    """Each axis' noise floor [N m RMS], the axes on threads of their own."""
    with ThreadPoolExecutor(max_workers=2) as pool:
        return dict(zip(sigs, pool.map(
            lambda n: floor.noise_floor(meas.model.axis(n), sigs[n]), sigs), strict=True))


def _compared(name: str, axis: Axis, sig: Signals, opts: Options) -> tuple[Context, dict]:
    """One axis under one model: its context (the motion rebuilt, the residual) and its
    compare figures."""
    ctx = context(name, axis, sig, _motion(axis, sig, opts))
    return ctx, cmp.compare(axis, sig, ctx.base, axis.encoder_counts / (2 * math.pi),
                            opts.horizon)


class _Engine:
    """Rounds of the forward selection; an axis is recomputed only when its model changed."""

    def __init__(self, meas: Measurement, sigs: dict[str, Signals], opts: Options,
                 progress: Progress) -> None:
        self.meas, self.sigs, self.opts, self.progress = meas, sigs, opts, progress
        self.floors = _floors(meas, sigs)
        self.cache: dict[str, tuple[Axis, _Axis]] = {}
        self.n_tried = 0

    def _evaluate(self, c, fl: float, baseline: np.ndarray | None = None,
                  screen: float = 0.0):
        return explain.evaluate(c, n_tried=self.n_tried, alpha=self.opts.alpha,
                                min_reduction=self.opts.min_reduction, floor=fl,
                                folds=self.opts.folds, baseline=baseline, screen=screen)

    def _axis(self, name: str, axis: Axis) -> _Axis:
        sig, opts = self.sigs[name], self.opts
        ctx, figures = _compared(name, axis, sig, opts)
        cands = candidates(ctx) if ctx.usable else []
        if not self.n_tried:
            self.n_tried = max(len(cands), 11) * len(self.sigs)
        fl = self.floors[name]
        # the linear candidates first: the best of them screens the nonlinear fits
        found = [f for f in (self._evaluate(c, fl) for c in cands if c.linear) if f is not None]
        best_lin = max((f.explained_rms for f in found), default=0.0)
        found += [f for f in (self._evaluate(c, fl, screen=SCREEN * best_lin)
                              for c in cands if not c.linear) if f is not None]
        top = max((f.reduction for f in found), default=0.0)
        for i, f in enumerate(found):
            if f.effect in MECHANICAL and f.validated and f.reduction >= max(
                    opts.min_reduction, 0.5 * top) and \
                    f.explained_rms >= explain.FLOOR_FACTOR * fl:
                g = self._refine(name, axis, ctx, f)
                if g is not None and g.rms_after < f.rms_after:
                    found[i] = g
        best: dict[str, explain.Finding] = {}
        for f in found:
            if f.effect not in best or _better(f, best[f.effect]):
                best[f.effect] = f
        return _Axis(ctx, figures, self._own_motion(name, axis, ctx, list(best.values())))

    def _own_motion(self, name: str, axis: Axis, ctx: Context, found: list) -> list:
        """The leading claimable findings judged on equal terms: each fitted along the
        motion rebuilt under the model with it (``own_left``: the share of the squared
        residual it then leaves) — by a profile fit for one parameter, a refit once for
        more.  Along the motion of the model without it, an effect that changes how the
        axis sticks, creeps or vibrates would carry that model's reconstruction error,
        and its rivals would look better or worse than they are."""
        lead = sorted((f for f in found if f.significant), key=lambda f: -f.reduction)
        if not lead:
            return found
        best = lead[0].reduction
        for f in lead[:OWN_MOTION_LEADS]:
            if f.reduction < 0.5 * best:
                continue
            r0 = ctx.r[f.candidate.idx]
            n0 = float(r0 @ r0)
            if f.theta.size == 1 and not isinstance(f.candidate, ProfileC):
                g = self._refine(name, axis, ctx, f)
                if g is not None and g.significant:
                    found[found.index(f)] = f = g
            if isinstance(f.candidate, ProfileC):  # fitted along its own motion
                r = f.candidate.new_residual(f.theta)[f.candidate.idx]
                f.own_left = float(r @ r) / n0 if n0 > 0 else 0.0
                continue
            sig = self.sigs[name]
            ctx_1 = context(name, axis, sig, _motion(f.candidate.apply(axis, f.theta), sig,
                                                     self.opts))
            g = self._evaluate(f.candidate.rebind(ctx_1), self.floors[name], baseline=ctx.r)
            if g is not None and n0 > 0:  # refitted once along the motion of its model
                f.own_left = (g.rms_after / f.rms_before) ** 2
        return found

    def _refine(self, name: str, axis: Axis, ctx: Context, f: explain.Finding):
        """A one-parameter finding fitted again with the motion reconstructed for each
        value (`candidates.ProfileC`)."""
        sig, opts = self.sigs[name], self.opts
        c = ProfileC(f.candidate, lambda a: _motion(a, sig, opts), float(f.theta[0]))
        return self._evaluate(c, self.floors[name])

    def round(self, model: Machine) -> Round:
        todo = [n for n in self.sigs if n not in self.cache or self.cache[n][0] != model.axis(n)]
        with ThreadPoolExecutor(max_workers=min(len(todo), 2) or 1) as pool:
            done = dict(zip(todo, pool.map(lambda n: self._axis(n, model.axis(n)), todo),
                            strict=True))
        for name, ax in done.items():
            self.cache[name] = (model.axis(name), ax)
            self.progress.step(f"round on axis {name}")
        contexts = {n: self.cache[n][1].ctx for n in self.sigs}
        figures = {n: self.cache[n][1].figures for n in self.sigs}
        findings = explain.order([f for n in self.sigs for f in self.cache[n][1].findings])
        return Round(model, contexts, figures, findings, self.n_tried)


def _rank(f: explain.Finding) -> tuple:
    """Claimable first; among them the least residual left along their own motion, then
    the largest held-out reduction."""
    own = f.own_left if f.own_left is not None else math.inf
    return (not f.significant, own, -f.reduction)


def _better(a: explain.Finding, b: explain.Finding) -> bool:
    """Of two forms of one effect: the claimable one, else the larger held-out reduction."""
    if a.significant != b.significant:
        return a.significant
    return a.reduction > b.reduction


def with_finding(model: Machine, f: explain.Finding) -> Machine:
    """The model with a finding's effect added on its axis."""
    axes = dict(model.axes)
    axes[f.axis] = f.candidate.apply(model.axis(f.axis), f.theta)
    return replace(model, axes=axes, source=f"{model.source} + {f.effect} ({f.axis})", text="")


def _fold_spans(ctx: Context, folds: int) -> list[tuple[int, int]]:
    block = explain.fold_blocks(ctx.idx.size, folds)
    spans = []
    for f in range(folds):
        i = ctx.idx[block == f]
        spans.append((int(i[0]), int(i[-1]) + 1))
    return spans


def held_out_prediction(base: Context, f: explain.Finding, opts: Options) -> dict:
    """Prediction errors [counts RMS] of the model as it is and with the finding refitted
    without each time block, on that block: k steps ahead and windowed simulation."""
    cand = f.candidate.ctx
    sig = base.sig
    cpr = base.axis.encoder_counts / (2 * math.pi)
    tot = {"kstep_sse": [0.0, 0.0], "kstep_n": [0, 0], "window_sse": [0.0, 0.0],
           "window_n": [0, 0]}
    warm = int(WARM_UP_S / sig.ts)
    per_fold = max(1, cmp.MAX_STARTS // opts.folds)
    mask = sig.mask & base.base.determined
    motion, z_cand = cand.motion, cand.base.z
    if isinstance(f.candidate, ProfileC):  # its motion depends on it (at the full fit)
        motion, z_cand = f.candidate.motion(f.theta), f.candidate.z(f.theta)
    for (lo, hi), th in zip(_fold_spans(base, opts.folds), f.fold_thetas, strict=True):
        axis = f.candidate.apply(cand.axis, th)
        z = z_cand
        if axis.friction != cand.axis.friction or any(
                e.type == "position_friction" for e in axis.effects):
            k0 = max(0, lo - warm)
            p, tab = axis.kernel_params()
            _f, zs, _d = res_mod.friction_along(motion, p, tab, span=(k0, hi),
                                                z0=float(z_cand[k0]))
            z = z_cand.copy()
            z[k0:hi] = zs
        for j, (ax, mo, zz) in enumerate(((base.axis, base.motion, base.base.z),
                                          (axis, motion, z))):
            e = base.cache.get(("prediction", lo, hi)) if j == 0 else None
            if e is None:
                e = cmp.prediction_errors(ax, mo, zz, sig, opts.horizon, lo, hi,
                                          max_starts=per_fold,
                                          max_windows=max(1, cmp.MAX_WINDOWS // opts.folds),
                                          mask=mask)
                if j == 0:
                    base.cache[("prediction", lo, hi)] = e
            for k in tot:
                tot[k][j] += e[k]

    def rms(key, j):
        return math.sqrt(tot[key + "_sse"][j] / max(tot[key + "_n"][j], 1)) * cpr
    out = {"kstep_rms_counts": [rms("kstep", 0), rms("kstep", 1)],
           "window_rms_counts": [rms("window", 0), rms("window", 1)]}
    out["improved"] = bool(out["kstep_rms_counts"][1] < out["kstep_rms_counts"][0]
                           and out["window_rms_counts"][1] < out["window_rms_counts"][0])
    return out


def _claimable(rnd: Round, f: explain.Finding, opts: Options, engine: _Engine,
               confounded: list[dict], claims: list[explain.Finding]) -> bool:
    """The tests beyond `explain`'s: a part of the residual the axis' claims (``claims``)
    do not explain already, not confounded with a rival (unless it refines an effect
    already claimed), and the prediction."""
    refinement = any(c.effect == f.effect for c in claims)
    floor_ = engine.floors[f.axis]
    if claims and not refinement:
        beyond, p = confounding.beyond_claims(rnd, f, claims, floor_)
        if beyond < max(explain.FLOOR_FACTOR * floor_, 0.5 * f.explained_rms) or \
                p >= opts.alpha / rnd.n_tried:
            f.significant = False
            f.note = "; ".join([f.note] * bool(f.note) + [
                f"explains what {', '.join(c.effect for c in claims)} already does "
                f"({beyond * 1e3:.4f} mN·m RMS beyond it)"])
            return False
    # the rivals this run cannot separate from f, each with its statement (None: made)
    pairs: list[tuple[str, dict | None]] = []
    if not refinement:
        pairs = [(c["rival"], confounding.statement(f.axis, f.effect, c))
                 for c in confounding.rivals(rnd, f, floor_)]
        if not pairs:  # a rival judged earlier found this one inseparable
            pairs = [(e, None) for x in confounded if x["axis"] == f.axis
                     and f.effect in x["effects"] for e in x["effects"] if e != f.effect]
        if not pairs:  # f's value holds only without an effect it does not claim
            pairs = [(d["rival"], confounding.dependence_statement(f.axis, f.effect, d))
                     for d in confounding.dependence(rnd, f, floor_)]
    if pairs:
        f.significant = False
        f.confounded = [rival for rival, _ in pairs]
        for rival, said in pairs:
            if said is not None and not any(
                    set(x["effects"]) == {f.effect, rival} and x["axis"] == f.axis
                    for x in confounded):
                confounded.append(said)
        f.note = "; ".join([f.note] * bool(f.note) + [
            f"cannot be separated from {', '.join(f.confounded)} on this run"])
        return False
    if not f.prediction:
        f.prediction = held_out_prediction(rnd.contexts[f.axis], f, opts)
    k0, k1 = f.prediction["kstep_rms_counts"]
    w0, w1 = f.prediction["window_rms_counts"]
    # a refinement of a claim may leave predictions at their floor unchanged; never worse
    kept = refinement and k1 <= k0 * (1 + UNCHANGED) and w1 <= w0 * (1 + UNCHANGED)
    if not (f.prediction["improved"] or kept):
        f.significant = False
        f.note = "; ".join([f.note] * bool(f.note) + [
            f"the model with it predicts held-out data no better (k-step {k0:.2f} -> {k1:.2f},"
            f" windowed simulation {w0:.1f} -> {w1:.1f} counts)"])
        return False
    return True


def unexplained(rnd: Round, baseline: dict, floors: dict[str, float]) -> dict:
    """What the last model leaves: size against the floor, where it lives, its spectrum."""
    per_axis = {}
    structured = False
    for name, ctx in rnd.contexts.items():
        sig = ctx.sig
        fig = rnd.figures[name]
        if not ctx.usable:
            rms = ctx.base.rms(sig.mask) if sig.mask.any() else math.nan
            per_axis[name] = {
                "usable": False, "structured": False, "torque_rms_mnm": rms * 1e3,
                "floor_mnm": floors[name] * 1e3, "times_floor": math.nan,
                "prediction_rms_counts": fig["prediction_rms_counts"],
                "window_simulation_rms_counts": fig["window_simulation_rms_counts"],
                "where": "-", "where_explained": 0.0, "explained": {},
                "spectrum_peaks_hz": [], "angle_orders": [],
                "note": f"{ctx.unusable_because[0]}: nothing can be said about it"}
            continue
        loc = locate.locate(sig, ctx.r, ctx.screw, ctx.idx, ctx.orders)
        m = sig.mask & ctx.base.determined
        f, p = sps.welch(ctx.r[m], fs=1.0 / sig.ts, nperseg=min(4096, int(m.sum())))
        p[0] = 0.0
        top = np.argsort(p)[::-1][:5]
        angle = loc["conditionings"].get("motor_angle", {}).get("profile", {})
        rms = ctx.base.rms(m)
        best = loc["conditionings"][loc["best"]]
        big = rms > explain.FLOOR_FACTOR * floors[name]  # the floor is the noise
        structured |= big
        per_axis[name] = {"usable": True, "torque_rms_mnm": rms * 1e3,
                          "floor_mnm": floors[name] * 1e3,
                          "times_floor": rms / floors[name] if floors[name] else math.inf,
                          "prediction_rms_counts": fig["prediction_rms_counts"],
                          "window_simulation_rms_counts": fig["window_simulation_rms_counts"],
                          "where": loc["best"],
                          "where_explained": best["explained"],
                          "explained": locate.summary(loc),
                          "spectrum_peaks_hz": [float(f[i]) for i in top],
                          "angle_orders": angle.get("orders", []),
                          "structured": bool(big)}
    tot = _errors(rnd.figures)
    frac = tot["torque_rms_mnm"] / baseline["torque_rms_mnm"] if baseline["torque_rms_mnm"] else 0
    note = ("residual structure that no candidate explains: see where it lives and its "
            "spectrum" if structured else
            "what is left is at this run's noise floor; effects without a torque "
            "signature on this run are listed under unobservable"
            if any(a["usable"] for a in per_axis.values()) else
            "no axis could be analysed on this run (see each axis' note): nothing is known "
            "of what the model leaves")
    return {"torque_rms_mnm": tot["torque_rms_mnm"], "fraction_of_baseline_rms": frac,
            "structured": bool(structured), "axes": per_axis, "note": note}


def compare_figures(meas: Measurement, opts: Options | None = None
                    ) -> tuple[dict[str, dict], dict[str, float]]:
    """The compare figures of every axis under the measurement's own model, and the noise
    floors [mN·m]: what `diagnose` reports as its ``axes`` and ``floor_mnm`` before any
    candidate is tried (`servohil replay --through-model`)."""
    opts = opts or Options()
    with threadlimit.limited():
        meas = _analysed(meas, opts)
        sigs = {name: meas.signals(name, opts.bandwidth) for name in meas.axes}
        figures = {name: _public(_compared(name, meas.model.axis(name), sig, opts)[1])
                   for name, sig in sigs.items()}
        floors = {name: v * 1e3 for name, v in _floors(meas, sigs).items()}
    return figures, floors


def diagnose(meas: Measurement, opts: Options | None = None) -> Diagnosis:
    """The diagnosis of a measurement (module docstring); the BLAS pools held to one
    thread (`threadlimit`): the axes run on threads of their own."""
    with threadlimit.limited():
        return _diagnose(meas, opts)


def _diagnose(meas: Measurement, opts: Options | None) -> Diagnosis:
    opts = opts or Options()
    t0 = time.monotonic()
    whole = meas
    meas = _analysed(meas, opts)
    n_axes = len(meas.axes)
    progress = Progress(n_axes * (2 * (min(opts.iterate, 3) + 1) + 1), opts.progress)
    sigs = {}
    for name in meas.axes:
        sigs[name] = meas.signals(name, opts.bandwidth)
        progress.step(f"signals {name}")
    engine = _Engine(meas, sigs, opts, progress)
    rounds = [engine.round(meas.model)]
    located = {n: locate.locate(c.sig, c.r, c.screw, c.idx, c.orders)
               for n, c in rounds[0].contexts.items() if c.usable}
    claims: dict[tuple[str, str], explain.Finding] = {}
    steps: list[list[explain.Finding]] = []
    confounded: list[dict] = []
    while len(steps) < opts.iterate:
        cur = rounds[-1]
        picks: dict[str, explain.Finding] = {}
        for f in sorted(cur.findings, key=_rank):
            if f.significant and f.axis not in picks and _claimable(
                    cur, f, opts, engine, confounded,
                    [c for c in claims.values() if c.axis == f.axis]):
                picks[f.axis] = f
        if not picks:
            break
        model = cur.model
        for f in picks.values():
            model = with_finding(model, f)
            key = (f.effect, f.axis)
            if key in claims:
                f.note = "; ".join([f.note] * bool(f.note) + [f"refined in round {len(steps) + 1}"])
            claims[key] = f
        steps.append(list(picks.values()))
        rounds.append(engine.round(model))
    added = list(claims.values())
    final = rounds[-1]
    joint, joint_steps = confounding.joint_fit(final, added, engine.floors)
    joint_model = final.model
    for name, axis_steps in joint_steps.items():
        axes = dict(joint_model.axes)
        for c, d in axis_steps:
            axes[name] = c.apply(axes[name], d)
        joint_model = replace(joint_model, axes=axes, text="")
    written, withheld = written_model(rounds, added, joint_model)
    progress.close()
    d = Diagnosis(whole, sigs, rounds, added, final,
                  unexplained(final, _errors(rounds[0].figures), engine.floors), located, opts,
                  floors=engine.floors, confounded=confounded, joint=joint,
                  written=written, withheld=withheld, steps=steps,
                  segments=meas.segments or [])
    d.unobservable = floor.unobservable(final, engine.floors)
    for f in added:  # what else this run would have seen as the same constant
        h = floor.lowest_order(final.contexts[f.axis])
        if f.effect == "load_torque" and h > 1:
            f.note = "; ".join([f.note] * bool(f.note) + [
                f"a cogging below order {h}/rev would look the same on this run"])
    d.information = {n: confounding.information(c, engine.floors[n])
                     for n, c in rounds[0].contexts.items() if c.usable}
    d.seconds = time.monotonic() - t0
    return d


def written_model(rounds: list[Round], added: list[explain.Finding], joint: Machine
             ) -> tuple[Machine | None, list[dict]]:
    """The model with the claims of every axis whose prediction they do not make worse."""
    first, last = rounds[0].figures, rounds[-1].figures
    worse = []
    for name in first:
        k0, k1 = first[name]["prediction_rms_counts"], last[name]["prediction_rms_counts"]
        w0 = first[name]["window_simulation_rms_counts"]
        w1 = last[name]["window_simulation_rms_counts"]
        if any(f.axis == name for f in added) and (k1 > k0 or w1 > w0):
            worse.append((name, k0, k1, w0, w1))
    if not worse:
        return (joint if added else None), []
    bad = {w[0] for w in worse}
    model = replace(joint, axes={n: (rounds[0].model.axis(n) if n in bad else a)
                                 for n, a in joint.axes.items()})
    withheld = [{"axis": n, "claims": [f"{f.effect} ({f.axis})" for f in added if f.axis == n],
                 "why": f"the model with them predicts axis {n} worse (k-step {k0:.2f} -> "
                        f"{k1:.2f}, windowed simulation {w0:.1f} -> {w1:.1f} counts)"}
                for n, k0, k1, w0, w1 in worse]
    return model, withheld
