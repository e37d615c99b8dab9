"""Tracking and contour error of a run, the figures every command reports.

Shared by the offline loop (`servohil simulate`) and the bus controller
(`servohil control`), so both report the same numbers the same way.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from servohil.controller.contour import contour_error
from servohil.plant.machine import AXIS_NAMES


@dataclass
class AxisRun:
    t: np.ndarray
    ref: np.ndarray  # rad
    cpr: float  # counts per motor revolution (a drive's may be fractional)
    data: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def ref_counts(self) -> np.ndarray:
        return self.ref * self.cpr / (2 * math.pi)

    @property
    def error_counts(self) -> np.ndarray:
        """Tracking error r − θ_measured in encoder counts (NaN where nothing was measured)."""
        return self.ref_counts - self.data["counts"]


@dataclass
class Run:
    axes: dict[str, AxisRun]
    contour_um: np.ndarray | None
    contour_counts: np.ndarray | None
    um_per_count: dict[str, float] = field(default_factory=dict)
    """Table travel of one count of each axis [µm]: R · 2π / counts per revolution."""

    @classmethod
    def of(cls, axes: dict[str, AxisRun], screw_constant: dict[str, float]) -> Run:
        """Joins the axes: contour error in µm of table travel and in counts (of X)."""
        um = {n: screw_constant[n] * math.tau / a.cpr * 1e6 for n, a in axes.items()}
        if set(axes) != set(AXIS_NAMES):
            return cls(axes, None, None, um)
        x, y = axes["x"], axes["y"]
        to_m = [screw_constant[n] * math.tau / axes[n].cpr for n in AXIS_NAMES]
        meas = np.column_stack([x.data["counts"] * to_m[0], y.data["counts"] * to_m[1]])
        path = np.column_stack([x.ref * screw_constant["x"], y.ref * screw_constant["y"]])
        d_m = np.full(meas.shape[0], np.nan)
        measured = np.isfinite(meas).all(axis=1)
        d_m[measured] = contour_error(meas[measured], path)
        return cls(axes, d_m * 1e6, d_m / to_m[0], um)

    def summary(self) -> dict:
        """RMS and max errors over the cycles that have a measurement."""
        out: dict = {"axes": {}}
        for name, a in self.axes.items():
            e = _measured(a.error_counts)
            rms, peak = float(np.sqrt(np.mean(e**2))), float(np.max(np.abs(e)))
            out["axes"][name] = {"rms_error_counts": rms, "max_error_counts": peak}
            if name in self.um_per_count:
                out["axes"][name]["rms_error_um"] = rms * self.um_per_count[name]
                out["axes"][name]["max_error_um"] = peak * self.um_per_count[name]
        if self.contour_um is not None and self.contour_counts is not None:
            um, counts = _measured(self.contour_um), _measured(self.contour_counts)
            out["contour"] = {"rms_um": float(np.sqrt(np.mean(um**2))),
                              "max_um": float(np.max(um)),
                              "rms_counts": float(np.sqrt(np.mean(counts**2))),
                              "max_counts": float(np.max(counts))}
        return out


def _measured(a: np.ndarray) -> np.ndarray:
    return a[np.isfinite(a)]
