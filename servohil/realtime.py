"""Real-time scheduling for the two 1 kHz loops (the controller's and the drives').

Both ask for SCHED_FIFO at the same priority where the process may (root or
CAP_SYS_NICE) and silently stay at normal priority where not.  Same priority, so neither
preempts the other: the kernel's RT balancer puts a woken FIFO task on a CPU that runs
no other, and both preempt at once everything else, the SCHED_IDLE writer processes
included.  The drives' loop needs it as much as the master's: a drive that answers a
SYNC late costs the master a cycle (docs/benchmarks.md has the figures).

The SYNC schedule keeps clear of the kernel's scheduler tick (`off_tick`).
"""

from __future__ import annotations

import contextlib
import math
import os

FIFO_PRIORITY = 10
TICK_GRID_S = 1e-3
TICK_PHASE_S = 5e-4
"""Where a realtime SYNC falls: this far past a whole millisecond of CLOCK_MONOTONIC."""


def fifo() -> bool:
    """SCHED_FIFO for this process where permitted; whether it was granted."""
    with contextlib.suppress(AttributeError, OSError):
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(FIFO_PRIORITY))
        return True
    return False


def off_tick(t: float) -> float:
    """The first instant at or after ``t`` (``time.perf_counter``, which is CLOCK_MONOTONIC
    on Linux) that lies `TICK_PHASE_S` past a whole millisecond.

    Linux fires its scheduler tick at whole multiples of 1/HZ of CLOCK_MONOTONIC on every
    CPU (``tick_init_jiffy_update`` aligns it), and here one takes 7–12 µs (a VM exit).
    A SYNC due just after a tick boundary is late by most of that, and since both run on
    one clock, for the whole run: one realtime run in ~24 had 25 % of its cycles 7–12 µs
    late, every 4th (HZ=250), each due 1.7 µs past a 4 ms boundary.  Half a millisecond
    off the grid the tick comes while the loop idles or computes, for HZ 100, 250 and
    1000 alike (HZ=300 ticks at thirds of a millisecond, still 167 µs away).
    """
    k = math.ceil((t - TICK_PHASE_S) / TICK_GRID_S)
    return k * TICK_GRID_S + TICK_PHASE_S
