"""Timing of the two-process loop over the default bus: realtime period error and lockstep speed.

Run: ``.venv/bin/python bench/loop_timing.py [--realtime-s 60] [--lockstep-s 10] [--markdown]``.
Starts `servohil run --clock realtime` for the given time and prints the SYNC period error
(how late each SYNC left against its 1 kHz slot), the controller's compute time per cycle,
and the missed cycles; then `servohil run --clock lockstep` and its speed against real
time, the loop alone (``--no-record``) and recording as by default.  Targets:
p99 ≤ 100 µs, p99.9 ≤ 1 ms, missed ≤ 0.1 %, lockstep ≥ 5×.  Recordings go to a
temporary directory.
"""

from __future__ import annotations

import argparse
import os
import tempfile

import benchdoc
from runs import servohil_run


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--realtime-s", type=float, default=60.0)
    ap.add_argument("--lockstep-s", type=float, default=10.0)
    benchdoc.add_arguments(ap)
    args = ap.parse_args()
    sec = benchdoc.Section(
        "Loop timing", f"`servohil run` over the default bus: {args.realtime_s:g} s realtime "
        f"with recording (SYNC period error: how late each SYNC left against its 1 kHz slot; "
        f"compute: each axis' TPDO in to its RPDO out), then {args.lockstep_s:g} s lockstep "
        "without and with recording (speed against real time).")
    with tempfile.TemporaryDirectory() as tmp:
        rt = servohil_run("realtime", args.realtime_s, os.path.join(tmp, "realtime"))["timing"]
        pe, comp = rt["period_error_us"], rt["compute_us"]
        missed = rt["missed_cycles"] / rt["cycles"] * 100
        sec.line(f"realtime, {rt['cycles']} cycles, recording: SYNC period error p50 "
                 f"{pe['p50']:.1f} µs, p99 {pe['p99']:.1f} µs (target ≤ 100), p99.9 "
                 f"{pe['p99_9']:.1f} µs (target ≤ 1000), max {pe['max']:.1f} µs")
        sec.line(f"compute per cycle p50 {comp['p50']:.1f} µs, p99 {comp['p99']:.1f} µs, "
                 f"max {comp['max']:.1f} µs")
        sec.line(f"missed cycles {rt['missed_cycles']} = {missed:.3f} % (target ≤ 0.1 %), "
                 f"first indices {rt['missed_cycle_indices'][:10]}")
        lockstep = {}
        for name, log_dir in (("no recording", None), ("recording", os.path.join(tmp, "ls"))):
            t = lockstep[name] = servohil_run("lockstep", args.lockstep_s, log_dir)["timing"]
            sec.line(f"lockstep, {name}, {t['cycles']} cycles in {t['wall_s']:.2f} s: "
                     f"{t['speed_vs_realtime']:.2f}× real time (target ≥ 5), period p50 "
                     f"{t['period_us']['p50']:.0f} µs, p99 {t['period_us']['p99']:.0f} µs")
    sec.emit(args, {"realtime": rt, "lockstep": lockstep})


if __name__ == "__main__":
    main()
