"""Position references for both axes: the seed's sines, a circle, or a CSV of t, x, y [rad].

A reference gives position and velocity at any time (velocity feeds the PTC state
reference x_d = [r, ṙ]).  Beyond a CSV's last row the position is held.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from servohil.errors import ServohilError

NAMES = ("paper1", "paper2", "circle")


@dataclass(frozen=True)
class Reference:
    name: str

    def at(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(position, velocity) of shape (len(t), 2): columns X, Y."""
        raise NotImplementedError


@dataclass(frozen=True)
class Sine(Reference):
    """r(t) = A·sin(ωt) on both axes: paper1 A = π/10, paper2 A = π/100, ω = π/15 rad/s."""

    amplitude: float = math.pi / 10
    omega: float = math.pi / 15

    def at(self, t):
        s = self.amplitude * np.sin(self.omega * t)
        c = self.amplitude * self.omega * np.cos(self.omega * t)
        return np.column_stack([s, s]), np.column_stack([c, c])


@dataclass(frozen=True)
class Circle(Reference):
    """X = A·sin(ωt), Y = A·(1 − cos ωt): a circle of radius A through the start point."""

    amplitude: float = math.pi / 10
    omega: float = math.pi / 15

    def at(self, t):
        a, w = self.amplitude, self.omega
        pos = np.column_stack([a * np.sin(w * t), a * (1.0 - np.cos(w * t))])
        vel = np.column_stack([a * w * np.cos(w * t), a * w * np.sin(w * t)])
        return pos, vel


@dataclass(frozen=True)
class Table(Reference):
    """A CSV path, interpolated by a cubic spline (so the velocity is continuous)."""

    t: np.ndarray
    xy: np.ndarray

    def at(self, t):
        from scipy.interpolate import CubicSpline  # a large import, for CSV references only

        tc = np.clip(t, self.t[0], self.t[-1])
        spline = CubicSpline(self.t, self.xy, axis=0)
        vel = spline(tc, 1)
        vel[(t < self.t[0]) | (t > self.t[-1])] = 0.0
        return spline(tc), vel


def load_csv(path: str) -> Table:
    """Read ``t, x, y`` rows (a header line is allowed); one-line errors for bad content."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ServohilError(f"{path}: cannot read reference: {exc}") from None
    rows: list[list[float]] = []
    for n, row in enumerate(csv.reader(text.splitlines()), start=1):
        if not row or all(not c.strip() for c in row) or row[0].lstrip().startswith("#"):
            continue
        try:
            vals = [float(c) for c in row]
        except ValueError:
            if not rows and n == 1:
                continue  # header
            raise ServohilError(
                f"{path}: line {n}: expected numbers t, x, y, got {row!r}") from None
        if len(vals) != 3:
            raise ServohilError(f"{path}: line {n}: expected 3 columns t, x, y, got {len(vals)}")
        if not all(math.isfinite(v) for v in vals):
            raise ServohilError(f"{path}: line {n}: values must be finite")
        rows.append(vals)
    if len(rows) < 2:
        raise ServohilError(f"{path}: a reference needs at least 2 rows of t, x, y")
    a = np.array(rows)
    bad = np.flatnonzero(np.diff(a[:, 0]) <= 0)
    if bad.size:
        raise ServohilError(f"{path}: time must increase strictly (row {bad[0] + 2} of the data)")
    return Table(name=p.name, t=a[:, 0], xy=a[:, 1:])


def get(spec: str) -> Reference:
    """A reference by name (paper1, paper2, circle) or a CSV path."""
    if spec == "paper1":
        return Sine(name=spec)
    if spec == "paper2":
        return Sine(name=spec, amplitude=math.pi / 100)
    if spec == "circle":
        return Circle(name=spec)
    if spec.lower().endswith(".csv") or Path(spec).is_file():
        if not Path(spec).is_file():
            raise ServohilError(f"{spec}: no such reference file")
        return load_csv(spec)
    raise ServohilError(f"unknown reference {spec!r} (expected {', '.join(NAMES)} or a CSV file)")
