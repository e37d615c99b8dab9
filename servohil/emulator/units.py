"""The drive's units: what the motor's encoder reads, in the position, velocity and torque
units its object dictionary says it reports in (CiA 402-2 factor group).

The plant stays in SI (rad, rad/s, N m).  The motor's physical encoder (the plant file's
``encoder_counts`` per revolution) quantises the angle; the drive converts that reading:

- position 0x6064 in position units (CiA 402: position factor = encoder resolution x
  gear ratio / feed constant, units = increments / factor): with the old position
  factor 0x6093 (DSP 402 v2), increments x divisor / numerator; else with a feed
  constant 0x6092 (feed per shaft revolution), revolutions x feed / gear ratio 0x6091
  (motor revolutions per shaft revolution, 1 without one); else increments, at the
  encoder resolution 0x608F (increments per motor revolution): the units per revolution
  the master derives too (`protocol.scaling.counts_per_revolution`).  The conversion is exact
  (integer arithmetic, rounded down), so a drive whose 0x608F is the encoder's own
  resolution reports the encoder's counts unchanged;
- 0x6063 (position actual internal value, where present) in increments of 0x608F;
- velocity 0x606C in position units per second;
- polarity 0x607E: bit 7 negates positions, bit 6 velocities; torques (0x6071, 0x6077)
  take the position's sign, so that positive torque drives the reported position
  positive, as a torque-mode master needs (CiA 402 names no torque polarity bit);
- torque in per mille of the rated torque 0x6076 (mN m).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from fractions import Fraction

from servohil.protocol import scaling
from servohil.protocol.od import OdValues

ENCODER_RESOLUTION = 0x608F
GEAR_RATIO = 0x6091
FEED_CONSTANT = 0x6092
POSITION_FACTOR = 0x6093
POLARITY = (0x607E, 0)
POSITION_POLARITY_BIT = 1 << 7
VELOCITY_POLARITY_BIT = 1 << 6
_I32 = 1 << 31
FACTOR_INDICES = (ENCODER_RESOLUTION, GEAR_RATIO, FEED_CONSTANT, POSITION_FACTOR, POLARITY[0])
"""Objects whose values change the units (a write to one of them reloads `DriveUnits`)."""


def _pair(values: OdValues, index: int) -> tuple[int, int] | None:
    """(sub 1, sub 2) of a factor object, None when absent or a zero in it (a drive takes
    no factor it cannot use)."""
    if (index, 1) not in values or (index, 2) not in values:
        return None
    num, den = values.get(index, 1), values.get(index, 2)
    if not isinstance(num, int) or not isinstance(den, int) or num <= 0 or den <= 0:
        return None
    return num, den


@dataclass(frozen=True)
class DriveUnits:
    """Converts the plant's readings to what the drive reports (see the module)."""

    encoder_counts: int
    """The physical encoder's counts per motor revolution (the plant's)."""
    units_per_rev: Fraction
    """Position units per motor revolution."""
    increments_per_rev: Fraction
    """0x608F: increments per motor revolution (0x6063)."""
    position_sign: int = 1
    velocity_sign: int = 1

    @classmethod
    def from_values(cls, values: OdValues, encoder_counts: int) -> DriveUnits:
        encoder = _pair(values, ENCODER_RESOLUTION) or (encoder_counts, 1)
        units = scaling.counts_per_revolution(encoder, _pair(values, GEAR_RATIO),
                                              _pair(values, FEED_CONSTANT),
                                              _pair(values, POSITION_FACTOR))
        increments = Fraction(*encoder)
        polarity = values.get(*POLARITY) if POLARITY in values else 0
        polarity = polarity if isinstance(polarity, int) else 0
        return cls(encoder_counts, units, increments,
                   -1 if polarity & POSITION_POLARITY_BIT else 1,
                   -1 if polarity & VELOCITY_POLARITY_BIT else 1)

    def __post_init__(self) -> None:
        scale = self.units_per_rev / self.encoder_counts
        object.__setattr__(self, "_num", scale.numerator)
        object.__setattr__(self, "_den", scale.denominator)
        inc = self.increments_per_rev / self.encoder_counts
        object.__setattr__(self, "_inc", (inc.numerator, inc.denominator))
        object.__setattr__(self, "_velocity", float(self.units_per_rev) * self.velocity_sign)

    def position(self, counts: int) -> int:
        """Position units of an encoder reading (exact, rounded down before the sign)."""
        num, den = self._num, self._den  # type: ignore[attr-defined]
        units = counts if num == den == 1 else (counts * num) // den
        return units if self.position_sign > 0 else -units

    def increments(self, counts: int) -> int:
        """0x6063: increments of 0x608F of an encoder reading (exact, rounded down)."""
        num, den = self._inc  # type: ignore[attr-defined]
        return (counts * num) // den * self.position_sign

    def velocity(self, omega: float) -> int:
        """Velocity units (position units per second) of a shaft speed [rad/s]."""
        # a float first: arithmetic on a numpy scalar (a plant state's entry) is much slower
        return round(float(omega) * self._velocity / math.tau)  # type: ignore[attr-defined]

    @property
    def torque_sign(self) -> int:
        return self.position_sign


def torque_nm(permille: int, rated_mnm: int) -> float:
    """N m of a torque in per mille of the rated torque 0x6076 (mN m), with the quantum
    the controller and the offline loop use, so that they agree bit for bit."""
    return permille * scaling.quantum_nm(scaling.rated_torque_nm(rated_mnm))


def wrap_i32(value: int) -> int:
    """Two's-complement wrap into INTEGER32, as a multi-turn position counter rolls over."""
    return ((value + _I32) & 0xFFFF_FFFF) - _I32


def clamp_i32(value: int) -> int:
    return max(-_I32, min(_I32 - 1, value))
