"""What recording costs: realtime loop timing with and without it, log size, load time.

Run: ``.venv/bin/python bench/recording.py [--realtime-s 20] [--pairs 5] [--minutes 10]``.

1. ``servohil run --clock realtime`` alternately with and without recording (pairs, so a
   change in the machine's load hits both alike); prints the SYNC period error and the
   compute time per cycle (p50/p99), the missed cycles, and the ratio of the p99s
   (target ≤ 1.1), plus the messages dropped (target 0).
2. Bytes per second of log: both files of the recorded realtime runs over their length.
3. Load time of a 10-minute two-axis log into arrays (target ≤ 5 s): a 10 s lockstep run
   is recorded, and its controller log repeated (60 copies, timestamps shifted, written
   through the same writer and chunking) into a 10-minute file, read with
   `servohil.telemetry.reader.read`.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np


def _run(clock: str, seconds: float, log_dir: str | None) -> dict:
    cmd = [sys.executable, "-m", "servohil", "run", "--clock", clock, "--duration",
           str(seconds), "--json"]
    cmd += ["--log-dir", log_dir] if log_dir else ["--no-record"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=seconds * 20 + 120)
    if not r.stdout.strip():
        raise SystemExit(f"servohil run failed: {r.stderr.strip()}")
    return json.loads(r.stdout)


def _timing(runs: list[dict]) -> dict:
    t = [r["timing"] for r in runs]
    return {"period_error_p50_us": float(np.median([x["period_error_us"]["p50"] for x in t])),
            "period_error_p99_us": float(np.median([x["period_error_us"]["p99"] for x in t])),
            "compute_p50_us": float(np.median([x["compute_us"]["p50"] for x in t])),
            "compute_p99_us": float(np.median([x["compute_us"]["p99"] for x in t])),
            "missed_cycles": int(sum(x["missed_cycles"] for x in t)),
            "cycles": int(sum(x["cycles"] for x in t))}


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
    ap.add_argument("--realtime-s", type=float, default=20.0)
    ap.add_argument("--pairs", type=int, default=5)
    ap.add_argument("--minutes", type=float, default=10.0)
    args = ap.parse_args()
    out: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        with_rec, without, sizes, dropped = [], [], [], 0
        for i in range(args.pairs):
            without.append(_run("realtime", args.realtime_s, None))
            d = os.path.join(tmp, f"rt{i}")
            r = _run("realtime", args.realtime_s, d)
            with_rec.append(r)
            dropped += r.get("recording", {}).get("dropped", 0)
            sizes.append(sum(os.path.getsize(os.path.join(d, f)) for f in os.listdir(d)))
        a, b = _timing(without), _timing(with_rec)
        ratio = b["period_error_p99_us"] / a["period_error_p99_us"]
        cratio = b["compute_p99_us"] / a["compute_p99_us"]
        print(f"realtime, {args.pairs} pairs of {args.realtime_s:g} s (medians):")
        for name, t in (("without recording", a), ("with recording   ", b)):
            print(f"  {name}: SYNC period error p50 {t['period_error_p50_us']:.1f} us, "
                  f"p99 {t['period_error_p99_us']:.1f} us; compute p50 "
                  f"{t['compute_p50_us']:.1f} us, p99 {t['compute_p99_us']:.1f} us; missed "
                  f"{t['missed_cycles']} of {t['cycles']}")
        print(f"  p99 ratio with/without: period error {ratio:.2f}, compute {cratio:.2f} "
              f"(target <= 1.1); messages dropped {dropped} (target 0)")
        rate = np.mean(sizes) / args.realtime_s
        print(f"log size: {rate / 1e3:.1f} kB/s for both files of a two-axis run "
              f"({rate * 600 / 1e6:.0f} MB per 10 minutes)")
        src = os.path.join(tmp, "lockstep")
        _run("lockstep", 10.0, src)
        big = os.path.join(tmp, "ten_minutes.mcap")
        copies = _ten_minutes(os.path.join(src, "controller.mcap"), big, args.minutes)
        from servohil.telemetry import reader

        reader.read(os.path.join(src, "controller.mcap"))  # compile/load the kernel once
        t0 = time.perf_counter()
        log = reader.read(big)
        took = time.perf_counter() - t0
        n = sum(len(c) for c in log.channels.values())
        print(f"load: {args.minutes:g}-minute two-axis controller log ({copies} copies of a "
              f"10 s run, {os.path.getsize(big) / 1e6:.0f} MB, {n} messages) into arrays in "
              f"{took:.2f} s (target <= 5 s)")
        out = {"without": a, "with": b, "p99_ratio_period_error": ratio,
               "p99_ratio_compute": cratio, "dropped": dropped, "bytes_per_s": rate,
               "load_s": took, "load_messages": n, "load_bytes": os.path.getsize(big)}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
