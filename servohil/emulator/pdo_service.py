"""The node's PDO producer and consumer: every RPDO and TPDO its dictionary defines, each
as its communication parameter says (CiA 301).

TPDOs, while NMT operational:

- transmission type 1-240: at every n-th SYNC (the first at the n-th SYNC after NMT
  start, or, with a SYNC start value (sub 6) and a SYNC counter, at the SYNC whose
  counter equals it);
- 0 (synchronous acyclic): at a SYNC, when its data changed since it was last sent;
- 254, 255 (event-driven): as soon as its data changes, at most once per inhibit time
  (sub 3, 100 µs; a change within it goes out when it ends), and at least once per event
  timer (sub 5, ms) where one is set.

RPDOs: types 0-240 act at the next SYNC (what arrived since the last SYNC, the latest
value of each object), 254 and 255 on arrival.  A PDO whose mapping is inconsistent is
off (the reason is an event).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import can

from servohil.protocol.od import Key, OdValues
from servohil.protocol.pdo import (
    MAX_SYNCHRONOUS_TRANSMISSION_TYPE,
    SYNCHRONOUS_ACYCLIC,
    Direction,
    PdoChannel,
    PdoLayout,
    PdoTiming,
    channels,
)

from .events import EventLog
from .node import Outbox


@dataclass
class Tpdo:
    layout: PdoLayout
    timing: PdoTiming
    syncs: int = 0
    started: bool = True
    """False until the SYNC counter reaches the start value (sub 6)."""
    sent: bytes | None = None
    """The data last sent (types 0, 254, 255)."""
    sent_at: float = -math.inf


@dataclass
class Rpdo:
    layout: PdoLayout
    timing: PdoTiming
    synchronous: bool = field(init=False)

    def __post_init__(self) -> None:
        self.synchronous = self.timing.transmission_type <= MAX_SYNCHRONOUS_TRANSMISSION_TYPE


class PdoService:
    def __init__(self, values: OdValues, events: EventLog, outbox: Outbox) -> None:
        self.values = values
        self.events = events
        self.outbox = outbox
        self.channels = channels(values.od)
        self.rpdos: dict[int, Rpdo] = {}
        """Valid RPDOs by COB-ID."""
        self.sync_tpdos: list[Tpdo] = []
        self.event_tpdos: list[Tpdo] = []
        self.produced: set[int] = set()
        """COB-IDs of every TPDO (valid or not: a multicast bus may loop one back)."""
        self.pending: dict[Key, int | float] | None = None
        """Synchronous RPDO data received since the last SYNC."""
        self.configure(0.0)

    def configure(self, now: float) -> None:
        """Read every PDO's parameters (after a reset or a write to one of them)."""
        self.rpdos, self.sync_tpdos, self.event_tpdos, self.produced = {}, [], [], set()
        for channel in self.channels:
            layout = self._layout(channel, now)
            if layout is None:
                continue
            timing = PdoTiming.from_values(self.values, channel)
            if channel.direction is Direction.TRANSMIT:
                self.produced.add(layout.cob_id)
                if layout.valid:
                    tpdo = Tpdo(layout, timing)
                    (self.event_tpdos if timing.event_driven else self.sync_tpdos).append(tpdo)
            elif layout.valid:
                self.rpdos[layout.cob_id] = Rpdo(layout, timing)
        self.restart()

    def _layout(self, channel: PdoChannel, now: float) -> PdoLayout | None:
        try:
            return PdoLayout.from_values(self.values, channel)
        except ValueError as exc:
            self.events.record(now, "pdo_off", str(exc))
            return None

    def restart(self) -> None:
        """Entering NMT operational: the SYNC counts and the last data sent start over."""
        for tpdo in (*self.sync_tpdos, *self.event_tpdos):
            tpdo.syncs = 0
            tpdo.started = tpdo.timing.sync_start == 0
            tpdo.sent = None
            tpdo.sent_at = -math.inf
        self.pending = None

    def rpdo_deadlines(self) -> dict[int, float]:
        """COB-ID -> deadline monitoring time of the RPDOs with an event timer."""
        return {c: r.timing.event_timer_s for c, r in self.rpdos.items()
                if r.timing.event_timer_s > 0}

    # --- TPDO ------------------------------------------------------------------------

    def _message(self, layout: PdoLayout) -> can.Message:
        get = self.values.get
        return layout.encode_values([get(*key) for key in layout.keys])  # type: ignore[misc]

    def on_sync(self, counter: int | None) -> None:
        """The synchronous TPDOs due at this SYNC."""
        for tpdo in self.sync_tpdos:
            kind = tpdo.timing.transmission_type
            if kind == SYNCHRONOUS_ACYCLIC:
                msg = self._message(tpdo.layout)
                if msg.data == tpdo.sent:
                    continue
                tpdo.sent = bytes(msg.data)
                self.outbox.add("tpdo", msg)
                continue
            if not tpdo.started:
                if counter is None or counter != tpdo.timing.sync_start:
                    continue
                tpdo.started = True
                tpdo.syncs = kind - 1
            tpdo.syncs += 1
            if tpdo.syncs < kind:
                continue
            tpdo.syncs = 0
            self.outbox.add("tpdo", self._message(tpdo.layout))

    def on_change(self, now: float) -> None:
        """The event-driven TPDOs whose data changed (or whose event timer ran out)."""
        for tpdo in self.event_tpdos:
            if now < tpdo.sent_at + tpdo.timing.inhibit_s:
                continue
            msg = self._message(tpdo.layout)
            timer = tpdo.timing.event_timer_s
            if msg.data != tpdo.sent or (timer > 0 and now >= tpdo.sent_at + timer):
                tpdo.sent = bytes(msg.data)
                tpdo.sent_at = now
                self.outbox.add("tpdo", msg)

    def deadline(self) -> float:
        """The next inhibit-time end or event-timer expiry of an event-driven TPDO."""
        t = math.inf
        for tpdo in self.event_tpdos:
            timing = tpdo.timing
            if timing.inhibit_s > 0:
                t = min(t, tpdo.sent_at + timing.inhibit_s)
            if timing.event_timer_s > 0:
                t = min(t, tpdo.sent_at + timing.event_timer_s)
        return t

    # --- RPDO ------------------------------------------------------------------------

    def consumed_cob_ids(self) -> set[int]:
        return set(self.rpdos)

    def receive(self, rpdo: Rpdo, msg: can.Message) -> dict[Key, int | float] | None:
        """Decode an RPDO (FrameError if malformed): its data to act on now (event-driven),
        or None when it waits for the next SYNC."""
        fields = rpdo.layout.decode(msg)
        if not rpdo.synchronous:
            return fields
        if self.pending is None:
            self.pending = fields
        else:
            self.pending.update(fields)
        return None

    def take_pending(self) -> dict[Key, int | float] | None:
        fields, self.pending = self.pending, None
        return fields

