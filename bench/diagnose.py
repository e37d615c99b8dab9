"""Time and peak memory of `servohil diagnose` on a long two-axis log, as a user runs it.

Run: ``.venv/bin/python bench/diagnose.py [--duration S] [--markdown]``.  The log: the
offline loop (which a lockstep run reproduces bit for bit) of a plant with a load torque on
X and cogging on Y against the shipped model, on slow sines (x 3 sin(2πt/10),
y 1.5 sin(2πt/7) rad), written as a controller log by `servohil import` from its counts and
commands.  Timed: the whole process `servohil diagnose LOG --model model --json`, after
one short run that leaves the numba kernels compiled in their cache; peak memory is the
child's maximum resident set; its CPU time (user + system, both cores) says what the
wall time would be on a machine with nothing else to do.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import benchdoc
import numpy as np

from servohil import simulation
from servohil.controller import references
from servohil.controller.law import Settings
from servohil.plant import machine
from servohil.telemetry.importer import import_log

HIDDEN = ('\n[[axes.x.effects]]\ntype = "load_torque"\ntorque = 0.002\n'
          '\n[[axes.y.effects]]\ntype = "cogging"\namplitude = [0.001]\nharmonic = [6.0]\n'
          'phase = [0.5]\n')


def write_log(duration: float, directory: Path) -> Path:
    """The run directory of a `duration`-second log of the hidden-effect plant."""
    model = machine.load("model")
    plant = machine.parse(model.text + HIDDEN)
    t = np.arange(0, duration + 1, 0.01)
    ref = references.Table(name="sines", t=t, xy=np.column_stack(
        [3 * np.sin(2 * np.pi * t / 10), 1.5 * np.sin(2 * np.pi * t / 7)]))
    run = simulation.simulate(plant, model, ref, {n: Settings() for n in ("x", "y")}, duration)
    n = run.axes["x"].t.size
    cols = [np.arange(n) * 1e-3]
    for a in ("x", "y"):
        cols += [run.axes[a].data["counts"], run.axes[a].data["command"]]
    csv = directory / "log.csv"
    np.savetxt(csv, np.column_stack(cols), delimiter=",", fmt="%.10g",
               header="t,x_counts,x_torque_nm,y_counts,y_torque_nm", comments="")
    out = directory / f"run{duration:g}"
    import_log(str(csv), model, str(out))
    return out


def diagnose_process(log: Path) -> tuple[float, float, dict]:
    """(wall seconds, CPU seconds, JSON) of `servohil diagnose LOG --model model --json`
    in a child process."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "servohil", "diagnose", str(log), "--model",
                        "model", "--json", "--no-progress"], capture_output=True, text=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if r.returncode != 0:
        raise SystemExit(f"bench/diagnose.py: diagnose failed: {r.stderr.strip()[-300:]}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu, json.loads(r.stdout)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=600.0)
    benchdoc.add_arguments(ap)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        diagnose_process(write_log(5.0, tmp))  # the kernels compiled into their cache
        log = write_log(args.duration, tmp)
        wall, cpu, out = diagnose_process(log)
    rss = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    s = out["settings"]
    data = {"log_s": args.duration, "process_s": round(wall, 2), "process_cpu_s": round(cpu, 2),
            "analysis_s": round(out["seconds"], 2), "peak_rss_mb": round(rss),
            "analysed_s": s["analysed_s"], "segments": len(s["segments_s"]),
            "claims": out["claims"],
            "waterfall_mnm": [round(w["torque_rms_mnm"], 4) for w in out["waterfall"]],
            "load": os.getloadavg()[0]}
    sec = benchdoc.Section(
        "diagnose: a 10-minute two-axis log, whole process",
        f"`servohil diagnose LOG --model model --json` on a {args.duration:g} s log (load "
        "torque on x, cogging on y, slow sines), the numba kernels already in their cache.")
    sec.table(["log", "analysed", "whole process", "its CPU time", "of which analysis",
               "peak RSS", "claims"],
              [[f"{args.duration:g} s", f"{s['analysed_s']:g} s in {len(s['segments_s'])} "
                "segments", f"{wall:.1f} s", f"{cpu:.1f} s", f"{out['seconds']:.1f} s",
                f"{rss:.0f} MB", ", ".join(out["claims"]) or "none"]])
    sec.line("torque residual after each round [mN·m]: "
             + " → ".join(f"{w:.4f}" for w in data["waterfall_mnm"]))
    sec.emit(args, data)


if __name__ == "__main__":
    main()
