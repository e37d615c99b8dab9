"""The hidden-effect battery of `diagnose`, as a table (markdown) for the closing note.

Run: ``.venv/bin/python bench/battery.py [--case SUBSTRING] [--json]``.  Each row: the
case (truth, reference), what was claimed, the main parameter's error against the
truth, whether its 95 % interval covers the truth, the k-step prediction error
[counts RMS] per axis of the model as given → the written model, and whether the case
passed the battery's test (`tests/support/battery.py`).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import benchdoc

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))

from support import battery


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", default="", help="only the cases whose name contains this")
    benchdoc.add_arguments(ap)
    args = ap.parse_args()
    rows, data = [], []
    t0 = time.perf_counter()
    for case in battery.CASES:
        if args.case not in case.name:
            continue
        res = battery.run(case)
        row = battery.verdict(res)
        row["confounded"] = [c["message"] for c in res.diagnosis.confounded]
        data.append(row)
        rows.append(_row(row))
        if not args.markdown:
            print(" | ".join(rows[-1]), flush=True)
    ok = sum(r["ok"] for r in data)
    false = sum(len(r["false"]) for r in data)
    sec = benchdoc.Section(
        "diagnose: the hidden-effect battery",
        "Each case: the offline loop (a lockstep run bit for bit, where the plant is at rest "
        "until the first cycle) of the shipped model with "
        "one hidden effect (or the shipped asymmetric truth against `model_sym`, or the "
        "model itself), diagnosed from counts and commands; the claims, the main "
        "parameter's error against the truth, whether its 95 % interval holds the truth, "
        "and the 10-step prediction error [counts RMS] per axis of the model as given → "
        "the model written.")
    sec.table(["case", "reference", "claims", "parameter error", "interval holds truth",
               "k-step prediction, model → written", "pass"], rows)
    sec.line(f"{ok} of {len(data)} cases pass; {false} false claims; "
             f"{time.perf_counter() - t0:.0f} s")
    sec.emit(args, data)


def _row(row: dict) -> list[str]:
    err = "" if row["error"] is None else f"{row['error']:+.2%}"
    cov = "" if row["covered"] is None else ("yes" if row["covered"] else "no")
    pred = "; ".join(f"{n} {a[0]:.2f} → {b[0]:.2f}" for n, (a, b) in row["prediction"].items())
    claims = ", ".join(row["claims"]) or "none"
    if row["confounded"]:
        claims += " — " + "; ".join(row["confounded"])
    return [row["case"], row["reference"], claims, err, cov, pred,
            "yes" if row["ok"] else "NO"]


if __name__ == "__main__":
    main()
