"""What recording costs: realtime loop timing with and without it, log size, load time.

Run: ``.venv/bin/python bench/recording.py [--realtime-s 10] [--pairs 10] [--minutes 10]
[--no-host-control]``.

1. ``servohil run --clock realtime`` with and without recording, in pairs whose order is
   drawn at random (``--seed``), so neither a change in the machine's load nor anything
   periodic favours one side; prints, per side, the median over its runs of the SYNC
   period error p50/p99 and of the compute time per cycle, the missed cycles, the ratio
   of the p99s (target ≤ 1.1), and the messages dropped (target 0).
2. The host's tick: on a virtual machine a periodic interruption from outside may drift
   against the guest's clock (`host_tick.py` measures it).  Inside the SYNC's spin
   window it slows the spin; at the deadline it makes most SYNCs late for a second or
   two, recording or not.
   Which of those a run meets decides its p99 more than recording does, so each run
   starts only when the interruption will keep clear of the spin for the run's length
   (`host_tick.Tracker`; ``--no-host-control`` starts at once).  Its phase is taken
   again after the run, and the p99s are given over all runs and over the runs it kept
   clear of.
3. Bytes per second of log: both files of the recorded realtime runs over their length.
4. Load time of a 10-minute two-axis log into arrays (target ≤ 5 s): a 10 s lockstep run
   is recorded, and its controller log repeated (60 copies, timestamps shifted, written
   through the same writer and chunking) into a 10-minute file, read with
   `servohil.telemetry.reader.read`.
"""

from __future__ import annotations

import argparse
import os
import random
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import benchdoc
from host_tick import Tracker  # a sibling script, not a package
from runs import servohil_run


def _timing(runs: list[dict]) -> dict:
    if not runs:
        return {}
    t = [r["timing"] for r in runs]
    return {"runs": len(runs),
            "period_error_p50_us": float(np.median([x["period_error_us"]["p50"] for x in t])),
            "period_error_p99_us": float(np.median([x["period_error_us"]["p99"] for x in t])),
            "compute_p50_us": float(np.median([x["compute_us"]["p50"] for x in t])),
            "compute_p99_us": float(np.median([x["compute_us"]["p99"] for x in t])),
            "missed_cycles": int(sum(x["missed_cycles"] for x in t)),
            "cycles": int(sum(x["cycles"] for x in t)),
            "period_error_p99_us_each": sorted(x["period_error_us"]["p99"] for x in t)}


