"""Real-time scheduling for the two 1 kHz loops (the controller's and the drives').

Both ask for SCHED_FIFO at the same priority where the process may (root or
CAP_SYS_NICE) and silently stay at normal priority where not.  Same priority, so neither
preempts the other: the kernel's RT balancer puts a woken FIFO task on a CPU that runs
no other, and both preempt at once everything else, the SCHED_IDLE writer processes
included.  Measured on this 2-core VM (30 s realtime runs, recording on): with only the
controller at FIFO, the emulator answered 68–183 SYNCs of 30 000 more than 0.7 ms late
(withheld TPDOs, missed cycles); with the emulator at FIFO too, 0–1.
"""

from __future__ import annotations

import contextlib
import os

FIFO_PRIORITY = 10


def fifo() -> bool:
    """SCHED_FIFO for this process where permitted; whether it was granted."""
    with contextlib.suppress(AttributeError, OSError):
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(FIFO_PRIORITY))
        return True
    return False
