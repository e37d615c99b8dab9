"""Communication watchdogs, armed only by the master (CiA 301 leaves them off), while the
drive is Operation Enabled and no communication error stands:

- SYNC: none for N x T of wall time, T = 0x1006 (0 = off);
- RPDO: N SYNCs in a row without an RPDO between them (armed by the first RPDO since
  NMT start, so a master that controls by SDO only is not watched; counted in SYNCs so
  that it fires only while SYNC runs and a lost master is reported as SYNC loss);
- RPDO deadline (CiA 301 RPDO event timer, sub 5 of an RPDO's communication parameter,
  ms): that RPDO not received for so long (armed by its first arrival).

N, the tolerance, is our drive's manufacturer object 0x2100 (periods of 0x1006, 0 = off);
a drive from another EDS has its tolerance set by the emulator's command line (it may
use 0x2100 for something else).
"""

from __future__ import annotations

import math

from servohil.protocol import objects as obj
from servohil.protocol.od import Key, OdValues

CYCLE = obj.COMMUNICATION_CYCLE_PERIOD
INDICES = (CYCLE[0], obj.COMMUNICATION_TIMEOUT_PERIODS[0])


class CommunicationWatchdogs:
    def __init__(self, values: OdValues, tolerance_key: Key | None, tolerance: int) -> None:
        self.values = values
        self.tolerance_key = tolerance_key
        """Where N lives in the dictionary (our drive's 0x2100), else None."""
        self.tolerance = tolerance
        """N when `tolerance_key` is None."""
        self.periods = 0
        self.sync_window = 0.0
        self.sync_last = -math.inf
        self.since = 0.0
        self.syncs_without_rpdo = 0
        self.rpdo_seen = False
        self.deadlines: dict[int, float] = {}
        """RPDO COB-ID -> its deadline monitoring time [s] (RPDO sub 5)."""
        self.rpdo_last: dict[int, float] = {}

    def configure(self, now: float) -> None:
        """Read N and T; the SYNC window restarts now."""
        v = self.values
        cycle = v.get_int(*CYCLE) if CYCLE in v else 0
        key = self.tolerance_key
        self.periods = v.get_int(*key) if key is not None and key in v else self.tolerance
        self.sync_window = cycle * 1e-6 * self.periods
        self.since = now
        self.syncs_without_rpdo = 0

    def restart(self, now: float) -> None:
        """After NMT initialisation: nothing seen yet."""
        self.configure(now)
        self.sync_last = -math.inf
        self.rpdo_seen = False
        self.rpdo_last = {}

    def set_rpdo_deadlines(self, deadlines: dict[int, float]) -> None:
        self.deadlines = deadlines
        self.rpdo_last = {c: t for c, t in self.rpdo_last.items() if c in deadlines}

    def sync_deadline(self, armed: bool) -> float:
        """When the SYNC watchdog fires (inf: not armed)."""
        if not armed or self.sync_window <= 0.0:
            return math.inf
        return max(self.sync_last, self.since) + self.sync_window

    def rpdo_deadline(self) -> float:
        return min((t + self.deadlines[c] for c, t in self.rpdo_last.items()), default=math.inf)

    def rpdo_arrived(self, cob_id: int, now: float) -> None:
        self.syncs_without_rpdo = 0
        self.rpdo_seen = True
        if self.deadlines and cob_id in self.deadlines:
            self.rpdo_last[cob_id] = now

    def rpdos_overdue(self, now: float) -> list[int]:
        late = [c for c, t in self.rpdo_last.items() if now >= t + self.deadlines[c]]
        for c in late:
            del self.rpdo_last[c]
        return late

    def sync_without_rpdo(self) -> bool:
        """One SYNC went by without an RPDO: True when that makes N in a row."""
        self.syncs_without_rpdo += 1
        return self.syncs_without_rpdo >= self.periods > 0
