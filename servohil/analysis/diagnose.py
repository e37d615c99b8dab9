"""`servohil diagnose`: compare, locate, explain, add, and the waterfall of the error.

One round: per axis the model's torque residual and compare figures, every candidate of
every axis fitted and scored (`explain`); the best claimed finding is added to the model
and, with ``iterate`` > 1, the next round starts from that model (greedy).  The
waterfall is the error after each addition; what is left after the last round is
located and reported as ``unexplained``.  The signals (smoothing, derivatives) do not
depend on the model and are computed once.
"""

from __future__ import annotations

import math
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace

import numpy as np
from scipy import signal as sps

from servohil.analysis import compare as cmp
from servohil.analysis import explain, locate
from servohil.analysis.candidates import NOT_CANDIDATES, Context, candidates, context
from servohil.analysis.measurement import Measurement
from servohil.analysis.residual import DEFAULT_BANDWIDTH_HZ, Signals, signals
from servohil.plant.machine import Machine


@dataclass
class Options:
    bandwidth: float = DEFAULT_BANDWIDTH_HZ
    horizon: int = 10  # cycles of the k-step-ahead prediction
    iterate: int = 1
    alpha: float = explain.ALPHA
    min_reduction: float = explain.MIN_REDUCTION
    min_torque: float = explain.MIN_TORQUE
    folds: int = explain.FOLDS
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
    findings: list[explain.Finding]


@dataclass
class Diagnosis:
    measurement: Measurement
    signals: dict[str, Signals]
    rounds: list[Round]
    added: list[explain.Finding]
    final: Round
    unexplained: dict
    located: dict[str, dict]  # per axis, of the first round's residual
    options: Options
    seconds: float = 0.0
    extra: dict = field(default_factory=dict)

    @property
    def model(self) -> Machine:
        """The model with every added finding."""
        return self.final.model

    def waterfall(self) -> list[dict]:
        """Errors of the model after 0, 1, ... additions (round i has i findings added)."""
        steps = [None, *self.added]
        return [{"added": None if f is None else f"{f.effect} ({f.axis})", **_errors(r.figures)}
                for f, r in zip(steps, self.rounds, strict=True)]

    def to_json(self) -> dict:
        base = _errors(self.rounds[0].figures)
        findings = [f.to_json() for f in self.added]
        seen = {(f.effect, f.axis) for f in self.added}
        findings += [f.to_json() for f in self.rounds[-1].findings
                     if (f.effect, f.axis) not in seen]
        return {
            "baseline": base,
            "findings": findings,
            "unexplained": self.unexplained,
            "waterfall": self.waterfall(),
            "axes": {n: _public(fig) for n, fig in self.rounds[0].figures.items()},
            "located": {n: {"best": loc["best"], "explained": locate.summary(loc)}
                        for n, loc in self.located.items()},
            "not_candidates": NOT_CANDIDATES,
            "model_written": None,
            "settings": {"bandwidth_hz": self.options.bandwidth,
                         "horizon_cycles": self.options.horizon,
                         "iterate": self.options.iterate, "alpha": self.options.alpha,
                         "min_reduction": self.options.min_reduction,
                         "min_torque_mnm": self.options.min_torque * 1e3,
                         "folds": self.options.folds, "model": self.measurement.model.source,
                         "log": self.measurement.source,
                         "duration_s": self.measurement.n * self.measurement.ts},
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
            "torque_rms_mnm": rms("torque_rms_mnm"),
            "fit_percent": mean("prediction_increment_fit_percent"),
            "simulation_fit_percent": mean("simulation_fit_percent"),
            "simulation_rms_counts": rms("simulation_rms_counts")}


