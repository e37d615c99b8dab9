"""The controller's progress board: a control run's numbers, shared between processes.

The controller's 1 kHz loop must not format or write anything: it shares a `Board` with
whoever draws.  The loop's own record (`record.Record`) lives in the board's shared
memory, so the loop publishes by doing what it does anyway; the controller's main thread
sets the phase between the steps of its start-up.  `Watch` reads the board from another
process (`servohil run`'s supervisor, or the watcher `servohil control` starts on a TTY:
``python -m servohil.commands.board FILE``) and draws, where `progress` shows anything:
elapsed / total, the RMS tracking error so far, the cycles missed.
"""

from __future__ import annotations

import contextlib
import math
import mmap
import os
import signal
import subprocess
import sys
import time
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from servohil.commands.progress import configure, console, shown
from servohil.telemetry.run_dir import board_path

PHASES = ("starting", "designing the observer", "opening the bus", "booting drives",
          "configuring drives", "enabling drives", "running", "stopping drives", "done")
"""The controller's phases, in order; the board holds the index of the current one."""
MISSED_FRACTION = 0.5  # of a period: a realtime SYNC this late counts as a missed cycle
_MAGIC = 0x5345_5256_4f48_494C  # "SERVOHIL"
_HEADER = 4096  # bytes: the ints and floats below, then the arrays page-aligned
_INTS = ("magic", "phase", "n", "axes", "realtime", "phase_ns")
_FLOATS = ("ts", "um_per_count_0", "um_per_count_1", "um_per_count_2", "um_per_count_3")
SHARED = ("counts", "bridged", "sync_time", "scheduled")
"""The arrays of `record.Record` that live on the board (the others are private)."""


