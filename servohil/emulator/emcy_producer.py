"""The node's CiA 301 EMCY producer and error state: the error register 0x1001, the CiA 402
error code 0x603F, the pre-defined error field 0x1003 (where the dictionary has them), and
the EMCY frames on the COB-ID of 0x1014 (0x80 + node id without one; none while its
bit 31 is set).
"""

from __future__ import annotations

import can

from servohil.protocol.emcy import EmcyCode, encode_emcy
from servohil.protocol.od import OdValues
from servohil.protocol.pdo import COB_ID_NOT_VALID
from servohil.protocol.sdo_abort import AbortCode

from .events import EventLog
from .node import NmtSlave, Outbox

ERROR_REGISTER = (0x1001, 0)
ERROR_FIELD = 0x1003
COB_ID_EMCY = (0x1014, 0)
ERROR_CODE = (0x603F, 0)
INDICES = (ERROR_FIELD, COB_ID_EMCY[0])


class EmcyProducer:
    """Errors raised and cleared, EMCYs sent (not while initialising or NMT stopped)."""

    def __init__(self, values: OdValues, node_id: int, events: EventLog, nmt: NmtSlave,
                 outbox: Outbox) -> None:
        self.values = values
        self.node_id = node_id
        self.events = events
        self.nmt = nmt
        self.outbox = outbox
        self._history = sorted(s for (i, s) in values.od if i == ERROR_FIELD and s > 0)
        self.configure()

    def configure(self) -> None:
        """Read the EMCY COB-ID (after a reset or a write of 0x1014)."""
        v = self.values
        raw = v.get_int(*COB_ID_EMCY) if COB_ID_EMCY in v else 0x80 + self.node_id
        self.cob_id: int | None = None if raw & COB_ID_NOT_VALID else raw & 0x7FF
        self.standing = self._standing()
        """An error stands (0x1001 or 0x603F nonzero)."""

    def produced_cob_ids(self) -> set[int]:
        return set() if self.cob_id is None else {self.cob_id}

    @property
    def register(self) -> int:
        v = self.values
        return v.get_int(*ERROR_REGISTER) if ERROR_REGISTER in v else 0

    def _standing(self) -> bool:
        v = self.values
        return bool(self.register or (ERROR_CODE in v and v.get_int(*ERROR_CODE)))

    def send(self, now: float, code: int, register: int) -> None:
        """One EMCY frame (logged)."""
        if not self.nmt.serves_sdo or self.cob_id is None:
            return
        msg: can.Message = encode_emcy(self.node_id, code, register)
        msg.arbitration_id = self.cob_id
        self.outbox.add("emcy", msg)
        self.events.record_emcy(now, int(code))

    def raise_error(self, now: float, code: int, register: int) -> None:
        """An error occurred: 0x603F, 0x1001, 0x1003 updated, then its EMCY."""
        v = self.values
        if ERROR_CODE in v:
            v.set(*ERROR_CODE, int(code))
        if ERROR_REGISTER in v:
            v.set(*ERROR_REGISTER, int(register))
        if self._history:
            newest = int(code) & 0xFFFF
            subs = self._history
            entries = [v.get_int(ERROR_FIELD, s) for s in subs]
            count = min(v.get_int(ERROR_FIELD, 0) + 1, len(subs))
            for sub, value in zip(subs, [newest, *entries[:-1]], strict=True):
                v.put((ERROR_FIELD, sub), value)
            v.put((ERROR_FIELD, 0), count)
        self.standing = self._standing()
        self.send(now, code, register)

    def clear(self, now: float) -> None:
        """Error reset: 0x603F and 0x1001 to 0 and EMCY 0x0000, if an error stood."""
        if not self.standing:
            return
        v = self.values
        if ERROR_CODE in v:
            v.set(*ERROR_CODE, 0)
        if ERROR_REGISTER in v:
            v.set(*ERROR_REGISTER, 0)
        self.standing = False
        self.send(now, EmcyCode.NO_ERROR, 0)

    def refuse(self, index: int, subindex: int, value: object) -> AbortCode | None:
        """CiA 301: the error field's sub 0 may only be written 0 (clear the history)."""
        if index == ERROR_FIELD and subindex == 0 and value != 0:
            return AbortCode.VALUE_RANGE_EXCEEDED
        return None

    def written(self, index: int, subindex: int) -> None:
        if index == ERROR_FIELD and subindex == 0:
            for sub in self._history:
                self.values.put((ERROR_FIELD, sub), 0)
        elif index == COB_ID_EMCY[0]:
            self.configure()
