"""`servohil diagnose LOG --model FILE`: arguments, text output, --json, --write-model, --report.

``servohil diagnose DIRECTORY`` diagnoses every run directory under it (each holding a
controller log) through the sweep engine (`servohil.sweep.logs`: the local cores, or a
Dask cluster with ``--scheduler``) and says which effects were claimed in how many logs.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from servohil.commands import progress
from servohil.errors import ServohilError

if TYPE_CHECKING:
    from servohil.analysis.diagnose import Options
    from servohil.plant.machine import Machine
    from servohil.sweep.engine import Outcome


def _bounded(kind: Callable[[str], float], lo: float, hi: float,
             what: str) -> Callable[[str], float]:
    """An argparse type: a number of ``kind`` with lo < v < hi (``what`` says the range)."""
    def parse(text: str) -> float:
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if not lo < v < hi:
            raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}")
        return v
    return parse


_fraction = _bounded(float, 0.0, 1.0, "between 0 and 1")
_count = _bounded(int, 0, 10**9, ">= 1")
_hz = _bounded(float, 0.99, 200.01, "1..200 Hz")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("log", help="a run directory or the controller's .mcap; or a directory "
                   "of run directories: each diagnosed, and the effects claimed counted")
    p.add_argument("--model", default=None, help="the model (TOML or shipped name; default: "
                   "the model recorded in the log)")
    p.add_argument("--horizon", type=_count, default=10, help="k-step prediction horizon [cycles]")
    p.add_argument("--iterate", type=_count, default=None,
                   help="at most N rounds of claims (forward selection: each round claims "
                        "the best effect per axis that passes every test; default 6)")
    p.add_argument("--write-model", metavar="OUT", help="write the model with the claims added "
                   "(not those of an axis whose prediction they would make worse)")
    p.add_argument("--report", metavar="DIR", help="write PNG plots and index.html")
    p.add_argument("--rerun", action="store_true", help="stream the plots to a rerun viewer")
    p.add_argument("--rerun-save", metavar="FILE.rrd", help="save the rerun stream to a file")
    p.add_argument("--bandwidth", type=_hz, default=None,
                   help="zero-phase low-pass of the torque equation [Hz] (default 50)")
    p.add_argument("--min-reduction", type=_fraction, default=None,
                   help="held-out reduction a finding needs to be claimed (default 0.2)")
    p.add_argument("--alpha", type=_fraction, default=None,
                   help="significance level, Bonferroni over the candidates (default 0.01)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.add_argument("--workers", type=_count, default=None,
                   help="with a directory of runs: local worker processes (default: one per "
                        "core)")
    p.add_argument("--scheduler", default=None, metavar="tcp://HOST:8786",
                   help="with a directory of runs: diagnose them on this Dask scheduler")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def options(args: argparse.Namespace, long_log: bool) -> Options:
    from servohil.analysis.diagnose import Options

    o = Options(horizon=args.horizon, progress=long_log and not args.no_progress)
    if args.iterate is not None:
        o.iterate = args.iterate
    if args.bandwidth is not None:
        o.bandwidth = args.bandwidth
    if args.min_reduction is not None:
        o.min_reduction = args.min_reduction
    if args.alpha is not None:
        o.alpha = args.alpha
    return o


LONG_LOG_S = 60.0


def main(args: argparse.Namespace) -> int:
    from servohil.analysis.diagnose import diagnose
    from servohil.analysis.logs import measurement_from_log
    from servohil.plant import machine

    model = machine.load(args.model) if args.model else None
    if _is_directory_of_runs(args.log):
        return _directory(args, model)
    if args.workers or args.scheduler:
        raise ServohilError("--workers and --scheduler are for a directory of run "
                            f"directories; {args.log} is one log")
    with progress.phase(f"reading {args.log}"):
        meas = measurement_from_log(args.log, model)
    # the analysis' own bar only where the terminal shows no phase line of ours
    long_log = meas.n * meas.ts >= LONG_LOG_S and not progress.shown()
    with progress.phase("diagnosing: compare, locate, explain"
                        + (f", {args.iterate} rounds" if (args.iterate or 1) > 1 else "")):
        d = diagnose(meas, options(args, long_log))
    out = d.to_json()
    if args.write_model:
        from servohil.analysis.model_writer import write_text

        path = Path(args.write_model)
        toml = write_text(meas.model, d.model, [f.to_json() for f in d.added], meas.source)
        try:
            path.write_text(toml, encoding="utf-8")
        except OSError as exc:
            raise ServohilError(f"{path}: cannot write the model: {exc.strerror}") from None
        out["model_written"] = str(path)
    if args.report:
        from servohil.analysis import report

        with progress.phase(f"writing the report to {args.report}"):
            out["report"] = report.write(d, args.report)
    if args.rerun or args.rerun_save:
        from servohil.analysis import rerun_view

        rerun_view.stream(d, spawn=args.rerun, save=args.rerun_save)
    if args.json:
        print(json.dumps(finite(out), sort_keys=True))
    else:
        print(text(out))
    return 0


def _is_directory_of_runs(path: str) -> bool:
    """A directory that is not itself a run directory (it holds no .mcap of its own)."""
    p = Path(path)
    return p.is_dir() and not any(f.suffix == ".mcap" for f in p.iterdir())


def _directory(args: argparse.Namespace, model: Machine | None) -> int:
    """Every run directory under ``args.log`` diagnosed; the effects claimed counted."""
    import time

    from servohil.sweep import logs

    for flag, given in (("--write-model", args.write_model), ("--report", args.report),
                        ("--rerun", args.rerun), ("--rerun-save", args.rerun_save)):
        if given:
            raise ServohilError(f"{flag} is for one log; {args.log} is a directory of runs "
                                "(give one of them)")
    paths = logs.run_logs(args.log)
    if not paths:
        raise ServohilError(f"{args.log}: no run directories (holding a controller.mcap) "
                            "under it")
    o = options(args, False)
    fields = {k: getattr(o, k) for k in ("horizon", "iterate", "bandwidth", "min_reduction",
                                         "alpha")}
    t0 = time.monotonic()
    with progress.ticker(len(paths), "logs diagnosed") as tick:
        seen = [0]

        def advance(done: int, _total: int) -> None:
            tick(done - seen[0])
            seen[0] = done

        outcomes = logs.diagnose_all(paths, model.text if model else None, fields,
                                     workers=args.workers, scheduler=args.scheduler,
                                     progress=advance)
    out = logs.claimed_counts(outcomes)
    out["failed"] = {str(paths[i]): e for i, e in out["failed"].items()}
    out.update(directory=str(args.log), seconds=time.monotonic() - t0,
               where=args.scheduler or "local",
               model=model.source if model else "the model each log recorded",
               per_log=[_log_summary(str(p), o) for p, o in zip(paths, outcomes, strict=True)])
    if args.json:
        print(json.dumps(finite(out), sort_keys=True))
    else:
        print(directory_text(out))
    return 0


def _log_summary(path: str, outcome: Outcome) -> dict:
    """One log of a directory: its claims (with their values and intervals), what it could
    not separate or observe, and what is left; or why it could not be diagnosed."""
    if outcome.error is not None:
        return {"log": path, "error": outcome.error}
    d = outcome.value
    return {"log": path, "error": None, "claims": d["claims"],
            "findings": [f for f in d["findings"] if f["significant"]],
            "confounded": [c["message"] for c in d["confounded"]],
            "unobservable": [f"{u['effect']} ({u['axis']})" for u in d["unobservable"]],
            "baseline": d["baseline"], "waterfall": d["waterfall"],
            "unexplained": {"torque_rms_mnm": d["unexplained"]["torque_rms_mnm"],
                            "structured": d["unexplained"]["structured"]},
            "not_written": d["not_written"], "duration_s": d["settings"]["duration_s"]}


def directory_text(out: dict) -> str:
    """The text output of a directory of runs: how often each effect was claimed, then a
    line per log."""
    n, ok = out["logs"], out["diagnosed"]
    lines = [f"diagnose {out['directory']}: {n} logs, {ok} diagnosed, {n - ok} failed, "
             f"{out['seconds']:.1f} s ({out['where']}; model: {out['model']})"]
    if out["claimed"]:
        lines.append(f"effects claimed (in how many of the {ok} logs diagnosed):")
        lines += [f"  {c['effect']} ({c['axis']}): {c['logs']}" for c in out["claimed"]]
    else:
        lines.append(f"no effect claimed in any of the {ok} logs diagnosed")
    from servohil.analysis.report import claim_summary

    lines.append("per log:")
    for r in out["per_log"]:
        if r["error"] is not None:
            lines.append(f"  {r['log']}: not diagnosed: {r['error']}")
            continue
        claims = "; ".join(claim_summary(f) for f in r["findings"]) or "nothing claimed"
        extra = "".join(f"; cannot separate: {c.split(';')[0]}" for c in r["confounded"])
        lines.append(f"  {r['log']}: {claims}{extra}")
    return "\n".join(lines)


def information_lines(info: dict) -> list[str]:
    """The condition of the candidates' joint information, per axis, as text."""
    lines = []
    for name, a in info.items():
        cond = a.get("condition", math.inf)
        pair = a.get("least_separable", {})
        cols = pair.get("columns", [])
        lines.append(f"  {name}: condition {cond:.3g} over {len(a.get('columns', []))} "
                     "regressors" + (f"; least separable: {cols[0]} and {cols[1]} "
                                     f"(correlation {pair['correlation']:+.2f})"
                                     if len(cols) == 2 else ""))
        small = a.get("smallest_claimable", {})
        units = a.get("units", {})
        if small:
            lines.append("     smallest claimable change: " + ", ".join(
                _smallest(p, v, units.get(p, ""))
                for p, v in small.items() if v is not None and math.isfinite(v)))
    return lines


