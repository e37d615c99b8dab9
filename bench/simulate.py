"""Simulated seconds per wall second of the full two-axis offline loop (PTC + DOB + plant).

Run: ``.venv/bin/python bench/simulate.py [--duration S] [--repeat N] [--markdown]``.
Times `simulation.simulate` in this process (numba kernels loaded and the axes' design
made beforehand, BLAS and OpenMP pools of one thread as the command line has them), best
and median of ``--repeat``, with the axes on two threads (as `servohil simulate` runs
them) and on one (as a sweep's worker does); the default case's parts apart (planning
both axes, their loops on two threads and as one pair on one thread, the contour error),
each its best of ``--repeat``; and, apart, one axis' design made afresh (design cache
off): the 801-point observer gain table, its exact discretisation and the LQ gain.
Target: ≥ 500× real time for two axes with 10 plant sub-steps per cycle.
"""

from __future__ import annotations

import argparse
import statistics
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace

from servohil import threadlimit

threadlimit.limit_environment()  # the thread pools `servohil simulate` has, before numpy loads

import benchdoc  # noqa: E402
import numpy as np  # noqa: E402

from servohil import simulation  # noqa: E402
from servohil.controller import design_cache, law, references  # noqa: E402
from servohil.controller.law import Settings  # noqa: E402
from servohil.plant import machine  # noqa: E402

CASES = {
    "asym, delay 1, shaped quantisation (simulate's default)": Settings(),
    "asym, delay 0, continuous torque (the seed)": Settings(delay=0, quantize="none"),
    "none (PTC alone)": Settings(dob="none"),
}


def measure(settings: Settings, duration: float, repeat: int, nsub: int, threads: int) -> dict:
    plant, model = machine.load("plant"), machine.load("model")
    ref = references.get("paper1")
    cases = {"x": settings, "y": settings}
    simulation.simulate(plant, model, ref, cases, 0.05, nsub, threads)  # compile, design
    walls = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        simulation.simulate(plant, model, ref, cases, duration, nsub, threads)
        walls.append(time.perf_counter() - t0)
    best, median = min(walls), statistics.median(walls)
    return {"duration_s": duration, "threads": threads, "best_wall_s": best,
            "median_wall_s": median, "realtime_ratio_best": duration / best,
            "realtime_ratio_median": duration / median}


def phases(duration: float, repeat: int, nsub: int) -> dict:
    """Best wall time [s] of each part of simulate's default case: planning both axes, their
    loops on two threads and as one pair on one thread, and the contour error."""
    plant, model = machine.load("plant"), machine.load("model")
    ref, s = references.get("paper1"), Settings()
    t = np.arange(round(duration / law.TS)) * law.TS
    screw = {a: plant.axis(a).screw_constant for a in "xy"}

    def plan() -> list:
        return [simulation.prepare_axis(plant.axis(a), model.axis(a), s, t, ref.at, c, nsub)
                for c, a in enumerate("xy")]

    def timed(f, *args) -> float:
        t0 = time.perf_counter()
        f(*args)
        return time.perf_counter() - t0

    def on_two_threads(pool, jobs) -> None:
        for f in [pool.submit(j.run) for j in jobs]:
            f.result()

    simulation.simulate(plant, model, ref, {"x": s, "y": s}, 0.05, nsub)  # compile, design
    out: dict = {"plan_s": [], "loops_2_threads_s": [], "loops_pair_s": [], "contour_s": []}
    with ThreadPoolExecutor(max_workers=2) as pool:
        for _ in range(repeat):
            out["plan_s"].append(timed(plan))
            out["loops_2_threads_s"].append(timed(on_two_threads, pool, plan()))
            jobs = plan()
            t0 = time.perf_counter()
            axes = dict(zip("xy", simulation.run_pair(*jobs), strict=True))
            out["loops_pair_s"].append(time.perf_counter() - t0)
            out["contour_s"].append(timed(simulation.Run.of, axes, screw))
    return {k: min(v) for k, v in out.items()}


def design_time(repeat: int) -> float:
    """Best wall time of one axis' design made afresh (each a slightly different model,
    so that no cache of any kind answers)."""
    axis = machine.load("model").axis("x")
    was = design_cache.set_enabled(False)
    try:
        walls = []
        for i in range(repeat + 1):
            a = replace(axis, friction=replace(axis.friction, fc_neg=axis.friction.fc_neg
                                               + 1e-9 * (i + 1)))
            t0 = time.perf_counter()
            law.design(a, Settings())
            walls.append(time.perf_counter() - t0)
    finally:
        design_cache.set_enabled(was)
    return min(walls[1:])  # the first loads the design's numba kernels


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--substeps", type=int, default=simulation.SUBSTEPS)
    benchdoc.add_arguments(ap)
    args = ap.parse_args()
    out: dict = {"substeps": args.substeps, "cases": {}}
    rows = []
    for name, s in CASES.items():
        for threads in (2, 1):
            r = measure(s, args.duration, args.repeat, args.substeps, threads)
            out["cases"][f"{name}, {threads} thread(s)"] = r
            rows.append([name, threads, f"{r['realtime_ratio_best']:.0f}×",
                         f"{r['realtime_ratio_median']:.0f}×"])
    out["phases"] = ph = phases(args.duration, args.repeat, args.substeps)
    out["axis_design_s"] = design_time(3)
    sec = benchdoc.Section(
        "Offline loop: simulated time per wall time",
        f"`simulation.simulate`, both axes, paper1, {args.duration:g} s simulated, "
        f"{args.substeps} plant sub-steps per 1 ms cycle, best and median of {args.repeat}.")
    sec.table(["controller", "threads", "real time × (best)", "(median)"], rows)
    sec.line(f"the default case's parts, best of {args.repeat}: planning both axes "
             f"{ph['plan_s'] * 1e3:.1f} ms, their loops {ph['loops_2_threads_s'] * 1e3:.1f} ms "
             f"on two threads ({ph['loops_pair_s'] * 1e3:.1f} ms as one pair on one thread), "
             f"the contour error {ph['contour_s'] * 1e3:.1f} ms")
    sec.line(f"one axis' design afresh (801-point observer gain table by doubling, its exact "
             f"discretisation, the LQ gain): {out['axis_design_s'] * 1e3:.0f} ms")
    sec.emit(args, out)


if __name__ == "__main__":
    main()
