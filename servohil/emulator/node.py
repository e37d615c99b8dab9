"""What the services of one emulated node share: the outbox of frames to send, the NMT
slave state, and what a frame handler returns.

No I/O: the process hands requests to the node with their receipt time
(time.monotonic) and sends the frames the node returns.
"""

from __future__ import annotations

from typing import NamedTuple

import can

from servohil.protocol.frames import NmtState

from .events import EventLog

Out = list[tuple[str, can.Message]]
"""Frames for the process to send: (frame class for the counters, message)."""

NMT_NAMES = {
    None: "initialising",
    NmtState.PRE_OPERATIONAL: "pre-operational",
    NmtState.OPERATIONAL: "operational",
    NmtState.STOPPED: "stopped",
}


class Reply(NamedTuple):
    """What a node did with one received frame: the frames to send, and, for a
    well-formed frame it does not take in its current state, why (counted by reason)."""

    out: Out
    ignored: str | None = None


TAKEN = Reply([])
"""A frame taken, nothing to send (shared: never mutated)."""


class Outbox:
    """The frames a node's services produced since the process last took them."""

    __slots__ = ("frames",)

    def __init__(self) -> None:
        self.frames: Out = []

    def add(self, kind: str, msg: can.Message) -> None:
        self.frames.append((kind, msg))

    def take(self) -> Out:
        frames, self.frames = self.frames, []
        return frames

    def reply(self) -> Reply:
        """A frame taken: what the services produced for it."""
        return Reply(self.take()) if self.frames else TAKEN


class NmtSlave:
    """The CiA 301 NMT state of the node (None: initialising), with its transitions logged."""

    __slots__ = ("events", "state")

    def __init__(self, events: EventLog) -> None:
        self.events = events
        self.state: NmtState | None = None

    @property
    def operational(self) -> bool:
        return self.state is NmtState.OPERATIONAL

    @property
    def serves_sdo(self) -> bool:
        """SDO (and EMCY, heartbeat) are served in pre-operational and operational."""
        return self.state is NmtState.PRE_OPERATIONAL or self.state is NmtState.OPERATIONAL

    @property
    def name(self) -> str:
        return NMT_NAMES[self.state]

    def enter(self, state: NmtState | None, now: float) -> NmtState | None:
        """Go to `state` (logged); the state left (the same when there was no change)."""
        was = self.state
        if state is not was:
            self.state = state
            self.events.record(now, "nmt", f"{NMT_NAMES[was]} -> {NMT_NAMES[state]}")
        return was
