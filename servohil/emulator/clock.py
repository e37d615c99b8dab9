"""How much plant time one SYNC interval is.

`lockstep`: exactly one communication cycle per SYNC, 0x1006 (µs) if the master set it,
else the command line's period; deterministic, and as fast as the master goes.
`realtime`: the wall time measured between SYNC receipts (time.monotonic), so a late
master pays for it as on hardware; the sub-step count grows with the interval so that the
sub-step never exceeds nominal period / substeps.
"""

from __future__ import annotations

import math

MAX_REALTIME_STEP_S = 1.0
"""Longest interval integrated at once in realtime (a stalled master; logged when hit)."""


class Clock:
    """Plant time per interval; `realtime` says whether wall time between SYNCs counts."""

    name = "clock"
    realtime = False

    def __init__(self, period: float, substeps: int) -> None:
        if not period > 0 or substeps < 1:
            raise ValueError(f"period {period} and substeps {substeps} must be positive")
        self.period = period
        self.substeps = substeps

    def nominal(self, cycle_us: int) -> float:
        """The configured cycle [s]: 0x1006 if nonzero, else the command line's period."""
        return cycle_us * 1e-6 if cycle_us else self.period

    def interval(self, cycle_us: int, elapsed: float) -> tuple[float, int]:
        """(dt, sub-steps) to advance the plant for an interval of `elapsed` wall seconds."""
        raise NotImplementedError


class LockstepClock(Clock):
    name = "lockstep"
    realtime = False

    def interval(self, cycle_us: int, elapsed: float) -> tuple[float, int]:
        return self.nominal(cycle_us), self.substeps


class RealtimeClock(Clock):
    name = "realtime"
    realtime = True

    def interval(self, cycle_us: int, elapsed: float) -> tuple[float, int]:
        dt = min(max(elapsed, 0.0), MAX_REALTIME_STEP_S)
        nsub = max(1, math.ceil(self.substeps * dt / self.nominal(cycle_us) - 1e-9))
        return dt, nsub


CLOCKS = {"lockstep": LockstepClock, "realtime": RealtimeClock}


def make_clock(name: str, period: float, substeps: int) -> Clock:
    """The clock called `name` (KeyError for an unknown name)."""
    return CLOCKS[name](period, substeps)
