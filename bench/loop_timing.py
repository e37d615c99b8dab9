"""Timing of the two-process loop over the default bus: realtime period error and lockstep speed.

Run: ``.venv/bin/python bench/loop_timing.py [--realtime-s 60] [--lockstep-s 10] [--markdown]``.
Starts `servohil run --clock realtime` for the given time and prints the SYNC period error
(how late each SYNC left against its 1 kHz slot), the controller's compute time per cycle,
and the missed cycles; then `servohil run --clock lockstep` and its speed against real
time, the loop alone (``--no-record``) and recording as by default, in
``--lockstep-runs`` interleaved pairs: on a shared host one run's speed moves with the
minute it ran in (±10 % between consecutive runs), so each figure is the median of its
runs, with their range, and the cost of recording is the median ratio of the two runs
of a pair, measured in the same minute.  Targets: p99 ≤ 100 µs, p99.9 ≤ 1 ms, missed
≤ 0.1 %, lockstep ≥ 5×.  Recordings go to a temporary directory.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile

import benchdoc
from runs import servohil_run


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--realtime-s", type=float, default=60.0)
    ap.add_argument("--lockstep-s", type=float, default=10.0)
    ap.add_argument("--lockstep-runs", type=int, default=5,
                    help="interleaved pairs of lockstep runs (without, with recording)")
    benchdoc.add_arguments(ap)
    args = ap.parse_args()
    if args.lockstep_runs < 1:
        ap.error("--lockstep-runs: at least 1")
    sec = benchdoc.Section(
        "Loop timing", f"`servohil run` over the default bus: {args.realtime_s:g} s realtime "
        f"with recording (SYNC period error: how late each SYNC left against its 1 kHz slot; "
        f"compute: each axis' TPDO in to its RPDO out), then {args.lockstep_runs} interleaved "
        f"pairs of {args.lockstep_s:g} s lockstep runs without and with recording (speed "
        "against real time: the median of the runs, their range in brackets).")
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
        names = ("no recording", "recording")
        runs: dict[str, list[dict]] = {name: [] for name in names}
        for i in range(args.lockstep_runs):
            for name in names:
                log_dir = os.path.join(tmp, f"ls{i}") if name == "recording" else None
                runs[name].append(servohil_run("lockstep", args.lockstep_s, log_dir)["timing"])
        for name in names:
            ts = runs[name]
            speeds = sorted(t["speed_vs_realtime"] for t in ts)
            p50s = [t["period_us"]["p50"] for t in ts]
            p99s = [t["period_us"]["p99"] for t in ts]
            sec.line(f"lockstep, {name}, {len(ts)} runs of {ts[0]['cycles']} cycles: "
                     f"{statistics.median(speeds):.2f}× real time "
                     f"[{speeds[0]:.2f}–{speeds[-1]:.2f}] (target ≥ 5), period p50 "
                     f"{statistics.median(p50s):.0f} µs, p99 {statistics.median(p99s):.0f} µs")
        ratios = sorted(r["speed_vs_realtime"] / u["speed_vs_realtime"]
                        for u, r in zip(runs["no recording"], runs["recording"], strict=True))
        sec.line(f"recording's speed over the loop alone's, pair by pair: "
                 f"{statistics.median(ratios):.2f} [{ratios[0]:.2f}–{ratios[-1]:.2f}]")
        lockstep = {"runs": runs, "ratio_median": statistics.median(ratios)}
    sec.emit(args, {"realtime": rt, "lockstep": lockstep})


if __name__ == "__main__":
    main()
