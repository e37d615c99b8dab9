"""SIGKILL the controller mid-run: the drives' watchdogs (armed by the master) fault them.

Realtime arms the SYNC watchdog (0x1006 = 1000 µs, 0x2100 periods) and the heartbeat
consumer (0x1016, 200 ms); lockstep has no SYNC period, so only the heartbeat watchdog
(1 s there) can catch the loss.  A test process on the same bus listens, timestamps the last SYNC
and the EMCY frames, and prints the delay it measured.
"""

from __future__ import annotations

import itertools
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from servohil.protocol.bus import open_bus
from servohil.protocol.multicast import multicast_spec
from servohil.telemetry import reader
from servohil.telemetry.writer import KICK_PERIOD_S

pytestmark = [pytest.mark.subprocess, pytest.mark.slow]

_runs = itertools.count()
HEARTBEAT_TIMEOUT_S = 1.0  # lockstep's (realtime arms 0.2 s and the SYNC watchdog)
SYNC_TIMEOUT_S = 20 * 1e-3  # 0x2100 default periods x 0x1006


def _start(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "servohil", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _end(listener, *procs) -> None:
    for p in procs:
        if p is not None and p.poll() is None:
            p.kill()
            p.wait()
    listener.shutdown()


@pytest.mark.parametrize("clock, emcy_code, timeout_s", [
    ("realtime", 0x8100, SYNC_TIMEOUT_S),
    ("lockstep", 0x8130, HEARTBEAT_TIMEOUT_S),
])
def test_sigkill_controller_faults_the_drives(clock, emcy_code, timeout_s, tmp_path):
    spec = multicast_spec(f"test-kill-{os.getpid()}-{next(_runs)}")
    listener = open_bus(spec)
    emulator = _start("emulate", "--bus", spec, "--clock", clock, "--json")
    controller = None
    try:
        time.sleep(0.5)
        controller = _start("control", "--bus", spec, "--clock", clock, "--duration", "60",
                            "--log-dir", str(tmp_path), "--json")
        enabled_tpdos = 0
        syncs_seen = 0
        last_sync = None
        end = time.monotonic() + 60
        while enabled_tpdos < 400 and time.monotonic() < end:
            msg = listener.recv(timeout=1.0)
            if msg is None:
                continue
            if msg.arbitration_id == 0x080:
                last_sync = msg.timestamp
                syncs_seen += 1
            statusword = int.from_bytes(msg.data[:2], "little")
            if msg.arbitration_id in (0x181, 0x182) and statusword & 0x6F == 0x27:
                enabled_tpdos += 1  # Operation Enabled
        assert enabled_tpdos >= 400, "the run never got going"
        controller.send_signal(signal.SIGKILL)
        controller.wait()
        emcy: dict[int, tuple[float, int]] = {}
        end = time.monotonic() + max(3.0, 10 * timeout_s)
        while time.monotonic() < end and len(emcy) < 2:
            msg = listener.recv(timeout=0.5)
            if msg is None:
                continue
            if msg.arbitration_id == 0x080:
                last_sync = msg.timestamp
            elif msg.arbitration_id in (0x081, 0x082) and msg.arbitration_id & 0x7F not in emcy:
                emcy[msg.arbitration_id & 0x7F] = (msg.timestamp,
                                                   int.from_bytes(msg.data[:2], "little"))
        emulator.send_signal(signal.SIGTERM)
        out, err = emulator.communicate(timeout=30)
    finally:
        _end(listener, controller, emulator)
    assert emulator.returncode == 0, err
    assert set(emcy) == {1, 2}, f"no EMCY from both drives: {emcy}"
    summary = json.loads(out)
    for node, (t_emcy, code) in emcy.items():
        assert code == emcy_code
        delay = t_emcy - last_sync if last_sync is not None else float("nan")
        print(f"{clock}: node {node} EMCY 0x{code:04X} {delay * 1e3:.1f} ms after the last "
              f"SYNC (configured {timeout_s * 1e3:.0f} ms)")
        # the watchdog fired, not something else much later (generous: a shared machine)
        assert delay < timeout_s + 1.0
        n = summary["nodes"][str(node)]
        assert n["cia402"] == "Fault"
        assert n["final_torque_permille"] == 0
        assert any(e[1] == "fault" for e in n["events"])
    # the controller's writer process outlived it and finished its file: all but the
    # last batch, at most KICK_PERIOD_S (20 ms) of wall time, 60 cycles at lockstep's 3x
    log = reader.read(tmp_path / "controller.mcap")
    assert log.finished and log.meta("recording", "ended") == "abandoned"
    syncs_logged = int((log["/can/tx"]["id"] == 0x080).sum())
    print(f"{clock}: controller.mcap finished by its writer: {syncs_logged} SYNCs logged, "
          f"{syncs_seen} heard before the kill")
    assert syncs_logged >= syncs_seen - round(KICK_PERIOD_S / 1e-3 * 3) - 2


@pytest.mark.parametrize("clock", ["realtime", "lockstep"])
def test_sigkill_emulator_stops_the_controller_within_10_cycles(clock, tmp_path):
    """The drives fall silent: the controller bridges at most 10 cycles, then stops with
    a one-line reason, a finished log holding the stop, and a non-zero exit."""
    spec = multicast_spec(f"test-kill-emu-{os.getpid()}-{next(_runs)}")
    listener = open_bus(spec)
    emulator = subprocess.Popen([sys.executable, "-m", "servohil", "emulate", "--bus", spec,
                                 "--clock", clock, "--no-record"], stdout=subprocess.DEVNULL,
                                stderr=subprocess.PIPE, text=True, start_new_session=True)
    controller = None
    try:
        time.sleep(0.5)
        controller = _start("control", "--bus", spec, "--clock", clock, "--duration", "60",
                            "--log-dir", str(tmp_path), "--json")
        enabled, end = 0, time.monotonic() + 60
        while enabled < 400 and time.monotonic() < end:
            msg = listener.recv(timeout=1.0)
            if (msg is not None and msg.arbitration_id in (0x181, 0x182)
                    and int.from_bytes(msg.data[:2], "little") & 0x6F == 0x27):
                enabled += 1
        assert enabled >= 400, "the run never got going"
        os.killpg(emulator.pid, signal.SIGKILL)
        _, err = controller.communicate(timeout=60)
    finally:
        _end(listener, controller, emulator)
    assert controller.returncode not in (0, None)
    lines = [ln for ln in err.strip().splitlines() if ln]
    assert len(lines) == 1 and "no TPDO for 10 cycles" in lines[0], err
    assert "Traceback" not in err
    log = reader.read(tmp_path / "controller.mcap")
    assert log.finished
    measured = log["/controller/axis/x"]["measured"].astype(bool)
    tail = len(measured) - int(np.flatnonzero(measured)[-1]) - 1  # unmeasured at the end
    print(f"{clock}: emulator killed; the controller stopped after {tail} unanswered cycles")
    assert tail <= 10
    events = log["/controller/events"].data
    assert events[-1]["name"] == "stop" and "no TPDO" in events[-1]["detail"]
