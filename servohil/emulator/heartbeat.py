"""CiA 301 heartbeat: the producer (0x1017, ms) and the consumer (0x1016, one sub-index
per watched node: node id << 16 | timeout in ms; armed by the producer's first
heartbeat, re-armed by the next after a timeout)."""

from __future__ import annotations

import math

from servohil.protocol import objects as obj
from servohil.protocol.frames import HEARTBEAT_BASE, encode_heartbeat
from servohil.protocol.od import OdValues

from .node import NmtSlave, Outbox

PRODUCER = obj.PRODUCER_HEARTBEAT_TIME
CONSUMER = obj.CONSUMER_HEARTBEAT_TIME[0]


class HeartbeatProducer:
    def __init__(self, values: OdValues, node_id: int, nmt: NmtSlave, outbox: Outbox) -> None:
        self.values, self.node_id, self.nmt, self.outbox = values, node_id, nmt, outbox
        self.next = math.inf
        self.period = 0.0

    def configure(self, now: float) -> None:
        """Read 0x1017: the first heartbeat one period from now (0 or absent: none)."""
        ms = self.values.get_int(*PRODUCER) if PRODUCER in self.values else 0
        self.period = ms / 1000.0
        self.next = now + self.period if ms else math.inf

    def poll(self, now: float) -> None:
        if now >= self.next and self.nmt.state is not None:
            self.outbox.add("heartbeat", encode_heartbeat(self.node_id, self.nmt.state))
            self.next = max(self.next + self.period, now)


class HeartbeatConsumer:
    def __init__(self, values: OdValues) -> None:
        self.values = values
        self.timeouts: dict[int, float] = {}
        """Watched node id -> heartbeat timeout [s]."""
        self.last: dict[int, float] = {}
        """Watched node id -> time of its last heartbeat, while armed."""

    def configure(self) -> None:
        """Read 0x1016 (every sub-index; node 0 or time 0 is unused); disarm."""
        self.timeouts = {}
        for sub in self.values.od.subindices(CONSUMER):
            if sub == 0:
                continue
            value = self.values.get(CONSUMER, sub)
            if isinstance(value, int):
                producer, ms = obj.split_consumer_heartbeat_entry(value)
                if producer and ms:
                    self.timeouts[producer] = ms / 1000.0
        self.last = {}

    def cob_ids(self) -> set[int]:
        return {HEARTBEAT_BASE + producer for producer in self.timeouts}

    def heard(self, producer: int, now: float) -> bool:
        """A heartbeat of `producer` arrived; True when it arms the watch."""
        if producer not in self.timeouts:
            return False
        armed = producer not in self.last
        self.last[producer] = now
        return armed

    def deadline(self) -> float:
        return min((t + self.timeouts[p] for p, t in self.last.items()), default=math.inf)

    def expired(self, now: float) -> list[int]:
        """The producers whose heartbeat is overdue (disarmed until heard again)."""
        late = [p for p, t in self.last.items() if now >= t + self.timeouts[p]]
        for p in late:
            del self.last[p]
        return late
