"""The progress display's numbers: the controller's board read from another process, and
the in-process phase/ticker API (quiet where nobody watches)."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

from servohil.commands.board import Board, Publisher, Tally, status_line
from servohil.controller.record import Record


def _filled_record(board: Board, n: int, k: int) -> Record:
    """A Record on the board whose first k cycles ran: cycle i's error is i counts on x and
    -2i on y; cycle 3 bridged on y; cycle 5 sent 0.8 ms late."""
    rec = Record(n=n, axes=("x", "y"), alloc=board.array)
    ref = np.zeros((n, 2))
    ref[:, 0] = np.arange(n) + 100.0
    ref[:, 1] = 50.0
    board.set_reference(ref, [0.008, 0.008])
    for i in range(k):
        rec.counts[i] = (100, 50 + 2 * i)
        rec.scheduled[i] = 10.0 + i * 1e-3
        rec.sync_time[i] = rec.scheduled[i] + (0.8e-3 if i == 5 else 1e-6)
    rec.bridged[3, 1] = True
    return rec


def test_the_loops_record_lives_on_the_board_and_a_reader_tallies_it(tmp_path):
    path = str(tmp_path / "run.board")
    board = Board.create(path, 100, 2, 1e-3, realtime=True)
    assert Board.attach(str(tmp_path / "none")) is None
    reader = Board.attach(path)
    assert reader is not None and reader.phase == "starting"
    board.set_phase("booting drives")
    assert reader.phase == "booting drives"
    _filled_record(board, 100, 11)
    tally = Tally(reader).update()
    assert tally.cycles == 10  # the latest cycle may be half written: not yet
    e = np.arange(10.0)
    assert math.isclose(tally.rms_counts()[0], math.sqrt(np.mean(e**2)))
    ey = np.delete(-2 * e, 3)  # bridged cycles have no measurement
    assert math.isclose(tally.rms_counts()[1], math.sqrt(np.mean(ey**2)))
    assert tally.missed == 2  # the bridged cycle and the late SYNC
    assert math.isclose(tally.worst_period_error_s, 0.8e-3, rel_tol=1e-6)
    board.set_phase("enabling drives")
    line = status_line(reader, tally, ("x", "y"))
    assert line.startswith("running   0.0 / 0.1 s · RMS x 5 counts (0.04 µm), y 11 counts ")
    assert "missed 2 (20.00 %)" in line
    board.close(remove=True)
    reader.close()


def test_an_inert_publisher_still_knows_the_phase():
    pub = Publisher(None, 10, ("x",), 1e-3, realtime=False)
    assert pub.board is None
    rec = Record(n=10, axes=("x",), alloc=pub.alloc)
    pub.phase("enabling drives")
    assert pub.current() == "enabling drives"
    rec.sync_time[0] = 1.0  # the first control cycle began
    assert pub.current() == "running"
    pub.close()


@pytest.mark.subprocess
def test_nothing_is_drawn_where_nobody_watches():
    """Not a TTY: quiet, whatever --json says; the API still runs its blocks."""
    code = ("from servohil.commands import progress\n"
            "progress.configure(quiet=False)\n"
            "assert not progress.shown()\n"
            "with progress.phase('work') as note:\n"
            "    note('half')\n"
            "with progress.ticker(3, 'steps') as tick:\n"
            "    for _ in range(3): tick()\n"
            "from servohil.commands.board import Watch\n"
            "w = Watch(); w.poll(None, 'x'); w.close()\n"
            "print('ok')\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert r.stdout == "ok\n" and r.stderr == ""