def _ten_minutes(src: str, dst: str, minutes: float) -> int:
    """``src`` (a controller log) repeated with shifted timestamps up to ``minutes``."""
    from servohil.telemetry import reader
    from servohil.telemetry.schemas import parse
    from servohil.telemetry.writer import Recorder

    log = reader.read(src)
    span = max(int(c.log_time[-1] - c.log_time[0]) for c in log.channels.values() if len(c))
    span += 1_000_000
    copies = max(1, round(minutes * 60e9 / span))
    rec = Recorder(dst, "servohil bench")
    ids = {t: rec.channel(t, parse(c.schema.name, c.schema.definition))
           for t, c in log.channels.items()}
    rows = []  # (sequence, channel, log_time, payload) in file order
    for t, c in log.channels.items():
        payloads = ([r.tobytes() for r in c.data] if isinstance(c.data, np.ndarray)
                    else [c.schema.encode(*d.values()) for d in c.data])
        for s, lt, p in zip(c.sequence, c.log_time, payloads, strict=True):
            rows.append((int(s), ids[t], int(lt), p))
    rows.sort()
    rec.start()
    for k in range(copies):
        off = k * span
        for _s, cid, lt, p in rows:
            rec.put((cid, lt + off, lt + off, p))
        while rec.backlog > 16 << 20:
            time.sleep(0.01)
            rec.kick()
    rec.close()
    return copies


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--realtime-s", type=float, default=10.0)
    ap.add_argument("--pairs", type=int, default=10)
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--no-host-control", action="store_true",
                    help="start every run at once, wherever the host's tick is")
    benchdoc.add_arguments(ap)
    args = ap.parse_args()
    sec = benchdoc.Section(
        "Recording's cost", "Pairs of realtime `servohil run`s with and without recording, "
        "each pair in a random order; medians over the runs; then the size of the logs and "
        "the time to load a long one into arrays.")
    rng = random.Random(args.seed)
    host = Tracker()
    need = args.realtime_s + 5.0  # a run's wall time, start-up included (grows if longer)
    waited = 0.0
    out: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        runs: dict[str, list[tuple[dict, bool]]] = {"without": [], "with": []}
        sizes, dropped = [], 0
        for i in range(args.pairs):
            for arm in rng.sample(["without", "with"], 2):
                d = os.path.join(tmp, f"rt{i}") if arm == "with" else None
                t0 = time.monotonic()
                before = host.take() if args.no_host_control else host.wait_clear(need)
                t1 = time.monotonic()
                r = servohil_run("realtime", args.realtime_s, d)
                need = max(need, time.monotonic() - t1 + 1.0)
                waited += t1 - t0
                runs[arm].append((r, not host.stayed_clear(before, host.take())))
                if d is not None:
                    dropped += r.get("recording", {}).get("dropped", 0)
                    sizes.append(sum(os.path.getsize(os.path.join(d, f))
                                     for f in os.listdir(d)))
        sec.line(f"realtime, {args.pairs} pairs of {args.realtime_s:g} s in random order "
              f"(seed {args.seed}), "
              + ("each started at once" if args.no_host_control else
                 f"each started when the host's tick would keep clear of the SYNC spin "
                 f"(waited {waited:.0f} s in all)")
              + "; medians over runs:")
        for subset in ("all runs", "runs clear of the host tick"):
            keep = {arm: [r for r, dirty in rs if subset == "all runs" or not dirty]
                    for arm, rs in runs.items()}
            a, b = _timing(keep["without"]), _timing(keep["with"])
            for name, t in (("without recording", a), ("with recording", b)):
                if not t:
                    sec.line(f"{subset}, {name}: no run")
                    continue
                sec.line(f"{subset}, {name}: {t['runs']} runs; SYNC period error p50 "
                      f"{t['period_error_p50_us']:.2f} µs, p99 {t['period_error_p99_us']:.2f}"
                      f" µs; compute p50 {t['compute_p50_us']:.1f} µs, p99 "
                      f"{t['compute_p99_us']:.1f} µs; missed {t['missed_cycles']} of "
                      f"{t['cycles']}; each run's p99: "
                      + " ".join(f"{x:.2f}" for x in t["period_error_p99_us_each"]))
            if a and b:
                ratio = b["period_error_p99_us"] / a["period_error_p99_us"]
                cratio = b["compute_p99_us"] / a["compute_p99_us"]
                sec.line(f"{subset}: p99 ratio with/without: period error {ratio:.2f} "
                         f"(target ≤ 1.1), compute {cratio:.2f}")
                out[subset] = {"without": a, "with": b, "p99_ratio_period_error": ratio,
                               "p99_ratio_compute": cratio}
        not_clear = {arm: sum(c for _r, c in rs) for arm, rs in runs.items()}
        sec.line(f"runs the host's tick came into the SYNC spin or its deadline: "
              f"{not_clear['without']} without recording, {not_clear['with']} with "
              f"(drift {host.rate or 0:+.1f} µs/s); messages dropped {dropped} (target 0)")
        rate = np.mean(sizes) / args.realtime_s
        sec.line(f"log size: {rate / 1e3:.1f} kB/s for both files of a two-axis run "
              f"({rate * 600 / 1e6:.0f} MB per 10 minutes)")
        src = os.path.join(tmp, "lockstep")
        servohil_run("lockstep", 10.0, src)
        big = os.path.join(tmp, "ten_minutes.mcap")
        copies = _ten_minutes(os.path.join(src, "controller.mcap"), big, args.minutes)
        from servohil.telemetry import reader

        reader.read(os.path.join(src, "controller.mcap"))  # compile/load the kernel once
        t0 = time.perf_counter()
        log = reader.read(big)
        took = time.perf_counter() - t0
        n = sum(len(c) for c in log.channels.values())
        sec.line(f"load: {args.minutes:g}-minute two-axis controller log ({copies} copies of a "
              f"10 s run, {os.path.getsize(big) / 1e6:.0f} MB, {n} messages) into arrays in "
              f"{took:.2f} s (target <= 5 s)")
        out.update({"runs_host_tick_not_clear": not_clear, "dropped": dropped,
                    "bytes_per_s": rate, "load_s": took, "load_messages": n,
                    "load_bytes": os.path.getsize(big)})
    sec.emit(args, out)


if __name__ == "__main__":
    main()
