"""SIGINT and SIGTERM at any moment of `servohil control` end in a safe stop.

Two layers.  In this process, against canopen LocalNode drives (the glue of
support.canopen_drive), a drive sends the signal to the controller at an exact
protocol moment: NMT reset, the identity read, the watchdog write of one drive, NMT
start, each controlword of the enable sequence, mid-run, and a second signal during
the stop sequence.  As processes, `servohil control` against `servohil emulate` on a
multicast bus, the signal sent when a listener sees the boot, the enable sequence, or
the run going.  Always: no traceback, exit 128 + the signal's number, one line on
stderr, and every drive that was configured gets the whole stop sequence (zero torque,
quick stop, disable, heartbeat watchdog disarmed, pre-operational), none is left in
Operation Enabled; a drive not yet configured is sent nothing at all.
"""

from __future__ import annotations

import itertools
import json
import os
import signal
import time

import pytest
from support.canopen_drive import CanopenDrive, wait_for
from support.control_runs import control_args
from test_recording import _end, _pair

from servohil.commands import control

SIGNALS = [signal.SIGINT, signal.SIGTERM]


class SignallingDrive(CanopenDrive):
    """A glue drive that sends ``sig`` to this process when ``moment`` comes, once
    (``times`` signals in a row: a second one hits the stop that the first started)."""

    def __init__(self, network, node_id: int, moment: str, sig: signal.Signals,
                 times: int = 1) -> None:
        super().__init__(network, node_id)
        self.moment, self.sig, self.left = moment, sig, times
        self.enabled_syncs = 0
        self.node.add_read_callback(self._on_read)

    def _fire(self, moment: str) -> None:
        if moment == self.moment and self.left:
            self.left -= 1
            os.kill(os.getpid(), self.sig)
            if self.left and self.moment != "quick_stop":
                self.moment = "quick_stop"  # the next one during the stop sequence

    def _on_read(self, index, subindex, od):
        if index == 0x6502:
            self._fire("identity")
        return None

    def _on_write(self, index, subindex, od, data):
        super()._on_write(index, subindex, od, data)
        if index == 0x1016 and int.from_bytes(data, "little"):
            self._fire("watchdog_armed")
        if index == 0x6040 and data[0] == 0x02:
            self._fire("quick_stop")

    def _on_nmt(self, can_id, data, timestamp):
        if data[1] in (0, self.id):
            self._fire({0x82: "nmt_reset", 0x01: "nmt_start"}.get(data[0], ""))
        super()._on_nmt(can_id, data, timestamp)

    def _on_rpdo(self, can_id, data, timestamp):
        super()._on_rpdo(can_id, data, timestamp)
        self._fire({0x06: "shutdown", 0x07: "switch_on", 0x0F: "enable_operation",
                    0x02: "quick_stop"}.get(data[0], ""))

    def _on_sync(self, can_id, data, timestamp):
        super()._on_sync(can_id, data, timestamp)
        if self.state == "enabled":
            self.enabled_syncs += 1
            if self.enabled_syncs == 50:
                self._fire("running")


MOMENTS = ["nmt_reset", "identity", "watchdog_armed", "nmt_start", "shutdown", "switch_on",
           "enable_operation", "running"]
CONFIGURED = {"watchdog_armed", "nmt_start", "shutdown", "switch_on", "enable_operation",
              "running"}  # the first drive's watchdog is armed by then


def _heartbeat_writes(d: CanopenDrive) -> list[int]:
    return d.written(0x1016, 1)


def _check_safe(drives: list[CanopenDrive], configured: bool) -> None:
    for d in drives:
        armed = _heartbeat_writes(d)
        if not armed:  # never configured: sent nothing that moves it
            assert not configured or d.id != 1
            assert d.controlwords == [] and d.torques == [] and 0x01 not in d.nmt
            continue
        wait_for(lambda d=d: d.nmt and d.nmt[-1] == 0x80)  # canopen's thread hears it
        assert d.nmt[-1] == 0x80, f"node {d.id}: not back to pre-operational: {d.nmt}"
        assert armed[-1] == 0, f"node {d.id}: heartbeat watchdog left armed"
        assert d.controlwords[-2:] == [0x02, 0x00], d.controlwords  # quick stop, disable
        assert d.state != "enabled"
        assert not d.torques or d.torques[-1] == 0


