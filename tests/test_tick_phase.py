"""The realtime SYNC schedule keeps half a millisecond off the kernel tick's grid."""

from __future__ import annotations

import time

import numpy as np
import pytest

from servohil.controller.cyclic import _Cycle
from servohil.controller.law import TS
from servohil.realtime import TICK_GRID_S, TICK_PHASE_S, off_tick


def _phase(t) -> np.ndarray:
    return np.round(np.asarray(t) * 1e9).astype(np.int64) % round(TICK_GRID_S * 1e9)


@pytest.mark.parametrize("t", [0.0, 1e-3, 5e-4, 5e-4 + 1e-9, 0.99e-3, 12_345.678_9,
                               9_000_000.000_2, 86_400.000_5])
def test_off_tick_is_the_first_instant_on_the_phase(t):
    s = off_tick(t)
    assert t - 1e-9 <= s < t + TICK_GRID_S
    assert abs(_phase(s) - round(TICK_PHASE_S * 1e9)) <= 2  # ns: a float's grain at 1e7 s


def test_off_tick_over_many_instants():
    t = np.random.default_rng(7).uniform(0, 1e6, 2000)
    s = np.array([off_tick(x) for x in t])
    assert np.all(s >= t - 1e-9) and np.all(s - t < TICK_GRID_S)
    assert np.all(np.abs(_phase(s) - round(TICK_PHASE_S * 1e9)) <= 2)


def test_every_sync_of_an_hour_is_due_off_the_tick_grid():
    """The schedule t0 + k·Ts of a realtime cycle: an hour of SYNCs, none near a tick
    (whole milliseconds of CLOCK_MONOTONIC, which is what perf_counter reads)."""
    assert time.get_clock_info("perf_counter").implementation.endswith("CLOCK_MONOTONIC)")
    before = time.perf_counter()
    cyc = _Cycle(None, [], TS, realtime=True)
    after = time.perf_counter()
    assert before + 2 * TS <= cyc.t0 < after + 2 * TS + TICK_GRID_S
    due = _phase(cyc.t0 + np.arange(3_600_000) * TS)
    assert np.all(np.abs(due - round(TICK_PHASE_S * 1e9)) <= 2)  # ns
