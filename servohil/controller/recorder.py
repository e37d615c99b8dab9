"""What the master hands its recording to: the interface, not the recorder.

The controller layer sits below telemetry, so it names the recorder it needs by a
`typing.Protocol`; `telemetry.controller_log.ControllerLog` is the implementation.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import TYPE_CHECKING, Protocol, runtime_checkable

if TYPE_CHECKING:
    from servohil.controller.record import Record


@runtime_checkable
class LoopRecorder(Protocol):
    """The cyclic loop's side: its cycles, events, and the writer's lag."""

    @property
    def lags(self) -> bool:
        """The writer has fallen behind: a lockstep loop then blocks on the bus instead of
        polling, leaving the CPU to the writer."""
        ...

    def put(self, item: tuple) -> None:
        """One record (a frame, an event) for the writer; never blocks."""
        ...

    @property
    def reads_rows(self) -> bool:
        """`cycle` leaves the row in the record, read later (the recording translates in
        the loop's process): the record keeps every cycle's row (`Record.kept`); else
        `cycle` copies it at once."""
        ...

    def cycle(self, record: Record, k: int) -> None:
        """Cycle k of ``record`` is whole (each axis' row written): its messages will be
        made from the record's rows, read here or copied for a writer process; never
        blocks."""
        ...

    def kick(self) -> None:
        """The loop is about to wait: hand what was put to the writer (at most every few
        ms)."""
        ...

    idle: Callable[[], bool] | None
    """A short piece of the recording's work, done while the loop waits for a frame
    (False: none left); None where the recording has no such work."""

    def event(self, node: int, name: str, detail: object = "", syncs: int = 0) -> None:
        ...


@runtime_checkable
class SessionRecorder(LoopRecorder, Protocol):
    """The controller session's side: the bus port's frames, the drives, the end."""

    def frame(self, item: tuple) -> None:
        """`MasterPort.on_frame`: (direction, t, syncs, can.Message)."""
        ...

    def drives(self, drives: list, node_ids: Iterable[int]) -> None:
        """The drives as inspected and configured (scaling, PDO layouts)."""
        ...

    def echoes_of(self, cob_ids: Iterable[int]) -> None:
        """The COB-IDs this master sends (heard back on a multicast bus: not logged)."""
        ...

    def close(self, summary: dict | None) -> dict:
        """Finish the recording with the run's summary; the recording's own counts."""
        ...