@pytest.mark.parametrize("sig", SIGNALS, ids=lambda s: s.name)
@pytest.mark.parametrize("moment", MOMENTS)
def test_a_signal_at_any_moment_stops_safely(glue_bus, capsys, moment, sig):
    network, channel = glue_bus
    drives = [SignallingDrive(network, 1, moment, sig), CanopenDrive(network, 2)]
    rc = control.main(control_args(channel, "--duration", "5"))
    out = capsys.readouterr()
    assert rc == 128 + sig, out.err
    assert out.err.strip() == (f"servohil control: interrupted by {sig.name}; "
                               + ("drives stopped" if moment in CONFIGURED
                                  else "nothing was enabled")), out.err
    summary = json.loads(out.out)
    assert summary["stop_reason"] == f"interrupted by {sig.name}"
    assert summary.get("timing", {}).get("cycles", 0) < 5000
    _check_safe(drives, moment in CONFIGURED)


@pytest.mark.parametrize("sig", SIGNALS, ids=lambda s: s.name)
@pytest.mark.parametrize("moment", ["switch_on", "running"])
def test_a_second_signal_does_not_cut_the_stop_short(glue_bus, capsys, moment, sig):
    network, channel = glue_bus
    drives = [SignallingDrive(network, 1, moment, sig, times=2), CanopenDrive(network, 2)]
    rc = control.main(control_args(channel, "--duration", "5"))
    out = capsys.readouterr()
    assert rc == 128 + sig, out.err
    assert drives[0].left == 0  # the second signal came, during the quick stop
    assert "Traceback" not in out.err and len(out.err.strip().splitlines()) == 1
    _check_safe(drives, True)


def test_a_signal_before_the_bus_is_opened(capsys, monkeypatch):
    """Interrupted while it loads the reference: a one-line note, nothing touched."""
    from servohil.controller import references

    real = references.get

    def interrupted(name):
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0)  # let the handler run
        return real(name)

    monkeypatch.setattr(references, "get", interrupted)
    rc = control.main(control_args("servohil-test-signals-unused", "--no-record"))
    err = capsys.readouterr().err
    assert rc == 143
    assert err.strip() == "servohil control: interrupted by SIGTERM; nothing was enabled"


# --- as processes: servohil control against servohil emulate ---------------------------


def _when(moment: str):
    """A predicate on the frames the listener hears: the moment to send the signal."""
    enabled = itertools.count()
    if moment == "boot":  # a drive's boot-up after our reset: the emulator is running too
        reset: list[bool] = []

        def booted(m) -> bool:
            if m.arbitration_id == 0x000 and m.data[0] == 0x82:
                reset.append(True)
            return bool(reset) and m.arbitration_id & 0x780 == 0x700 and m.data[0] == 0x00
        return booted
    if moment == "enable":  # the shutdown controlword, the first of the enable sequence
        return lambda m: m.arbitration_id == 0x201 and m.data[0] == 0x06
    return lambda m: (m.arbitration_id == 0x181 and m.data[0] & 0x6F == 0x27
                      and next(enabled) == 200)


@pytest.mark.realtime
@pytest.mark.subprocess
@pytest.mark.parametrize("sig", SIGNALS, ids=lambda s: s.name)
@pytest.mark.parametrize("moment", ["boot", "enable", "running"])
def test_signal_to_the_control_process(tmp_path, moment, sig):
    listener, emulator, controller = _pair(tmp_path, "realtime")
    try:
        when = _when(moment)
        while controller.poll() is None:
            msg = listener.recv(timeout=1.0)
            if msg is not None and when(msg):
                controller.send_signal(sig)
                break
        out, err = controller.communicate(timeout=60)
        emulator.send_signal(signal.SIGTERM)
        e_out, e_err = emulator.communicate(timeout=30)
    finally:
        _end(listener, controller, emulator)
    assert controller.returncode == 128 + sig, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert f"interrupted by {sig.name}" in err
    assert json.loads(out)["stop_reason"] == f"interrupted by {sig.name}"
    assert emulator.returncode == 0, e_err
    for node, n in json.loads(e_out)["nodes"].items():
        events = [e for e in n["events"] if e[1] in ("cia402", "shutdown", "fault")]
        before = events[:[e[1] for e in events].index("shutdown")]
        assert not any(e[1] == "fault" for e in before), f"node {node}: {before}"
        states = [e[2] for e in before if e[1] == "cia402"]
        # stopped by the controller, before the emulator's own shutdown
        assert not states or not states[-1].split(" (")[0].endswith("Operation Enabled"), \
            f"node {node} left in Operation Enabled: {states}"
        if moment == "running":
            assert any("-> Operation Enabled" in s for s in states)
            assert any("Operation Enabled -> Quick Stop Active" in s for s in states)