class Board:
    """A control run's numbers in a shared file mapping: the phase and the loop's record.

    The controller `create`\\ s it and owns the numbers; readers `attach` and only read.
    """

    def __init__(self, path: str, mm: mmap.mmap, n: int, axes: int) -> None:
        self.path, self._mm, self.n, self.naxes = path, mm, n, axes
        self._ints = np.frombuffer(mm, np.int64, len(_INTS), 0)
        self._floats = np.frombuffer(mm, np.float64, len(_FLOATS), 8 * len(_INTS))
        offset = _HEADER
        self._arrays: dict[str, np.ndarray] = {}
        for name, shape, dtype in self._layout(n, axes):
            size = int(np.prod(shape)) * np.dtype(dtype).itemsize
            self._arrays[name] = np.frombuffer(mm, dtype, int(np.prod(shape)),
                                               offset).reshape(shape)
            offset += -(-size // mmap.PAGESIZE) * mmap.PAGESIZE

    @staticmethod
    def _layout(n: int, axes: int) -> tuple[tuple[str, tuple[int, ...], type], ...]:
        return (("counts", (n, axes), np.int64), ("bridged", (n, axes), np.bool_),
                ("sync_time", (n,), np.float64), ("scheduled", (n,), np.float64),
                ("ref_counts", (n, axes), np.float64))

    @classmethod
    def _size(cls, n: int, axes: int) -> int:
        pages = sum(-(-int(np.prod(s)) * np.dtype(d).itemsize // mmap.PAGESIZE)
                    for _name, s, d in cls._layout(n, axes))
        return _HEADER + pages * mmap.PAGESIZE

    @classmethod
    def create(cls, path: str, n: int, axes: int, ts: float, realtime: bool) -> Board:
        """The board of a run of ``n`` cycles of ``axes`` axes (phase "starting")."""
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o600)
        try:
            os.ftruncate(fd, cls._size(n, axes))
            mm = mmap.mmap(fd, cls._size(n, axes))
        finally:
            os.close(fd)
        board = cls(path, mm, n, axes)
        ints = board._ints
        ints[_INTS.index("n")], ints[_INTS.index("axes")] = n, axes
        ints[_INTS.index("realtime")] = int(realtime)
        board._floats[_FLOATS.index("ts")] = ts
        board.set_phase("starting")
        ints[_INTS.index("magic")] = _MAGIC  # last: a reader sees a whole header
        return board

    @classmethod
    def attach(cls, path: str) -> Board | None:
        """The board at ``path``, or None while it is not (yet) there."""
        try:
            fd = os.open(path, os.O_RDONLY)
        except OSError:
            return None
        try:
            size = os.fstat(fd).st_size
            if size < _HEADER:
                return None
            head = np.frombuffer(os.pread(fd, 8 * len(_INTS), 0), np.int64)
            n, axes = int(head[_INTS.index("n")]), int(head[_INTS.index("axes")])
            if head[0] != _MAGIC or size < cls._size(n, axes):
                return None
            mm = mmap.mmap(fd, cls._size(n, axes), prot=mmap.PROT_READ)
        finally:
            os.close(fd)
        return cls(path, mm, n, axes)

    # --- the controller's side ------------------------------------------------------------

    def set_phase(self, name: str) -> None:
        self._ints[_INTS.index("phase_ns")] = time.time_ns()
        self._ints[_INTS.index("phase")] = PHASES.index(name)

    def array(self, name: str, shape: tuple[int, ...], dtype: npt.DTypeLike) -> np.ndarray:
        """Storage for `record.Record`'s array ``name``: on the board if it is `SHARED`."""
        if name in SHARED:
            a = self._arrays[name]
            if a.shape == tuple(shape) and a.dtype == np.dtype(dtype):
                return a
        return np.zeros(shape, dtype)

    def set_reference(self, ref_counts: np.ndarray, um_per_count: Sequence[float]) -> None:
        """Each cycle's reference [counts] and each axis' table travel per count [µm]."""
        self._arrays["ref_counts"][:] = ref_counts
        for i, u in enumerate(um_per_count):
            self._floats[_FLOATS.index(f"um_per_count_{i}")] = u

    def close(self, remove: bool = False) -> None:
        self._ints = self._floats = None  # type: ignore[assignment]
        self._arrays = {}
        with contextlib.suppress(BufferError, ValueError):
            self._mm.close()
        if remove:
            with contextlib.suppress(OSError):
                os.unlink(self.path)

    # --- a reader's side -------------------------------------------------------------------

    @property
    def phase(self) -> str:
        return PHASES[int(self._ints[_INTS.index("phase")])]

    @property
    def phase_s(self) -> float:
        """Seconds since the current phase began."""
        return max(0.0, time.time() - self._ints[_INTS.index("phase_ns")] * 1e-9)

    @property
    def ts(self) -> float:
        return float(self._floats[_FLOATS.index("ts")])

    def um_per_count(self, axis: int) -> float:
        return float(self._floats[_FLOATS.index(f"um_per_count_{axis}")])


class Tally:
    """The numbers of a board so far, kept up incrementally (each cycle read once)."""

    def __init__(self, board: Board) -> None:
        self.board = board
        self.cycles = 0  # complete cycles read
        self._sq = np.zeros(board.naxes)
        self._measured = np.zeros(board.naxes, dtype=np.int64)
        self.missed = 0
        self.worst_period_error_s = 0.0
        self.realtime = bool(board._ints[_INTS.index("realtime")])

    def update(self) -> Tally:
        a = self.board._arrays
        sync = a["sync_time"]
        k = self.cycles
        filled = k + int(np.count_nonzero(sync[k:]))
        end = max(k, filled - 1)  # the latest cycle may be half written: read it next time
        if end > k:
            err = a["ref_counts"][k:end] - a["counts"][k:end]
            bridged = a["bridged"][k:end]
            err = np.where(bridged, 0.0, err)
            self._sq += (err**2).sum(axis=0)
            self._measured += (~bridged).sum(axis=0)
            missed = bridged.any(axis=1)
            if self.realtime:
                late = sync[k:end] - a["scheduled"][k:end]
                self.worst_period_error_s = max(self.worst_period_error_s, float(late.max()))
                missed |= late > MISSED_FRACTION * self.board.ts
            self.missed += int(missed.sum())
            self.cycles = end
        return self

    def rms_counts(self) -> list[float]:
        return [math.sqrt(s / m) if m else math.nan
                for s, m in zip(self._sq, self._measured, strict=True)]


def status_line(board: Board, tally: Tally, axes: Sequence[str]) -> str:
    """One line for a person: the phase, and while running the figures so far."""
    phase = board.phase
    if phase not in ("enabling drives", "running") or tally.cycles == 0:
        return f"{phase}… {board.phase_s:.0f} s"
    ts = board.ts
    rms = tally.rms_counts()
    errors = ", ".join(f"{name} {r:.0f} counts ({r * board.um_per_count(i):.2f} µm)"
                       for i, (name, r) in enumerate(zip(axes, rms, strict=False)))
    pct = 100.0 * tally.missed / tally.cycles
    line = (f"running {tally.cycles * ts:5.1f} / {board.n * ts:g} s · RMS {errors} · "
            f"missed {tally.missed} ({pct:.2f} %)")
    if tally.worst_period_error_s > ts:
        line += f" · a SYNC {tally.worst_period_error_s * 1e3:.1f} ms late"
    return line


class Watch:
    """A board read from another process, and its status line drawn on stderr where a
    person watches (`poll`); ``text`` draws something else instead (the supervisor's own
    phases before and after the controller's)."""

    def __init__(self, axes: Sequence[str] = ("x", "y")) -> None:
        self.axes = list(axes)
        self.board: Board | None = None
        self.tally: Tally | None = None
        self._live = None
        self._t = -math.inf
        self._text = ""
        if shown():
            from rich.live import Live

            self._live = Live("", console=console(), transient=True,
                              refresh_per_second=4, redirect_stdout=False,
                              redirect_stderr=False)
            self._live.start()

    def phase(self) -> str | None:
        """The controller's phase as its board says (None before there is one)."""
        return None if self.board is None else self.board.phase

    def poll(self, path: str | None, text: str | None = None) -> None:
        """Attach to the board at ``path`` once it is there; redraw: ``text`` if given,
        else the board's status (its figures at most once a second)."""
        if self.board is None and path is not None:
            self.board = Board.attach(path)
            self.tally = Tally(self.board) if self.board is not None else None
        if self._live is None:
            return
        if text is None:
            if self.board is None:
                text = "starting the controller…"
            elif time.monotonic() - self._t >= 1.0:
                self._t = time.monotonic()
                assert self.tally is not None  # made with the board
                text = status_line(self.board, self.tally.update(), self.axes)
        if text is not None and text != self._text:
            from rich.spinner import Spinner
            from rich.text import Text

            self._text = text
            # one line, never wrapped: cut short of the terminal's last column (the spinner
            # takes two; a line that fills the row leaves the cursor where clearing it fails)
            line = Text(text)
            line.truncate(max(self._live.console.width - 4, 10), overflow="ellipsis")
            self._live.update(Spinner("dots", text=line))

    def close(self) -> None:
        if self._live is not None:
            self._live.stop()
            self._live = None
        if self.board is not None:
            self.board.close()
            self.board = None


def watch(path: str, axes: Sequence[str], parent: int, period: float = 0.25) -> None:
    """Draw the board at ``path`` until its run is done or process ``parent`` is gone
    (the watcher process of `Publisher`)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the controller decides when to stop
    configure(quiet=False)
    w = Watch(axes)
    try:
        while os.getppid() == parent:
            w.poll(path)
            if w.board is not None and w.board.phase == "done":
                break
            time.sleep(period)
    finally:
        w.close()


class Publisher:
    """The controller's side: its board, given to it (``control --progress FILE``, as
    `servohil run` does) or of its own with a watcher process drawing it (on a TTY).
    Without either it still knows the phase (`current`), for the summary of a run a
    signal interrupted; its other methods then do nothing."""

    def __init__(self, path: str | None, n: int, axes: Sequence[str], ts: float,
                 realtime: bool) -> None:
        self.board: Board | None = None
        self._watcher = None
        self._own = path is None
        self._phase = "starting"
        self._sync_time: np.ndarray | None = None  # the loop's, once it has one
        if path is None and shown():
            path = board_path(f"{os.getpid()}-{time.time_ns()}")
        if path is None:
            return
        self.board = Board.create(path, n, len(axes), ts, realtime)
        if self._own:
            self._watcher = subprocess.Popen(
                [sys.executable, "-m", "servohil.commands.board", path, ",".join(axes),
                 str(os.getpid())], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL)

    def alloc(self, name: str, shape: tuple[int, ...], dtype: npt.DTypeLike) -> np.ndarray:
        """Storage for `record.Record`'s arrays: on the board where there is one."""
        a = np.zeros(shape, dtype) if self.board is None else self.board.array(name, shape,
                                                                              dtype)
        if name == "sync_time":
            self._sync_time = a
        return a

    def phase(self, name: str) -> None:
        self._phase = name
        if self.board is not None:
            self.board.set_phase(name)

    def current(self) -> str:
        """The phase now; "running" once the loop's first control cycle has begun."""
        if self._phase == "enabling drives" and self._sync_time is not None \
                and self._sync_time[0] != 0.0:
            return "running"
        return self._phase

    def reference(self, ref_counts: np.ndarray, um_per_count: Sequence[float]) -> None:
        if self.board is not None:
            self.board.set_reference(ref_counts, um_per_count)

    def close(self) -> None:
        """Phase "done"; the watcher (if ours) clears its line before the result prints."""
        if self.board is None:
            return
        self.board.set_phase("done")
        if self._watcher is not None:
            try:
                self._watcher.wait(timeout=2.0)
            except subprocess.TimeoutExpired:  # a display never holds the command up
                self._watcher.kill()
                self._watcher.wait()
            self._watcher = None
        self.board.close(remove=self._own)
        self.board = None


if __name__ == "__main__":  # the watcher process
    watch(sys.argv[1], sys.argv[2].split(","), int(sys.argv[3]))
