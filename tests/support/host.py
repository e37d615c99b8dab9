"""Whether this machine can keep 1 kHz now: a loop that does nothing, timed as ours are.

A realtime test needs the machine to keep time.  On a VM whose host runs other guests
on the same physical cores, the vCPUs stall now and then for a millisecond or more: the
emulator then answers SYNCs late and the loop bridges or stops, whatever servohil does.
When a realtime test fails, `missed_cycles` runs a bare 1 kHz loop in as many processes
as there are CPUs, as the two loops run (SCHED_FIFO where permitted; wait, then spin the
last 300 µs to each millisecond), and counts the cycles that came more than half a
period late.  If one process missed more than `MISSED_LIMIT` of its `PROBE_CYCLES`,
three times what a realtime run of ours may miss, the failure says nothing about
servohil and is reported as skipped, with what the probe measured.  A test whose
realtime run said so itself (`ran`: it missed more than that share of its cycles, and
its emulator withheld answers as too late) is skipped likewise, with the run's figures.
On a machine that keeps time the failure stays a failure.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

PROBE_CYCLES = 1000
MISSED_LIMIT = 0.003  # a realtime run may miss 0.1 % of its cycles
PROBE_ENV = "SERVOHIL_TEST_HOST_PROBE"  # a JSON result in the probe's place (its own test)

_LOOP = """
import json, os, sys, time
try:
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
except (AttributeError, OSError):
    pass
n, spin, ts = int(sys.argv[1]), 3e-4, 1e-3
t0 = time.perf_counter() + 10 * ts
missed = worst = 0.0
for k in range(n):
    due = t0 + k * ts
    if (left := due - spin - time.perf_counter()) > 0:
        time.sleep(left)
    while time.perf_counter() < due:
        pass
    late = time.perf_counter() - due
    missed += late > 0.5 * ts
    worst = max(worst, late)
print(json.dumps([missed / n, worst]))
"""


def missed_cycles(cycles: int = PROBE_CYCLES) -> tuple[float, float]:
    """(the largest share of cycles one of the loops missed, the latest cycle [s])."""
    if os.environ.get(PROBE_ENV):
        share, worst = json.loads(os.environ[PROBE_ENV])
        return float(share), float(worst)
    procs = [subprocess.Popen([sys.executable, "-c", _LOOP, str(cycles)],
                              stdout=subprocess.PIPE, text=True)
             for _ in range(os.cpu_count() or 1)]
    try:
        results = [json.loads(p.communicate(timeout=cycles * 1e-3 + 60)[0]) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    return max(r[0] for r in results), max(r[1] for r in results)


_runs: list[tuple[float, int]] = []
"""(share of cycles missed, answers the emulator withheld as too late) of each realtime
`servohil run` the current test made (`ran`)."""


def ran(summary: dict) -> None:
    """A realtime run's own word on the machine, for `cannot_keep_time`: its missed cycles
    and the TPDOs its emulator withheld, their SYNCs handled too late (0.7 of a period
    after they arrived: the emulator had not been let run)."""
    from servohil.commands.summary import withheld_late

    timing = summary.get("timing") or {}
    cycles = timing.get("cycles") or 0
    _runs.append((timing.get("missed_cycles", 0) / cycles if cycles else 0.0,
                  withheld_late(summary)))


def forget_runs() -> None:
    """A new test begins: no run of its own yet."""
    _runs.clear()


def cannot_keep_time() -> str | None:
    """Why this machine could not keep 1 kHz: a run of the test said so (it missed more
    than `MISSED_LIMIT` of its cycles and its emulator withheld late answers), or the
    probe says so now; None otherwise (also when the probe itself could not run: the
    failure then stands)."""
    for share, late in _runs:
        if share > MISSED_LIMIT and late:
            return (f"this machine did not keep 1 kHz during the test's run: it missed "
                    f"{share:.1%} of its cycles (limit {MISSED_LIMIT:.1%}) and its emulator "
                    f"withheld {late} TPDOs, their SYNCs handled too late")
    try:
        share, worst = missed_cycles()
    except (OSError, ValueError, IndexError, subprocess.SubprocessError):
        return None
    if share > MISSED_LIMIT:
        return (f"this machine cannot keep 1 kHz now: a bare 1 kHz loop missed {share:.1%} "
                f"of {PROBE_CYCLES} cycles (limit {MISSED_LIMIT:.1%}), the latest "
                f"{worst * 1e3:.1f} ms late")
    return None
