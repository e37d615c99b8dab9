"""The emulator's event log: what happened to a drive node, when (seconds since start).

Entries are `[t_s, name, detail]` lists, JSON-ready; listeners (the MCAP recorder to come)
see each entry as it is recorded.
"""

from __future__ import annotations

from collections.abc import Callable

Entry = list  # [t_s: float, name: str, detail: str | int | float]
Listener = Callable[[int, Entry], None]
"""listener(node_id, entry)"""


class EventLog:
    """Events of one drive node, timed relative to the process start `t0` (monotonic)."""

    def __init__(self, node_id: int, t0: float) -> None:
        self.node_id = node_id
        self.t0 = t0
        self.entries: list[Entry] = []
        self.emcy: list[list] = []
        """[t_s, error code] of every EMCY sent."""
        self.listeners: list[Listener] = []

    def record(self, now: float, name: str, detail: str | int | float = "") -> None:
        entry = [round(now - self.t0, 6), name, detail]
        self.entries.append(entry)
        for listener in self.listeners:
            listener(self.node_id, entry)

    def record_emcy(self, now: float, code: int) -> None:
        self.emcy.append([round(now - self.t0, 6), code])
        self.record(now, "emcy", f"0x{code:04X}")
