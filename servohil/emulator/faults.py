"""Fault injection in the emulator: what a bad bus or a bad drive does to the master.

A plan is built from ``--fault KEY=VALUE`` options; times are SYNC numbers (so lockstep
runs stay deterministic; the random choices use ``seed``):

- ``loss=P``: each TPDO is lost with probability P;
- ``burst=N:K``: from SYNC N on, K SYNCs in a row get no TPDO;
- ``duplicate=P``: a TPDO is sent twice;
- ``corrupt=P``: after a TPDO, a malformed frame (wrong DLC, unknown COB-ID or garbage)
  goes out too;
- ``sync_loss=N``: from SYNC N on, the drives never see SYNC again;
- ``reset=N``: at SYNC N the first drive resets itself (NMT reset node: boot-up, Switch
  On Disabled, torque off);
- ``fault=N``: at SYNC N the first drive faults (EMCY 0x2310 over-current, Fault);
- ``latency=MEAN_US[:JITTER_US]``: every TPDO is held back by MEAN_US plus a jitter drawn
  uniformly from ±JITTER_US (never below zero) before it goes out; a drive's TPDOs never
  overtake each other (a CAN controller sends one COB-ID's frames in order), the two
  drives' may.  The emulator goes on serving SYNC, RPDO and SDO meanwhile: the held
  frames wait in a queue its receive loop sends from when due (a timer like the
  heartbeat's).  The delay is wall time in both clocks.  In realtime a TPDO later than
  the controller's wait (0.9 of a cycle) misses its cycle: bridged, counted late, or
  taken as the next cycle's answer, as on a slow bus.  In lockstep the controller waits
  up to 0.5 s for every TPDO of a cycle, so a delay well below that only slows the run
  and may swap the order the drives' TPDOs arrive in: the trajectory is the unfaulted
  one, bit for bit.  A standing condition: recorded once per drive, at its first
  delayed TPDO (the summary counts them and measures the delays);
- ``reorder=P``: with probability P a SYNC's TPDOs go out in reversed order (with two
  drives: swapped; each with whatever duplicate or garbage follows it); with one drive
  there is nothing to reorder.  The controller takes them by COB-ID;
- ``seed=S``.

The random choices come from one generator seeded with ``seed``, drawn in SYNC order, so
a lockstep run injects the same faults on the same SYNCs every time.  Each injection is
an event of the drive it concerns, so the log holds it.
"""

from __future__ import annotations

import functools
import random
from dataclasses import dataclass
from typing import TYPE_CHECKING

from servohil.errors import ServohilError

if TYPE_CHECKING:
    import can

KEYS = ("loss", "burst", "duplicate", "corrupt", "sync_loss", "reset", "fault", "latency",
        "reorder", "seed")
PROBABILITIES = ("loss", "duplicate", "corrupt", "reorder")
MAX_LATENCY_US = 1_000_000.0
"""Longest mean + jitter: a TPDO held back for more than a second is a lost one (use loss)."""


@dataclass
class FaultPlan:
    loss: float = 0.0
    burst: tuple[int, int] | None = None
    duplicate: float = 0.0
    corrupt: float = 0.0
    sync_loss: int | None = None
    reset: int | None = None
    fault: int | None = None
    latency: tuple[float, float] | None = None  # (mean, jitter) [µs]
    reorder: float = 0.0
    seed: int = 1

    def __post_init__(self) -> None:
        self.rng = random.Random(self.seed)

    @functools.cached_property
    def active(self) -> bool:
        """Any fault planned (asked at every SYNC: computed once)."""
        return self != FaultPlan(seed=self.seed)

    def sync_lost(self, sync: int) -> bool:
        return self.sync_loss is not None and sync >= self.sync_loss

    def tpdo_lost(self, sync: int) -> str | None:
        """Why this SYNC's TPDO is lost, or None."""
        if self.burst is not None and self.burst[0] <= sync < self.burst[0] + self.burst[1]:
            return "burst loss"
        if self.loss and self.rng.random() < self.loss:
            return "random loss"
        return None

    def duplicated(self) -> bool:
        return bool(self.duplicate) and self.rng.random() < self.duplicate

    def tpdo_delay(self) -> float:
        """How long to hold the next TPDO back [s]: mean + uniform ±jitter, at least 0."""
        if self.latency is None:
            return 0.0
        mean, jitter = self.latency
        if jitter:
            mean += self.rng.uniform(-jitter, jitter)
        return max(0.0, mean) * 1e-6

    def reordered(self) -> bool:
        return bool(self.reorder) and self.rng.random() < self.reorder

    def garbage(self, tpdo: can.Message) -> can.Message | None:
        """A malformed frame to send after ``tpdo``, or None."""
        if not self.corrupt or self.rng.random() >= self.corrupt:
            return None
        import can  # here: `servohil run` checks the faults asked for before python-can loads

        kind = self.rng.randrange(3)
        if kind == 0:  # the TPDO's COB-ID with a length its mapping cannot have
            return can.Message(arbitration_id=tpdo.arbitration_id, is_extended_id=False,
                               data=self.rng.randbytes(self.rng.choice((1, 3, 5))))
        if kind == 1:  # a COB-ID nobody uses
            return can.Message(arbitration_id=0x3F0 + self.rng.randrange(8),
                               is_extended_id=False, data=self.rng.randbytes(8))
        return can.Message(arbitration_id=0x580 + (tpdo.arbitration_id & 0x7F),
                           is_extended_id=False, data=self.rng.randbytes(3))  # short SDO


def parse(specs: list[str] | None) -> FaultPlan:
    """``["loss=0.01", "burst=500:20", ...]`` → plan; one-line error for a bad spec."""
    values: dict = {}
    for spec in specs or []:
        key, sep, value = spec.partition("=")
        key = key.strip()
        if not sep or key not in KEYS:
            raise ServohilError(f"--fault {spec!r}: expected KEY=VALUE with KEY one of "
                                f"{', '.join(KEYS)}")
        try:
            if key in PROBABILITIES:
                v: object = float(value)
                if not 0.0 <= v <= 1.0:  # type: ignore[operator]
                    raise ValueError
            elif key == "latency":
                mean_s, _, jitter_s = value.partition(":")
                mean, jitter = float(mean_s), float(jitter_s) if jitter_s else 0.0
                if not (mean >= 0.0 and jitter >= 0.0 and mean + jitter <= MAX_LATENCY_US):
                    raise ValueError  # (NaN fails the comparisons too)
                v = (mean, jitter)
            elif key == "burst":
                start, _, count = value.partition(":")
                v = (int(start), int(count))
                if v[0] < 1 or v[1] < 1:
                    raise ValueError
            else:
                v = int(value)
                if v < (0 if key == "seed" else 1):
                    raise ValueError
        except ValueError:
            want = {"burst": "SYNC:COUNT, both >= 1", "seed": "an integer",
                    "latency": f"MEAN_US[:JITTER_US], both >= 0, together <= "
                               f"{MAX_LATENCY_US:.0f}"}.get(
                key, "a probability 0..1" if key in PROBABILITIES else "a SYNC number >= 1")
            raise ServohilError(f"--fault {spec!r}: {key} must be {want}") from None
        values[key] = v
    return FaultPlan(**values)
