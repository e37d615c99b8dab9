"""Time and peak memory of `diagnose` on a long two-axis log (issue 5: 10 min in <= 30 s).

Run: ``.venv/bin/python bench/diagnose.py [--duration S] [--iterate N]``.  The log is the
offline loop (counts and commands only, as `logs.measurement_from_log` gives them) of a plant
with a load torque on X and cogging on Y against the shipped model, on a ±3 rad sweep;
the kernels are compiled on a short run first.  Peak memory is the process' maximum
resident set (ru_maxrss) before and after.
"""

from __future__ import annotations

import argparse
import json
import resource
import time

import numpy as np

from servohil import simulation
from servohil.analysis.diagnose import Options, diagnose
from servohil.analysis.measurement import Measurement
from servohil.controller import references
from servohil.controller.law import Settings
from servohil.plant import machine

HIDDEN = ('\n[[axes.x.effects]]\ntype = "load_torque"\ntorque = 0.002\n'
          '\n[[axes.y.effects]]\ntype = "cogging"\namplitude = [0.001]\nharmonic = [6.0]\n'
          'phase = [0.5]\n')


def log_of(duration: float) -> Measurement:
    model = machine.load("model")
    plant = machine.parse(model.text + HIDDEN)
    t = np.arange(0, duration + 1, 0.01)
    ref = references.Table(name="sweep", t=t, xy=np.column_stack(
        [3 * np.sin(2 * np.pi * t / 10), 1.5 * np.sin(2 * np.pi * t / 7)]))
    run = simulation.simulate(plant, model, ref, {n: Settings() for n in ("x", "y")}, duration)
    return Measurement.from_run(run, model)


def rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=600.0)
    ap.add_argument("--iterate", type=int, default=2)
    args = ap.parse_args()
    diagnose(log_of(5.0), Options(iterate=1))  # compile the kernels
    meas = log_of(args.duration)
    before = rss_mb()
    t0 = time.perf_counter()
    d = diagnose(meas, Options(iterate=args.iterate))
    wall = time.perf_counter() - t0
    print(json.dumps({"log_s": args.duration, "axes": len(meas.axes), "iterate": args.iterate,
                      "diagnose_s": round(wall, 2), "peak_rss_mb_before": round(before),
                      "peak_rss_mb": round(rss_mb()),
                      "added": [f"{f.effect} ({f.axis})" for f in d.added],
                      "waterfall_mnm": [round(w["torque_rms_mnm"], 4) for w in d.waterfall()]}))


if __name__ == "__main__":
    main()
