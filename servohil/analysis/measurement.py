"""What the analysis sees: per axis the encoder counts, the torque commands, the reference.

Only what the controller saw: never the emulator's ground truth.  The
command c_k is computed at cycle k from the counts θ_k; on the bus it takes effect at
the next SYNC, so the torque acting during [k, k+1) is u_k = c_{k-d} with d the bus
delay in cycles (1 for synchronous PDOs, `controller.law`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from servohil.errors import ServohilError
from servohil.plant.machine import Machine

if TYPE_CHECKING:
    from servohil.analysis.residual import Signals
    from servohil.controller.tracking import Run


@dataclass
class AxisMeasurement:
    counts: np.ndarray  # encoder counts θ_k (float64: NaN where a cycle is missing)
    command: np.ndarray  # torque command c_k [N m] computed at cycle k
    reference: np.ndarray | None = None  # [rad]
    delay: int = 1  # cycles from command to torque (synchronous PDOs: 1)
    first_cycle: int = 0  # the control cycle of sample 0 (the timing channel's numbering)
    restart: np.ndarray | None = None  # True at the first sample of each segment
    timing: tuple[np.ndarray, np.ndarray] | None = None
    """(cycle lengths, lateness) of a segmented measurement."""

    def __post_init__(self) -> None:
        self.counts = np.asarray(self.counts, dtype=np.float64)
        self.command = np.asarray(self.command, dtype=np.float64)
        if self.counts.shape != self.command.shape or self.counts.ndim != 1:
            raise ServohilError("measurement: counts and command must be 1-D arrays of one "
                                f"length, got {self.counts.shape} and {self.command.shape}")

    @property
    def applied(self) -> np.ndarray:
        """u_k, the torque acting during [k, k+1): c_{k-delay} (zero before the first)."""
        u = np.zeros_like(self.command)
        d = self.delay
        u[d:] = self.command[:u.size - d] if d else self.command
        return u


@dataclass
class Measurement:
    """Arrays per axis, the sample time and the model (the machine description) believed."""

    axes: dict[str, AxisMeasurement]
    ts: float
    model: Machine
    timing: dict[str, np.ndarray] = field(default_factory=dict)
    source: str = "<memory>"
    segments: list[tuple[int, int]] | None = None  # the cycles kept, when segmented

    def __post_init__(self) -> None:
        for name, a in self.axes.items():
            if name not in self.model.axes:
                raise ServohilError(f"{self.model.source}: the model has no axis {name!r} "
                                    "(the log has it)")
            if a.counts.size < 200:
                raise ServohilError(f"{self.source}: axis {name}: {a.counts.size} cycles, "
                                    "the analysis needs at least 200")

    @property
    def n(self) -> int:
        return min(a.counts.size for a in self.axes.values())

    def with_model(self, model: Machine) -> Measurement:
        return Measurement(self.axes, self.ts, model, self.timing, self.source, self.segments)

    def radians(self, name: str) -> np.ndarray:
        return self.axes[name].counts * (2 * math.pi / self.model.axis(name).encoder_counts)

    def cycle_timing(self, name: str) -> tuple[np.ndarray | None, np.ndarray | None]:
        """(length of each cycle [s], lateness of its SYNC [s]) for axis ``name``, from a
        realtime log's timing channel (SYNC sent minus its slot); (None, None) when the
        log has none (lockstep, the offline loop: every cycle is Ts)."""
        own = self.axes[name].timing
        if own is not None:
            return own
        t = self.timing
        if not t or "period_error_us" not in t or "cycle" not in t:
            return None, None
        err = t["period_error_us"]
        if not np.isfinite(err).any():
            return None, None
        a = self.axes[name]
        n = a.counts.size
        late = np.zeros(n)
        pos = t["cycle"].astype(np.int64) - a.first_cycle
        ok = (pos >= 0) & (pos < n) & np.isfinite(err)
        late[pos[ok]] = err[ok] * 1e-6
        have = np.zeros(n, bool)
        have[pos[ok]] = True
        if not have.all():  # cycles without a timing record: the neighbours' lateness
            idx = np.arange(n)
            late[~have] = np.interp(idx[~have], idx[have], late[have]) if have.any() else 0.0
        dt = np.full(n, self.ts)
        dt[:-1] += np.diff(late)
        return dt, late

    def signals(self, name: str, bandwidth: float) -> Signals:
        """The model-independent signals of axis ``name`` (`residual.signals`): the reading
        centred on its count (floor(θ·cpr/2π) reads half a count low on average) and,
        when the log has the SYNCs' timing, moved to the cycle's nominal instant."""
        from servohil.analysis.residual import signals

        a = self.axes[name]
        q = 2 * math.pi / self.model.axis(name).encoder_counts
        theta = self.radians(name) + 0.5 * q
        dt, late = self.cycle_timing(name)
        if late is not None:  # the reading was latched `late` after the nominal instant
            omega = np.gradient(theta, self.ts)
            theta = theta - np.nan_to_num(omega) * late
        return signals(theta, a.applied, self.ts, bandwidth, dt, a.restart)

    def segmented(self, total_s: float, segment_s: float) -> Measurement:
        """The log cut to segments of ``segment_s`` spread evenly over it, ``total_s`` in
        all, joined end to end (each segment's first sample marked as a restart): a long
        log analysed at the cost of a short one."""
        n = self.n
        length = min(n, round(segment_s / self.ts))
        count = max(1, min(math.ceil(total_s / segment_s), n // length))
        starts = np.linspace(0, n - length, count).round().astype(int)
        pick = np.concatenate([np.arange(s, s + length) for s in starts])
        restart = np.zeros(pick.size, bool)
        restart[np.arange(count) * length] = True
        axes = {}
        for name, a in self.axes.items():
            dt, late = self.cycle_timing(name)
            axes[name] = AxisMeasurement(
                a.counts[pick], a.applied[pick],
                None if a.reference is None else a.reference[pick], delay=0,
                restart=restart,
                timing=None if dt is None or late is None else (dt[pick], late[pick]))
        seg = Measurement(axes, self.ts, self.model, {}, self.source)
        seg.segments = [(int(s), int(s) + length) for s in starts]
        return seg

    @classmethod
    def from_run(cls, run: Run, model: Machine, ts: float = 1e-3, delay: int = 1) -> Measurement:
        """From an offline loop (`simulation.simulate`): counts and commands only."""
        axes = {name: AxisMeasurement(a.data["counts"], a.data["command"], a.ref, delay)
                for name, a in run.axes.items()}
        return cls(axes, ts, model, source="simulate")
