"""Simulated seconds per wall second of the full two-axis offline loop (PTC + DOB + plant).

Run: ``.venv/bin/python bench/simulate.py [--duration S] [--repeat N]``.  Times the
closed loop alone (numba kernels compiled and the observer designed beforehand) and,
separately, the one-off observer design; prints the real-time ratio for each setting.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from servohil import simulation
from servohil.controller import references
from servohil.controller.law import Settings
from servohil.plant import machine


def measure(settings: Settings, duration: float, repeat: int, nsub: int) -> dict:
    plant, model = machine.load("plant"), machine.load("model")
    ref = references.get("paper1")
    cases = {"x": settings, "y": settings}
    simulation.simulate(plant, model, ref, cases, 0.05, nsub)  # compile, design
    walls = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        simulation.simulate(plant, model, ref, cases, duration, nsub)
        walls.append(time.perf_counter() - t0)
    best = min(walls)
    return {"duration_s": duration, "best_wall_s": best, "median_wall_s": float(np.median(walls)),
            "realtime_ratio_best": duration / best,
            "realtime_ratio_median": duration / float(np.median(walls))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--substeps", type=int, default=simulation.SUBSTEPS)
    args = ap.parse_args()
    model = machine.load("model")
    from servohil.controller import dob

    t0 = time.perf_counter()
    dob._DESIGNS.clear()
    dob.design(model.axis("x"), "asym", 1e-3, discretisation="exact")
    design_s = time.perf_counter() - t0
    out = {"observer_design_s": design_s, "substeps": args.substeps, "cases": {}}
    for name, s in {
        "asym, delay 1, shaped quantisation (simulate's default)": Settings(),
        "asym, delay 0, continuous torque (the seed)": Settings(delay=0, quantize="none"),
        "none (PTC alone)": Settings(dob="none"),
    }.items():
        r = measure(s, args.duration, args.repeat, args.substeps)
        out["cases"][name] = r
        print(f"{name}: {r['realtime_ratio_best']:.0f}x real time best, "
              f"{r['realtime_ratio_median']:.0f}x median ({args.duration:g} s simulated, "
              f"both axes, {args.substeps} plant sub-steps/ms)")
    print(f"observer design (Riccati table + exact discretisation, one axis): {design_s:.2f} s")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
