"""The machine's own periodic interruptions, and when they collide with the SYNC schedule.

Run: ``.venv/bin/python bench/host_tick.py [--seconds 30] [--every 2]``; with ``--phases``
it spins one window and prints its recurring phases as JSON (for `recording.py`).

A SCHED_FIFO spin (where permitted) reads CLOCK_MONOTONIC as fast as it can for
`WINDOW_S` every ``--every`` seconds; a gap of more than `GAP_NS` between two readings
is time the CPU was taken away (an interrupt, or on a VM the host running instead of
the vCPU).  Gaps that come every millisecond at one phase are a 1 kHz interruption.
For each window it prints the phases (mod 1 ms) at which most milliseconds had a gap;
then the drift of each recurring phase against CLOCK_MONOTONIC (a straight-line fit),
how long a gap takes, and, for a phase that drifts, how often it passes the realtime
SYNC's deadline (`servohil.realtime.TICK_PHASE_S`) and for how long each pass lasts.

A virtual machine's host may take the vCPUs away at a fixed rate whose phase drifts
against the guest's clock; while it passes the SYNC deadline, SYNCs go out late whatever
servohil does.  `Tracker` follows it so that `recording.py` can start each of its runs
where it keeps clear.  (The guest's own scheduler tick comes only at whole multiples of
1/HZ, not every millisecond, so it is not listed; the SYNC schedule keeps off its grid,
`realtime.off_tick`.)  What it found on our machine is in docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np

from servohil.controller.cyclic import SPIN_S
from servohil.realtime import TICK_PHASE_S, fifo

WINDOW_S = 0.05
GAP_NS = 3_000
BIN_US = 10
MS = 1_000_000


def gaps(window_s: float = WINDOW_S) -> np.ndarray:
    """(start ns, length ns) of each gap of a spin of ``window_s`` on CLOCK_MONOTONIC."""
    ns = time.monotonic_ns
    out = []
    end = ns() + int(window_s * 1e9)
    prev = ns()
    while prev < end:
        now = ns()
        if now - prev > GAP_NS:
            out.append((prev, now - prev))
        prev = now
    return np.array(out, dtype=np.int64).reshape(-1, 2)


def recurring(g: np.ndarray, window_s: float = WINDOW_S, share: float = 0.5) -> list[float]:
    """Phases (µs, mod 1 ms) at which at least ``share`` of the window's milliseconds had
    a gap starting within `BIN_US`: the window's 1 kHz interruptions."""
    if not len(g):
        return []
    ph = (g[:, 0] % MS) / 1e3
    h, edges = np.histogram(ph, bins=1000 // BIN_US, range=(0, 1000))
    h = h + np.roll(h, -1)  # a phase on a bin edge counts once in a pair of bins
    out = []
    for i in np.argsort(h)[::-1]:
        if h[i] < share * window_s * 1e3:
            break
        sel = ph[(ph >= edges[i]) & (ph < edges[i] + 2 * BIN_US)]
        p = float(np.median(sel))
        if all(min(abs(p - q), 1000 - abs(p - q)) > 2 * BIN_US for q in out):
            out.append(p)
    return out


def track(seconds: float, every: float) -> list[tuple[float, list[float], np.ndarray]]:
    """(time s, recurring phases µs, gaps) per window."""
    rows = []
    t0 = time.monotonic()
    while time.monotonic() - t0 < seconds:
        t = time.monotonic()
        g = gaps()
        rows.append((t - t0, recurring(g), g))
        time.sleep(max(0.0, every - WINDOW_S))
    return rows


def _arc(a: float, b: float) -> float:
    """From phase a to phase b [µs] the shorter way round (signed)."""
    return (b - a + 500.0) % 1000.0 - 500.0


def drift(rows) -> list[dict]:
    """Each recurring phase followed from window to window (nearest within 100 µs):
    its drift [µs/s] by a straight-line fit over the unwrapped phase, and its gap length."""
    tracks: list[list[tuple[float, float]]] = []
    for t, phases, _g in rows:
        for p in phases:
            best = None
            for tr in tracks:
                d = _arc(tr[-1][1], p)
                if abs(d) < 100 and (best is None or abs(d) < best[1]):
                    best = (tr, abs(d), d)
            if best is None:
                tracks.append([(t, p)])
            else:
                best[0].append((t, best[0][-1][1] + best[2]))
    out = []
    for tr in tracks:
        if len(tr) < 3:
            continue
        t = np.array([x[0] for x in tr])
        p = np.array([x[1] for x in tr])
        rate = float(np.polyfit(t, p, 1)[0]) if t[-1] > t[0] else 0.0
        lengths = [g[np.abs((g[:, 0] % MS) / 1e3 - ph % 1000) < BIN_US, 1]
                   for (_t, phs, g) in rows for ph in phs if abs(ph - p[-1] % 1000) < 100]
        gl = np.concatenate(lengths) / 1e3 if lengths else np.zeros(0)
        out.append({"phase_us": float(p[-1] % 1000), "seen_in": len(tr), "windows": len(rows),
                    "drift_us_per_s": rate,
                    "gap_us_p50": float(np.median(gl)) if len(gl) else float("nan"),
                    "gap_us_max": float(gl.max()) if len(gl) else float("nan")})
    return out


class Tracker:
    """The 1 kHz interruptions' phase from take to take, and when it keeps clear of the
    SYNC's spin (so that a bench can give both of the things it compares the same host).

    Each take is a subprocess (`--phases`): the caller stays at normal priority, which
    the processes it starts would inherit.  Clear means the interruption starts between
    `margin_us` after the SYNC deadline and `margin_us` before the next spin begins
    (`SPIN_S` before the deadline): outside the spin, where it delays no SYNC and slows
    no spin (inside the spin window it slows the spin and scatters the p99; at the
    deadline it makes the SYNCs late).
    """

    def __init__(self, margin_us: float = 30.0) -> None:
        self.deadline = TICK_PHASE_S * 1e6
        self.spin = SPIN_S * 1e6
        self.margin = margin_us
        self.rate: float | None = None  # µs/s
        self._last: tuple[float, float] | None = None

    def take(self) -> list[float]:
        r = subprocess.run([sys.executable, os.path.abspath(__file__), "--phases"],
                           capture_output=True, text=True, timeout=60)
        phases = json.loads(r.stdout) if r.returncode == 0 and r.stdout.strip() else []
        now = time.monotonic()
        if phases:
            if self._last is not None and now - self._last[0] >= 1.0:
                p = min(phases, key=lambda x: abs(_arc(self._last[1], x)))
                self.rate = _arc(self._last[1], p) / (now - self._last[0])
                phases = [p] + [x for x in phases if x != p]
            if self._last is None or now - self._last[0] >= 1.0:
                self._last = (now, phases[0])
        return phases

    def after_deadline(self, phase: float) -> float:
        return (phase - self.deadline) % 1000.0

    def clear(self, phase: float) -> bool:
        return self.margin <= self.after_deadline(phase) <= 1000.0 - self.spin - self.margin

    def stayed_clear(self, before: list[float], after: list[float]) -> bool:
        """Whether every interruption stayed clear from one take to the next."""
        if not before and not after:
            return True
        if not before or not after:
            return False
        for b in before:
            d = min((_arc(b, a) for a in after), key=abs)
            if not all(self.clear(x) for x in np.linspace(b, b + d, 200)):
                return False
        return True

    def wait_clear(self, need_s: float, max_wait_s: float = 240.0) -> list[float]:
        """Wait until the interruptions will stay clear for ``need_s``; the phases then
        (whether it came or ``max_wait_s`` ran out: `stayed_clear` tells afterwards)."""
        give_up = time.monotonic() + max_wait_s
        while True:
            phases = self.take()
            if not phases:
                return phases
            if self.rate is None:
                time.sleep(1.0)
                continue
            r, wait, blocked = self.rate, 0.0, False
            for p in phases:
                if all(self.clear(x) for x in np.linspace(p, p + r * need_s, 200)):
                    continue
                blocked = True
                if abs(r) < 0.5:  # it does not move: it will not clear
                    return phases
                u = self.after_deadline(p)
                if r < 0:  # u falls: wait for it to come down to the top of the clear arc
                    wait = max(wait, ((u - (1000.0 - self.spin - self.margin)) % 1000.0) / -r)
                else:
                    wait = max(wait, ((self.margin - u) % 1000.0) / r)
            if not blocked or time.monotonic() + wait > give_up:
                return phases
            time.sleep(min(wait + 0.5, 20.0))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--every", type=float, default=2.0)
    ap.add_argument("--phases", action="store_true",
                    help="one window: its recurring phases [us] as JSON")
    args = ap.parse_args()
    if args.phases:
        fifo()
        print(json.dumps(recurring(gaps())))
        return
    print(f"SCHED_FIFO: {'yes' if fifo() else 'no (normal priority)'}; windows of "
          f"{WINDOW_S * 1e3:g} ms every {args.every:g} s for {args.seconds:g} s")
    rows = track(args.seconds, args.every)
    for t, phases, g in rows:
        print(f"  t={t:5.1f} s: {len(g):3d} gaps > {GAP_NS / 1e3:g} us; every ms at "
              + (", ".join(f"{p:.0f}" for p in phases) or "-") + " us (mod 1 ms)")
    sync = TICK_PHASE_S * 1e6
    for d in drift(rows):
        line = (f"1 kHz interruption at {d['phase_us']:.0f} us (seen in {d['seen_in']} of "
                f"{d['windows']} windows): drift {d['drift_us_per_s']:+.1f} us/s, gap p50 "
                f"{d['gap_us_p50']:.1f} us, max {d['gap_us_max']:.1f} us")
        if abs(d["drift_us_per_s"]) > 0.5:
            line += (f"; passes the SYNC deadline ({sync:.0f} us) every "
                     f"{1000 / abs(d['drift_us_per_s']):.0f} s, each pass ~"
                     f"{2 * d['gap_us_p50'] / abs(d['drift_us_per_s']):.1f} s")
        else:
            away = min(abs(d["phase_us"] - sync), 1000 - abs(d["phase_us"] - sync))
            line += f"; fixed, {away:.0f} us from the SYNC deadline"
        print(line)


if __name__ == "__main__":
    main()