_READ = {"N m": ("mN·m", 1e3), "s": ("ms", 1e3)}  # the units a reader of torques and delays uses


def _smallest(name: str, v: float, unit: str) -> str:
    """``fs_neg 0.0636 N``; a knot's scale as ``scale at -0.51 mm``, a torque in mN·m."""
    if name.startswith("scale@") and name.endswith("mm"):
        with contextlib.suppress(ValueError):
            name = f"scale at {float(name[6:-2]):.2f} mm"
    shown, factor = _READ.get(unit, (unit, 1.0))
    return f"{name} {v * factor:.3g}{' ' + shown if shown else ''}"


def finite(x):
    """JSON has no NaN/inf: they become null."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: finite(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [finite(v) for v in x]
    return x


MAX_NOT_CLAIMED = 6  # candidates listed beside the claims in the text output


def through_model(log: str, model: str, horizon: int) -> dict:
    """`replay --through-model`: the compare figures of `diagnose` for this log and model."""
    from servohil.analysis.diagnose import Options, compare_figures
    from servohil.analysis.logs import measurement_from_log
    from servohil.plant import machine

    meas = measurement_from_log(log, machine.load(model))
    figures, floors = compare_figures(meas, Options(horizon=horizon))
    return {"file": meas.source, "model": meas.model.source, "axes": figures,
            "floor_mnm": floors}


def compare_lines(axes: dict[str, dict], floors: dict[str, float]) -> list[str]:
    """The model driven by the recorded torque, per axis (`diagnose`, `replay
    --through-model`: one text for the same figures)."""
    lines = ["compare (model driven by the recorded torque):"]
    for n, a in axes.items():
        lines.append(f"  {n}: torque residual {a['torque_rms_mnm']:.4f} mN·m RMS (floor "
                     f"{floors[n]:.4f}); {a['prediction_horizon_cycles']}-step "
                     f"prediction {a['prediction_rms_counts']:.2f} counts RMS, fit "
                     f"{a['prediction_increment_fit_percent']:.1f} % of its increments; "
                     f"{a['window_s']:.2g} s simulations {a['window_simulation_rms_counts']:.1f}"
                     " counts RMS")
        r = a["resid"]
        lines.append(f"     residual whiteness: {r['outside_bound_autocorrelation']} of 25 lags "
                     f"outside ±{r['bound']:.3f}; residual-input: "
                     f"{r['outside_bound_cross_nonneg_lags']} lags >= 0 and "
                     f"{r['outside_bound_cross_neg_lags']} lags < 0 outside")
    lines.append(f"  warning: {next(iter(axes.values()))['resid']['warning']}")
    return lines


def text(out: dict) -> str:
    from servohil.analysis.report import main_label, main_value

    s = out["settings"]
    cut = (f" (analysed on {len(s['segments_s'])} segments, {s['analysed_s']:.0f} s)"
           if s.get("segments_s") else "")
    lines = [f"diagnose {s['log']} against {s['model']}: {s['duration_s']:.1f} s{cut}, "
             f"{len(out['axes'])} axes, {out['seconds']:.1f} s of analysis"]
    lines += compare_lines(out["axes"], out["floor_mnm"])
    lines.append("locate (fraction of the residual each conditioning explains):")
    for n, loc in out["located"].items():
        parts = ", ".join(f"{k} {v:.0%}" for k, v in loc["explained"].items())
        lines.append(f"  {n}: best {loc['best']}: {parts}")
    lines.append("explain (claims first, each with its 95 % interval from the joint fit):")
    shown = 0
    for f in out["findings"]:
        if not f["claimed"]:
            shown += 1
            if shown > MAX_NOT_CLAIMED:
                continue
        mark = "CLAIMED" if f["claimed"] else "-"
        val, iv = main_value(f)  # in the units a reader uses (mN·m, mm, ms)
        lines.append(f"  {mark:<7} {f['axis']}: {f['effect']:<21} {main_label(f)} = {val}"
                     f"{', 95 % ' + iv if iv else ''}  held-out reduction "
                     f"{f['reduction']:6.1%}{'  (' + f['note'] + ')' if f['note'] else ''}")
    if shown > MAX_NOT_CLAIMED:
        lines.append(f"  ... {shown - MAX_NOT_CLAIMED} more candidates not claimed (--json)")
    for c in out["confounded"]:
        lines.append(f"  cannot separate: {c['message']}; {c['excitation']}")
    for u in out["unobservable"]:
        lines.append(f"  {u['effect']} {u['axis']}: {u['message']}; {u['reveal']} would "
                     "reveal it")
    lines.append("waterfall (after each round of claims):")
    for w in out["waterfall"]:
        lines.append(f"  {w['added'] or 'model as given':<30} torque {w['torque_rms_mnm']:.4f} "
                     f"mN·m   prediction {w['prediction_rms_counts']:.2f} counts   simulations "
                     f"{w['window_simulation_rms_counts']:.1f} counts")
    if out.get("information"):
        lines.append("information (condition of the candidates' joint information):")
        lines += information_lines(out["information"])
    u = out["unexplained"]
    lines.append(f"unexplained: {u['torque_rms_mnm']:.4f} mN·m RMS ({u['note']})")
    for n, a in u["axes"].items():
        if a["structured"]:
            where = (f"lives in {a['where']} ({a['where_explained']:.0%})"
                     if a["where_explained"] >= 0.1 else "no conditioning holds it")
            lines.append(f"  {n}: {a['torque_rms_mnm']:.4f} mN·m RMS ({a['times_floor']:.0f}× "
                         f"the floor), {where}; spectrum peaks "
                         f"{', '.join(f'{f:.2f}' for f in a['spectrum_peaks_hz'][:3])} Hz")
    for w in out.get("not_written", []):
        lines.append(f"not written: {', '.join(w['claims'])}: {w['why']}")
    if out.get("model_written"):
        lines.append(f"model with the claims written to {out['model_written']}")
    if out.get("report"):
        lines.append(f"report written to {out['report']}")
    return "\n".join(lines)
