"""`servohil sweep SPEC.toml`: a grid or Monte-Carlo of offline runs, on all cores or a cluster.

Writes ``runs.csv`` (one row per run: its values, seed, errors, or why it failed),
``runs.parquet`` when pyarrow is installed, ``summary.png`` (each error's spread per
controller) and ``summary.json`` into ``--out``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from servohil.argtypes import positive_int
from servohil.commands.options import add_cache_option
from servohil.errors import ServohilError

if TYPE_CHECKING:
    from servohil.sweep.spec import Spec


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("spec", help="the sweep's specification (TOML; see examples/sweep.toml)")
    p.add_argument("--out", default=None,
                   help="output directory (default: sweep-<name> from the spec)")
    p.add_argument("--workers", type=positive_int, default=None,
                   help="local worker processes (default: one per core)")
    p.add_argument("--scheduler", default=None, metavar="tcp://HOST:8786",
                   help="run on this Dask distributed scheduler instead of locally")
    p.add_argument("--dry-run", action="store_true",
                   help="list the runs (values and seeds) and run none")
    add_cache_option(p)
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")


def _machine_doc(name: str) -> dict:
    from servohil.plant import machine

    return tomllib.loads(machine.load(name).text)


def from_text(text: str, source: str = "<spec>") -> Spec:
    """A specification from TOML text, its plant and model files read."""
    from servohil.sweep import spec as specmod

    return specmod.parse(text, source, _machine_doc)


def load(path: str) -> Spec:
    """The specification in the file ``path``, its plant and model files read."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ServohilError(f"{path}: cannot read the sweep specification: {exc}") from None
    return from_text(text, path)


def sweep(spec: Spec, *, workers: int | None = None, scheduler: str | None = None,
          cache: bool = True,
          progress: Callable[[int, int], None] | None = None) -> list[dict]:
    """Every run of ``spec``: one row each, in run order, whatever ran where."""
    from servohil.sweep import engine, offline

    runs = spec.runs()
    tasks = offline.tasks(spec, runs)
    outcomes = engine.run_all(offline.run, tasks, workers=workers, scheduler=scheduler,
                              cache=cache, progress=progress)
    rows = []
    for task, outcome in zip(tasks, outcomes, strict=True):
        row = {"run": task.index, "seed": task.seed,
               "controller": offline.controller_label(task.values, task.settings),
               **task.values, **dict.fromkeys(offline.METRICS, float("nan"))}
        row.update(outcome.value or {})
        row["error"] = outcome.error or ""
        rows.append(row)
    return rows


def main(args: argparse.Namespace) -> int:
    from servohil.sweep import offline, table

    spec = load(args.spec)
    if args.dry_run:
        for run in spec.runs():
            print(json.dumps({"run": run.index, "seed": run.seed, **run.values}))
        return 0
    out = Path(args.out or f"sweep-{spec.name}")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ServohilError(f"{out}: cannot create the output directory: {exc}") from None
    t0 = time.monotonic()

    def progress(done: int, total: int) -> None:
        if not args.json and sys.stderr.isatty():
            print(f"\rsweep {spec.name}: {done}/{total} runs", end="", file=sys.stderr)

    rows = sweep(spec, workers=args.workers, scheduler=args.scheduler,
                 cache=not args.no_cache, progress=progress)
    wall = time.monotonic() - t0
    names = table.columns(spec.varied, offline.METRICS)
    files = {"csv": str(out / "runs.csv"), "plot": str(out / "summary.png")}
    table.write_csv(out / "runs.csv", names, rows)
    if table.write_parquet(out / "runs.parquet", names, rows):
        files["parquet"] = str(out / "runs.parquet")
    table.plot(out / "summary.png", rows, f"sweep {spec.name}: {len(rows)} runs")
    summary = {"name": spec.name, "spec": args.spec, "wall_s": wall, "files": files,
               "where": args.scheduler or "local", **table.summary(rows)}
    (out / "summary.json").write_text(json.dumps(summary, indent=1, sort_keys=True) + "\n")
    if args.json:
        print(json.dumps(summary, sort_keys=True))
        return 0
    if sys.stderr.isatty():
        print(file=sys.stderr)
    print(f"sweep {spec.name}: {summary['runs']} runs, {summary['failed']} failed, "
          f"{wall:.1f} s ({summary['where']})")
    for label, c in summary["by_controller"].items():
        parts = [f"{m} median {c[m]['median']:.3g} p90 {c[m]['p90']:.3g}"
                 for m, _t in table.SUMMARY_METRICS if m in c]
        failed = f", {c['failed']} failed" if c["failed"] else ""
        print(f"  {label} ({c['runs']} runs{failed}): " + "; ".join(parts))
    print(f"  written: {', '.join(files.values())}")
    return 0
