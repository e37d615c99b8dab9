"""What a long command is doing, on the terminal: the phase, then the numbers once a second.

Shown only where a person watches (stderr is a TTY, ``TERM`` is not ``dumb``) and never
with ``--json``; drawn with rich on stderr, and gone when the command prints its result.

In-process commands (`simulate`, `paper`, `diagnose`, `identify`, `sweep`)::

    from servohil.commands import progress

    with progress.phase("designing the observer"):
        ...
    with progress.ticker(12, "runs") as tick:
        for case in cases:
            ...
            tick(note=case.name)

The controller's 1 kHz loop, which must not format or write anything, shares a `board`
with whoever draws instead.  This module loads neither numpy nor rich until it draws:
every command imports it.
"""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from rich.progress import Progress, TaskID

_quiet = True


def configure(quiet: bool) -> None:
    """Show progress from now on unless ``quiet`` (``--json``) or nobody watches."""
    global _quiet
    _quiet = quiet or not watched()


def watched() -> bool:
    """Whether a person sees stderr: a TTY, and a terminal that can redraw a line."""
    return sys.stderr.isatty() and os.environ.get("TERM", "") != "dumb"


def shown() -> bool:
    return not _quiet


def console():  # -> rich.console.Console: rich loads only where something is drawn
    """The console progress draws on: stderr."""
    from rich.console import Console

    return Console(stderr=True, highlight=False)


def _progress(*columns):
    from rich.progress import Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

    return Progress(SpinnerColumn(), TextColumn("{task.description}"), *columns,
                    TimeElapsedColumn(), console=console(), transient=True)


@contextlib.contextmanager
def phase(text: str) -> Iterator[Callable[[str], None]]:
    """``text…`` with a spinner and the time it has taken, while the block runs.

    Yields a function that sets a note after the text (e.g. which case is running)."""
    if _quiet:
        yield lambda _note: None
        return
    with _progress() as bar:
        task = bar.add_task(f"{text}…", total=None)
        yield lambda note: bar.update(task, description=f"{text}… {note}")


class Ticker:
    """Counts the steps of a `ticker`: ``tick()`` one done, ``tick(note=…)`` with a note."""

    def __init__(self, bar: Progress | None, task: TaskID | None) -> None:
        self._bar, self._task = bar, task

    def __call__(self, advance: int = 1, note: str | None = None) -> None:
        if self._bar is not None and self._task is not None:
            fields: dict[str, Any] = {} if note is None else {"note": note}
            self._bar.update(self._task, advance=advance, **fields)


@contextlib.contextmanager
def ticker(total: int, what: str) -> Iterator[Ticker]:
    """A bar of ``total`` steps of ``what`` (e.g. 12 "runs"), with the time taken and left."""
    if _quiet:
        yield Ticker(None, None)
        return
    from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeRemainingColumn

    with _progress(BarColumn(), MofNCompleteColumn(), TextColumn(what),
                   TextColumn("{task.fields[note]}"), TimeRemainingColumn()) as bar:
        yield Ticker(bar, bar.add_task(what, total=total, note=""))
