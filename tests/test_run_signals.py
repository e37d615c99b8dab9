"""Ctrl-C and SIGTERM in `servohil run`, at each moment: start-up, enable, running, stopping.

`run` is started in a session of its own and SIGINT goes to its whole process group, as
the terminal's Ctrl-C does (the emulator, in a session of its own, must not get it).  A
listener on the run's bus sees where the run is, so that each signal lands in its moment.
Each time: exit 130 (143 for SIGTERM), one line on stderr, the drives stopped (the
emulator's own summary: pre-operational, Switch On Disabled, torque 0) or never enabled,
and no empty log directory.
"""

from __future__ import annotations

import itertools
import json
import os
import signal
import subprocess
import sys
import time

import pytest

from servohil.protocol.bus import open_bus
from servohil.protocol.multicast import multicast_spec
from servohil.telemetry import reader

pytestmark = [pytest.mark.subprocess, pytest.mark.slow]
_runs = itertools.count()
SDO_REQUESTS = (0x601, 0x602)
TPDOS = (0x181, 0x182)


def _start(spec: str, log_dir, *args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "servohil", "run", "--bus", spec,
                             "--log-dir", str(log_dir), "--json", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)


def _children(pid: int) -> list[int]:
    try:
        with open(f"/proc/{pid}/task/{pid}/children") as f:
            return [int(c) for c in f.read().split()]
    except OSError:
        return []


def _until(listener, done, run: subprocess.Popen, timeout: float = 240.0) -> int:
    """Read the bus until ``done(msg)`` says so; the number of frames read."""
    end, seen = time.monotonic() + timeout, 0
    while time.monotonic() < end:
        if run.poll() is not None:
            raise AssertionError(f"run ended first: {run.communicate()}")
        msg = listener.recv(timeout=0.5)
        if msg is None:
            continue
        seen += 1
        if done(msg):
            return seen
    raise AssertionError("the run never got there")


def _enabled(msg) -> bool:
    return (msg.arbitration_id in TPDOS
            and int.from_bytes(msg.data[:2], "little") & 0x6F == 0x27)


def _interrupt(run: subprocess.Popen, sig=signal.SIGINT, group: bool = True,
               code: int = 130) -> tuple[str, str]:
    """Signal the run (its process group, as a terminal does, or the supervisor alone) and
    wait for it: the exit code ``code``, and (stdout, the one stderr line)."""
    (os.killpg if group else os.kill)(run.pid, sig)
    try:
        out, err = run.communicate(timeout=120)
    finally:
        if run.poll() is None:
            os.killpg(run.pid, signal.SIGKILL)
            run.wait()
    assert run.returncode == code, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return out, lines[0]


def _drives_stopped(summary: dict) -> None:
    """What the emulated drives said at the end: stopped, as the controller left them."""
    for node in summary["emulator"]["nodes"].values():
        assert node["nmt"] == "pre-operational"
        assert node["cia402"] == "Switch On Disabled"
        assert node["final_torque_permille"] == 0


def _no_process_left(spec: str) -> None:
    """Nobody is left on the run's bus (the emulator would answer an NMT reset)."""
    with open_bus(spec) as bus:
        bus.send(__import__("can").Message(arbitration_id=0x000, data=b"\x82\x00",
                                           is_extended_id=False))
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            msg = bus.recv(timeout=0.2)
            assert msg is None or msg.arbitration_id not in (0x701, 0x702), "still running"


def test_ctrl_c_during_start_up_leaves_nothing(tmp_path):
    spec = multicast_spec(f"test-sigint-start-{os.getpid()}-{next(_runs)}")
    log_dir = tmp_path / "run"
    run = _start(spec, log_dir)
    end = time.monotonic() + 120
    while len(_children(run.pid)) < 2 and time.monotonic() < end:
        time.sleep(0.01)
    assert len(_children(run.pid)) == 2, "run never started its children"
    out, line = _interrupt(run)  # the controller is just starting: no bus yet
    assert line.startswith("servohil run: interrupted by SIGINT after ")
    assert "during start-up; nothing was enabled; nothing recorded" in line, line
    assert out == ""
    assert not log_dir.exists()
    _no_process_left(spec)