def _round(meas: Measurement, sigs: dict[str, Signals], model: Machine, opts: Options,
           progress: Progress) -> Round:
    contexts, figures, cands = {}, {}, []
    for name, sig in sigs.items():
        axis = model.axis(name)
        ctx = context(name, axis, sig)
        contexts[name] = ctx
        cpr = axis.encoder_counts / (2 * math.pi)
        figures[name] = cmp.compare(axis, sig, ctx.base, meas.axes[name].applied, cpr,
                                    opts.horizon)
        progress.step(f"compare {name}")
        cands += candidates(ctx)
    def one(c):
        return explain.evaluate(c, n_tried=len(cands), alpha=opts.alpha,
                                min_reduction=opts.min_reduction, min_torque=opts.min_torque,
                                folds=opts.folds)

    findings = []
    with ThreadPoolExecutor(max_workers=min(len(sigs), 4) or 1) as pool:  # kernels drop the GIL
        for c, f in zip(cands, pool.map(one, cands), strict=True):
            progress.step(f"explain {c.effect} ({c.ctx.name})")
            if f is not None:
                findings.append(f)
    best: dict[tuple[str, str], explain.Finding] = {}
    for f in findings:
        k = (f.effect, f.axis)
        if k not in best or f.delta_bic < best[k].delta_bic:
            best[k] = f
    return Round(model, contexts, figures, explain.order(list(best.values())))


def with_finding(model: Machine, f: explain.Finding) -> Machine:
    """The model with a finding's effect added on its axis."""
    axes = dict(model.axes)
    axes[f.axis] = f.candidate.apply(model.axis(f.axis), f.theta)
    return replace(model, axes=axes, source=f"{model.source} + {f.effect} ({f.axis})", text="")


def unexplained(rnd: Round, baseline: dict, opts: Options) -> dict:
    """What the last model leaves: size, where it lives, its spectrum, per axis."""
    per_axis = {}
    structured = False
    for name, ctx in rnd.contexts.items():
        sig = ctx.sig
        r = ctx.r
        loc = locate.locate(sig, r, ctx.screw, ctx.idx, ctx.orders)
        m = sig.mask
        f, p = sps.welch(r[m], fs=1.0 / sig.ts, nperseg=min(4096, int(m.sum())))
        p[0] = 0.0
        top = np.argsort(p)[::-1][:5]
        angle = loc["conditionings"].get("motor_angle", {}).get("profile", {})
        rms = ctx.base.rms(m)
        best = loc["conditionings"][loc["best"]]
        big = rms > 2 * opts.min_torque or (rms > opts.min_torque and best["adjusted"] > 0.2)
        structured |= big
        per_axis[name] = {"torque_rms_mnm": rms * 1e3, "where": loc["best"],
                          "where_explained": best["explained"],
                          "explained": locate.summary(loc),
                          "spectrum_peaks_hz": [float(f[i]) for i in top],
                          "angle_orders": angle.get("orders", []),
                          "structured": bool(big)}
    tot = _errors(rnd.figures)
    frac = tot["torque_rms_mnm"] / baseline["torque_rms_mnm"] if baseline["torque_rms_mnm"] else 0
    return {"torque_rms_mnm": tot["torque_rms_mnm"], "fraction_of_baseline_rms": frac,
            "structured": bool(structured), "axes": per_axis,
            "note": ("residual structure that no candidate explains: see where it lives and "
                     "its spectrum" if structured else "what is left is at the method's "
                     "resolution")}


def diagnose(meas: Measurement, opts: Options | None = None) -> Diagnosis:
    opts = opts or Options()
    t0 = time.monotonic()
    n_axes = len(meas.axes)
    per_round = n_axes * 12
    progress = Progress(n_axes + per_round * (opts.iterate + 1), opts.progress)
    sigs = {}
    for name, a in meas.axes.items():
        sigs[name] = signals(meas.radians(name), a.applied, meas.ts, opts.bandwidth)
        progress.step(f"signals {name}")
    rounds = [_round(meas, sigs, meas.model, opts, progress)]
    located = {n: locate.locate(c.sig, c.r, c.screw, c.idx, c.orders)
               for n, c in rounds[0].contexts.items()}
    added: list[explain.Finding] = []
    for _ in range(max(opts.iterate, 1)):
        cur = rounds[-1]
        claimed = [f for f in cur.findings if f.significant]
        if not claimed:
            break
        # the waterfall adds the finding that removes the most squared error, all axes
        top = max(claimed, key=lambda f: f.reduction * f.rms_before ** 2)
        added.append(top)
        rounds.append(_round(meas, sigs, with_finding(cur.model, top), opts, progress))
    progress.close()
    final = rounds[-1]
    d = Diagnosis(meas, sigs, rounds, added, final,
                  unexplained(final, _errors(rounds[0].figures), opts), located, opts)
    d.seconds = time.monotonic() - t0
    return d
