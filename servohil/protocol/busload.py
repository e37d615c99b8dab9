"""Bus load of a cyclic schedule: classic CAN frame lengths with worst-case bit stuffing.

A classic base frame (11-bit identifier) with n data bytes has 47 + 8n bits on the wire
(SOF, arbitration, control, data, CRC, delimiters, ACK, EOF and the 3-bit intermission)
of which the 34 + 8n from SOF to the end of the CRC are stuffed: at worst one stuff bit
per 4 bits after the first, floor((34 + 8n − 1) / 4).  A full 8-byte frame is then 135
bits; the load of a cycle is the sum over its frames divided by bitrate × period.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

DEFAULT_BITRATE = 1_000_000
"""CiA 301's highest bitrate, assumed when neither the bus spec nor --bitrate gives one."""
LOAD_LIMIT = 0.8
"""Above this the controller refuses to run (unless forced): arbitration delays of the
lower-priority frames grow without bound as the load approaches 1."""


def frame_bits(data_bytes: int) -> int:
    """Bits of a classic base frame with ``data_bytes`` data bytes, worst-case stuffing."""
    if not 0 <= data_bytes <= 8:
        raise ValueError(f"a classic CAN frame carries 0..8 data bytes, not {data_bytes}")
    stuffed = 34 + 8 * data_bytes
    return 47 + 8 * data_bytes + (stuffed - 1) // 4


@dataclass(frozen=True)
class BusLoad:
    """The frames of one cycle (data bytes each, with how often per cycle) at a bitrate."""

    frames: tuple[tuple[str, int, float], ...]
    """(what, data bytes, frames per cycle)."""
    period_s: float
    bitrate: int
    bitrate_source: str

    @property
    def bits_per_cycle(self) -> float:
        return sum(frame_bits(n) * rate for _what, n, rate in self.frames)

    @property
    def load(self) -> float:
        """Fraction of the bus time the cycle's frames take."""
        return self.bits_per_cycle / (self.bitrate * self.period_s)

    def as_dict(self) -> dict[str, Any]:
        return {"load": self.load, "bits_per_cycle": self.bits_per_cycle,
                "period_s": self.period_s, "bitrate": self.bitrate,
                "bitrate_source": self.bitrate_source,
                "frames": [{"frame": w, "bytes": n, "per_cycle": r} for w, n, r in self.frames]}

    def line(self) -> str:
        return (f"bus load {100 * self.load:.1f} % of {self.bitrate / 1000:g} kbit/s "
                f"({self.bitrate_source}; {self.bits_per_cycle:.0f} bits per "
                f"{self.period_s * 1e3:g} ms cycle, worst-case bit stuffing)")