@pytest.mark.realtime
def test_ctrl_c_while_enabling_stops_the_drives(tmp_path):
    """The drives stay silent for the first 1.5 s of SYNCs (a burst of lost TPDOs), so the
    enable sequence is still walking when the signal comes."""
    spec = multicast_spec(f"test-sigint-enable-{os.getpid()}-{next(_runs)}")
    with open_bus(spec) as listener:
        run = _start(spec, tmp_path, "--fault", "burst=1:1500")
        syncs = iter(range(300))
        _until(listener, lambda m: m.arbitration_id == 0x080 and next(syncs, None) is None, run)
        out, line = _interrupt(run)
    assert "while enabling drives; drives stopped; log at" in line, line
    s = json.loads(out)
    assert "timing" not in s  # no control cycle ran
    assert s["stopped_nodes"] == [1, 2]
    _drives_stopped(s)
    log = reader.read(tmp_path / "controller.mcap")
    assert log.finished and log.meta("summary", "stop_reason") == "interrupted by SIGINT"


@pytest.mark.realtime
@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_signal_while_running_stops_drives_then_emulator(sig, code, tmp_path):
    """SIGINT to the group (the terminal's Ctrl-C); SIGTERM to the supervisor alone (kill),
    which passes it on."""
    spec = multicast_spec(f"test-sig-run-{os.getpid()}-{next(_runs)}")
    with open_bus(spec) as listener:
        run = _start(spec, tmp_path)
        enabled = iter(range(1000))
        _until(listener, lambda m: _enabled(m) and next(enabled, None) is None, run)
        out, line = _interrupt(run, sig, group=sig == signal.SIGINT, code=code)
    name = signal.Signals(sig).name
    assert line.startswith(f"servohil run: interrupted by {name} after ")
    assert " s of 30 s; drives stopped; log at " in line, line
    s = json.loads(out)
    assert s["stop_reason"] == f"interrupted by {name}"
    assert 400 <= s["timing"]["cycles"] < 30000
    assert s["stopped_nodes"] == [1, 2]
    _drives_stopped(s)
    for name_ in ("controller.mcap", "emulator.mcap"):
        assert reader.read(tmp_path / name_).finished
    _no_process_left(spec)


def test_ctrl_c_while_stopping_lets_the_stop_finish(tmp_path):
    """The signal comes as the stop sequence's SDO transfers begin after a complete run:
    nothing is cut short, the run's figures are whole."""
    spec = multicast_spec(f"test-sigint-stop-{os.getpid()}-{next(_runs)}")
    cycling = [False]

    def stop_begins(msg) -> bool:
        cycling[0] = cycling[0] or _enabled(msg)
        return cycling[0] and msg.arbitration_id in SDO_REQUESTS

    with open_bus(spec) as listener:
        run = _start(spec, tmp_path, "--clock", "lockstep", "--duration", "1")
        _until(listener, stop_begins, run)
        out, line = _interrupt(run)
    assert "after 1.0 s of 1 s, while stopping; drives stopped; log at" in line, line
    s = json.loads(out)
    assert s["timing"]["cycles"] == 1000
    _drives_stopped(s)
    assert reader.read(tmp_path / "controller.mcap").finished


def test_a_run_its_check_refuses_leaves_no_process_and_no_log(tmp_path):
    """The children start before the inputs are checked; a check that fails stops both
    (the controller never reached the bus) and removes what they had made."""
    spec = multicast_spec(f"test-refused-{os.getpid()}-{next(_runs)}")
    log_dir = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "servohil", "run", "--bus", spec, "--clock",
                        "lockstep", "--duration", "1", "--log-dir", str(log_dir),
                        "--reference", "nowhere"], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [
        "servohil: error: unknown reference 'nowhere' (expected paper1, paper2, circle or a "
        "CSV file)"]
    assert not log_dir.exists()
    _no_process_left(spec)
