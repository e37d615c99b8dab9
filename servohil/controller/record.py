"""The cyclic loop's record: what it measured and sent, one row per cycle.

Written by `cyclic.Loop` as each cycle runs; read after the run for the summary, during
it by the progress display (arrays on a shared board, `alloc`) and by the controller's
recording (`recorder.LoopRecorder.cycle`), which makes the cycles' messages from it.
The arrays are allocated and written once at the start, for the whole run: for two axes
74 bytes a cycle (44 MB for ten minutes), and 88 more where the recording reads the
rows after the cycle (``kept``: lockstep, where the loop translates its recording).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

DTYPES = {"counts": np.int64, "command_permille": np.int64, "law_out": np.float64,
          "statusword": np.int64, "bridged": np.bool_, "syncs": np.int64,
          "sync_time": np.float64, "scheduled": np.float64, "compute_s": np.float64}
"""Each array's dtype (also of the rows the recording copies: `telemetry.controller_log`)."""


@dataclass
class Record:
    """Everything the loop measured, one row per cycle."""

    n: int
    axes: tuple[str, ...]
    counts: np.ndarray = field(init=False)
    command_permille: np.ndarray = field(init=False)
    law_out: np.ndarray = field(init=False)
    """(kept, axes, 5): each axis law's `AxisLaw.out` [command N·m, F̂, θ̂, ω̂, ẑ], cycle k
    in row k % kept."""
    statusword: np.ndarray = field(init=False)
    bridged: np.ndarray = field(init=False)
    syncs: np.ndarray = field(init=False)
    """(kept,): SYNCs the port had sent by the cycle's end, cycle k in row k % kept."""
    sync_time: np.ndarray = field(init=False)  # perf_counter at SYNC send [s]
    scheduled: np.ndarray = field(init=False)
    compute_s: np.ndarray = field(init=False)  # per cycle: each axis' TPDO in -> RPDO out
    cycles: int = 0
    stop_reason: str | None = None
    interrupted: str | None = None  # what asked the loop to stop (a signal's name)
    late_tpdo: int = 0
    enabled: list[bool] = field(init=False)  # per drive: its last TPDO said Operation Enabled
    limited: list[int] = field(init=False)  # per drive: cycles with statusword bit 11 set
    alloc: Callable[[str, tuple[int, ...], type], np.ndarray] | None = field(
        default=None, repr=False)
    """Where the arrays live, by name (default: np.zeros): e.g. shared memory that a
    progress display reads from another process while the loop fills it."""
    kept: int = 0
    """Rows of the arrays only the recording reads (`law_out`, `syncs`): ``n`` (0, the
    default, means it) where it reads them after the cycle, 1 where it copies each at
    once."""

    def __post_init__(self) -> None:
        self.enabled = [False] * len(self.axes)
        self.limited = [0] * len(self.axes)
        self.kept = kept = self.kept or self.n
        axes = len(self.axes)
        shapes = {"counts": (self.n, axes), "command_permille": (self.n, axes),
                  "law_out": (kept, axes, 5), "statusword": (self.n, axes),
                  "bridged": (self.n, axes), "syncs": (kept,), "sync_time": (self.n,),
                  "scheduled": (self.n,), "compute_s": (self.n,)}
        alloc = self.alloc or (lambda _name, shape, dtype: np.zeros(shape, dtype))
        for name, dtype in DTYPES.items():
            a = alloc(name, shapes[name], dtype)
            # np.zeros maps pages lazily: write them now, so the loop takes no page faults
            # (and the process's memory does not grow through the run as the record fills)
            a.fill(0)
            setattr(self, name, a)

    def timing(self, ts: float, realtime: bool) -> dict:
        """period_error_us, compute_us (p50/p99/p99.9/max), missed cycles and their indices."""
        n = self.cycles
        if n == 0:
            return {}
        comp = self.compute_s[:n] * 1e6
        if realtime:
            err = (self.sync_time[:n] - self.scheduled[:n]) * 1e6
        else:
            err = np.abs(np.diff(self.sync_time[:n])) * 1e6 if n > 1 else np.zeros(1)
        missed = np.flatnonzero((err > 0.5 * ts * 1e6) if realtime else np.zeros(n, bool))
        missed = np.union1d(missed, np.flatnonzero(self.bridged[:n].any(axis=1)))
        wall = self.sync_time[n - 1] - self.sync_time[0] if n > 1 else 0.0

        def pct(a):
            return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
                    "p99_9": float(np.percentile(a, 99.9)), "max": float(np.max(a))}

        return {"clock": "realtime" if realtime else "lockstep",
                ("period_error_us" if realtime else "period_us"): pct(err),
                "compute_us": pct(comp), "cycles": n, "missed_cycles": int(missed.size),
                "missed_cycle_indices": missed[:1000].tolist(),
                "wall_s": float(wall), "speed_vs_realtime": float((n - 1) * ts / wall)
                if wall > 0 else None}
