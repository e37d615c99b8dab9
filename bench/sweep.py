"""Wall time of a 200-run sweep with 1 and 2 local worker processes.

Run: ``.venv/bin/python bench/sweep.py [--runs N] [--duration S] [--markdown]``.  The
sweep is ``servohil sweep`` in-process (`commands.sweep.sweep`): DOB none/sym/asym on the
grid, the plant's fc_neg ± 20 % and fs_neg drawn, paper2, ``--duration`` seconds per run,
the design cache warm (filled by a first, unmeasured sweep).  Prints each wall time, the
runs per second and the speed-up of 2 workers over 1; the tables of the two must be the
same, and the bench says whether they are.
"""

from __future__ import annotations

import argparse
import math
import time

import benchdoc

from servohil.commands import sweep as command
from servohil.sweep import offline, table

SPEC = """
name = "bench"
seed = 1
samples = {samples}

[fixed]
reference = "paper2"
duration = {duration}

[grid]
dob = ["none", "sym", "asym"]

[random]
"plant.*.friction.fc_neg" = {{ relative = 0.05 }}
"plant.*.friction.fs_neg" = {{ uniform = [28.5, 30.0] }}
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=200)
    ap.add_argument("--duration", type=float, default=2.0, help="seconds simulated per run")
    benchdoc.add_arguments(ap)
    args = ap.parse_args()
    samples = math.ceil(args.runs / 3)
    spec = command.from_text(SPEC.format(samples=samples, duration=args.duration))
    n = len(spec.runs())
    command.sweep(command.from_text(SPEC.format(samples=1, duration=0.1)), workers=2)
    walls, tables = {}, {}
    for workers in (1, 2):
        t0 = time.perf_counter()
        rows = command.sweep(spec, workers=workers)
        walls[workers] = time.perf_counter() - t0
        names = table.columns(spec.varied, offline.METRICS)
        tables[workers] = [[table._cell(r.get(c)) for c in names] for r in rows]
    failed = sum(bool(r["error"]) for r in rows)
    out = {"runs": n, "duration_s": args.duration, "wall_s": walls, "failed": failed,
           "speedup": walls[1] / walls[2], "same_table": tables[1] == tables[2]}
    sec = benchdoc.Section(
        f"Sweep: {n} offline runs on 1 and 2 local workers",
        f"`servohil sweep` in-process: DOB none/sym/asym × {samples} draws of the plant's "
        f"fc_neg and fs_neg, paper2, {args.duration:g} s simulated per run, design cache warm.")
    sec.table(["workers", "wall s", "runs / s"],
              [[w, f"{s:.1f}", f"{n / s:.1f}"] for w, s in walls.items()])
    sec.line(f"2 workers: {out['speedup']:.2f}× the speed of 1; the two tables are "
             f"{'the same' if out['same_table'] else 'DIFFERENT'}; {failed} runs failed")
    sec.emit(args, out)


if __name__ == "__main__":
    main()
