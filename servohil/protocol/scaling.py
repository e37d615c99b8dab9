"""CiA 402 units on the bus and the SI units of the plant and the control law, in one place.

Torque: 0x6071/0x6072/0x6077/0x60E0/0x60E1 are in per mille of the motor's rated torque
0x6076, which is in mN m (CiA 402 6.9).  Position: 0x6064 is in the drive's position
units; `counts_per_revolution` derives how many of them make one motor revolution from
the encoder resolution 0x608F and, where the drive has them, the gear ratio 0x6091 and
feed constant 0x6092 (or the position factor 0x6093 of older drives).

Polarity: an `AxisScale` carries the axis' sign, +1 or −1 (a model file's
``polarity = -1``: the drive's positive direction is the axis' negative one).  It
inverts position and torque together, so the loop's sign is unchanged.  The drive's own
0x607E is not modelled here: CiA 402 defines its position and velocity bits, not what
they do to a torque command, so the master sets it to 0 (see `controller.master`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from fractions import Fraction

PER_MILLE = 1000.0
MNM_PER_NM = 1000.0
PERMILLE_MAX = 0xFFFF  # UNSIGNED16 of 0x6072, 0x60E0, 0x60E1

POLARITY_POSITION = 0x80
"""0x607E bit 7: position demand and actual values multiplied by −1."""
POLARITY_VELOCITY = 0x40
"""0x607E bit 6: velocity demand and actual values multiplied by −1."""


def rated_torque_nm(object_6076: int) -> float:
    """0x6076 [mN m] in N m."""
    return object_6076 / MNM_PER_NM


def object_6076(rated_nm: float) -> int:
    """A rated torque [N m] as 0x6076 [mN m]."""
    return round(rated_nm * MNM_PER_NM)


def quantum_nm(rated_nm: float) -> float:
    """One per-mille step of the rated torque [N m]: the resolution of torque on the bus."""
    return rated_nm / PER_MILLE


def permille_within(limit_nm: float, rated_nm: float) -> int:
    """The largest per-mille value whose torque does not exceed ``limit_nm`` (≥ 0), as the
    control law's quantiser clamps (`controller.law`), capped at UNSIGNED16."""
    return min(PERMILLE_MAX, max(0, math.floor(limit_nm / quantum_nm(rated_nm))))


def counts_per_revolution(encoder: tuple[int, int] | None = None,
                          gear: tuple[int, int] | None = None,
                          feed: tuple[int, int] | None = None,
                          factor: tuple[int, int] | None = None) -> Fraction:
    """0x6064 units per motor revolution, exactly; ValueError (one line) if they cannot be
    known.

    ``encoder`` = 0x608F (increments, motor revolutions); ``gear`` = 0x6091 (motor
    revolutions, shaft revolutions); ``feed`` = 0x6092 (feed, shaft revolutions);
    ``factor`` = 0x6093 (numerator, divisor); each None where the drive lacks it.
    CiA 402: position factor = encoder resolution × gear ratio / feed constant, and
    position units = increments / position factor.  So with a feed constant the units per
    motor revolution are feed per shaft revolution / gear ratio (0x608F cancels); with
    0x6093 they are increments per revolution / factor; with neither, increments.
    """
    def ratio(pair: tuple[int, int], what: str) -> Fraction:
        if pair[0] <= 0 or pair[1] <= 0:
            raise ValueError(f"{what} = {pair[0]}/{pair[1]}: both must be > 0")
        return Fraction(pair[0], pair[1])

    gear_ratio = ratio(gear, "gear ratio 0x6091") if gear is not None else Fraction(1)
    if factor is not None:
        if encoder is None:
            raise ValueError("position factor 0x6093 without encoder resolution 0x608F")
        return ratio(encoder, "encoder resolution 0x608F") / ratio(factor, "position factor "
                                                                   "0x6093")
    if feed is not None:
        return ratio(feed, "feed constant 0x6092") / gear_ratio
    if encoder is None:
        raise ValueError("no encoder resolution 0x608F (nor feed constant 0x6092)")
    return ratio(encoder, "encoder resolution 0x608F")


@dataclass(frozen=True)
class AxisScale:
    """One axis' conversions between the drive's units and the law's (rad, N m)."""

    counts_per_rev: float
    """0x6064 units per motor revolution."""
    rated_nm: float
    """0x6076 in N m."""
    polarity: int = 1
    """+1, or −1 where the drive's positive direction is the axis' negative one."""

    def __post_init__(self) -> None:
        if self.polarity not in (1, -1):
            raise ValueError(f"polarity must be 1 or -1, got {self.polarity}")
        if not self.counts_per_rev > 0:
            raise ValueError(f"counts per revolution must be > 0, got {self.counts_per_rev}")

    @property
    def quantum(self) -> float:
        """N m per per-mille step."""
        return quantum_nm(self.rated_nm)

    def rad(self, counts: int) -> float:
        """0x6064 → motor angle [rad]."""
        return (self.polarity * counts) * math.tau / self.counts_per_rev

    def counts(self, rad: float) -> float:
        """Motor angle [rad] → 0x6064 units (unrounded)."""
        return self.polarity * rad * self.counts_per_rev / math.tau

    def permille(self, torque_nm: float) -> int:
        """Torque [N m] → 0x6071 [per mille of 0x6076], rounded to the nearest step."""
        return round(self.polarity * torque_nm / self.quantum)

    def nm(self, permille: int) -> float:
        """0x6071/0x6077 [per mille] → torque on the axis [N m]."""
        return self.polarity * permille * self.quantum
