"""What the analysis sees: per axis the encoder counts, the torque commands, the reference.

Only what the controller saw (issue 5): never the emulator's ground truth.  The
command c_k is computed at cycle k from the counts θ_k; on the bus it takes effect at
the next SYNC, so the torque acting during [k, k+1) is u_k = c_{k-d} with d the bus
delay in cycles (1 for synchronous PDOs, `controller.law`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from servohil.errors import ServohilError
from servohil.plant.machine import Machine


@dataclass
class AxisMeasurement:
    counts: np.ndarray  # encoder counts θ_k (float64: NaN where a cycle is missing)
    command: np.ndarray  # torque command c_k [N m] computed at cycle k
    reference: np.ndarray | None = None  # [rad]
    delay: int = 1  # cycles from command to torque (synchronous PDOs: 1)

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
        return Measurement(self.axes, self.ts, model, self.timing, self.source)

    def radians(self, name: str) -> np.ndarray:
        return self.axes[name].counts * (2 * math.pi / self.model.axis(name).encoder_counts)

    @classmethod
    def from_run(cls, run, model: Machine, ts: float = 1e-3, delay: int = 1) -> Measurement:
        """From an offline loop (`simulation.simulate`): counts and commands only."""
        axes = {name: AxisMeasurement(a.data["counts"], a.data["command"], a.ref, delay)
                for name, a in run.axes.items()}
        return cls(axes, ts, model, source="simulate")
