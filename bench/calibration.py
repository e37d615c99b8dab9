"""The calibration of `diagnose`'s 95 % intervals over seeded hidden-effect runs.

Run: ``.venv/bin/python bench/calibration.py [--runs N] [--out FILE.png] [--markdown]``.
Each run plants one catalogue effect of random size on a random axis
(`tests/support/battery.py`, `draw`), diagnoses the offline loop's counts and commands,
and compares the claimed main parameter with the truth.  Prints the coverage (truth
inside the 95 % interval) per effect and overall, and writes a figure: the standardised
errors (value − truth)/σ against the standard normal, and each run's interval relative
to the truth.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import benchdoc
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))

from support import battery


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=40)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent.parent / "logs"
                                         / "diagnose_calibration.png"),
                    help="the figure (PNG; default logs/diagnose_calibration.png)")
    benchdoc.add_arguments(ap)
    args = ap.parse_args()
    t0 = time.perf_counter()
    runs = [battery.calibration_run(battery.draw(s))
            for s in range(args.first_seed, args.first_seed + args.runs)]
    claimed = [r for r in runs if r["claimed"]]
    covered = [r for r in claimed if r["covered"]]
    _figure(claimed, args.out)
    summary = {"runs": len(runs), "claimed": len(claimed), "covered": len(covered),
               "coverage": len(covered) / max(len(claimed), 1),
               "figure": os.path.abspath(args.out),
               "seconds": round(time.perf_counter() - t0, 1)}
    sec = benchdoc.Section(
        "diagnose: calibration of the 95 % intervals",
        f"{len(runs)} seeded runs (seeds {args.first_seed}-{args.first_seed + len(runs) - 1}), "
        "the catalogue's effects by turns at random sizes on a random axis "
        "(`tests/support/battery.py`, `draw`), 6 s each on a reference that can identify "
        "them; figure: `bench/calibration.py --out FILE`.")
    per: dict[str, list[int]] = {}
    for r in claimed:
        c = per.setdefault(r["effect"], [0, 0])
        c[0] += r["covered"]
        c[1] += 1
    sec.table(["effect", "claimed", "interval holds the truth"],
              [[k, b, a] for k, (a, b) in sorted(per.items())])
    sec.line(f"claimed {len(claimed)} of {len(runs)} runs; the 95 % interval holds the truth "
             f"in {len(covered)} of {len(claimed)} ({summary['coverage']:.0%})")
    sec.table(["seed", "effect", "axis", "reference", "truth", "value", "1σ",
               "95 % interval", "holds"],
              [[r["seed"], r["effect"], r["axis"], r["reference"], f"{r['truth']:.5g}",
                _g(r["value"]), _g(r["sigma"], 2),
                "" if r["interval"] is None else
                f"[{r['interval'][0]:.5g}, {r['interval'][1]:.5g}]",
                "yes" if r["covered"] else ("no" if r["claimed"] else "not claimed")]
               for r in runs])
    sec.emit(args, {"summary": summary, "runs": runs})


def _g(x, digits: int = 5) -> str:
    return "" if x is None else f"{x:.{digits}g}"


def _figure(claimed: list[dict], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    z = np.array([(r["value"] - r["truth"]) / r["sigma"] for r in claimed if r["sigma"]])
    fig, axs = plt.subplots(1, 2, figsize=(12, 4.5))
    ax = axs[0]
    ax.hist(z, bins=np.linspace(-4, 4, 33), density=True, alpha=0.6,
            label=f"{z.size} claims")
    x = np.linspace(-4, 4, 200)
    ax.plot(x, np.exp(-x**2 / 2) / np.sqrt(2 * np.pi), "k", lw=1, label="standard normal")
    ax.axvspan(-1.96, 1.96, color="g", alpha=0.08, label="±1.96")
    ax.set_xlabel("(fitted − truth) / σ")
    ax.set_ylabel("density")
    ax.set_title("standardised errors of the claimed main parameter")
    ax.legend()
    ax = axs[1]
    for i, r in enumerate(claimed):
        lo, hi = r["interval"]
        scale = abs(r["truth"]) or 1.0
        color = "tab:green" if r["covered"] else "tab:red"
        ax.plot([(lo - r["truth"]) / scale * 100, (hi - r["truth"]) / scale * 100], [i, i],
                color=color, lw=2)
        ax.plot((r["value"] - r["truth"]) / scale * 100, i, "k.", ms=4)
    ax.axvline(0, color="k", lw=0.8)
    ax.set_yticks(range(len(claimed)), [f"{r['effect']} {r['axis']}" for r in claimed],
                  fontsize=7)
    ax.set_xlabel("95 % interval and value, relative to the truth [%]")
    ax.set_title("each run's interval (red: misses the truth)")
    ax.grid(alpha=0.3, axis="x")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
