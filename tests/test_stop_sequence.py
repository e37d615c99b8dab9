"""The stop sequence, whatever ends the run: send errors, a silent drive, a drive that
ignores our torque, against canopen drives (support.canopen_drive) on a virtual bus.

Frame order is asserted on a candump-style capture of the bus, never a time.
"""

from __future__ import annotations

import json
import time

import can
import pytest
from support.canopen_drive import CanopenDrive, Capture, wait_for
from support.control_runs import control_args
from support.eds import PDO1_INVALID

from servohil.commands import control
from servohil.controller.cyclic import MAX_MISSING
from servohil.errors import ServohilError
from servohil.protocol.bus import open_bus

pytestmark = pytest.mark.slow  # each test a `control` run
ENOBUFS = "Failed to transmit: [Errno 105] No buffer space available"


class RefusingBus:
    """A python-can bus whose sends fail (ENOBUFS, as SocketCAN's with a full transmit
    queue) for ``seconds`` from the ``after``-th SYNC on."""

    def __init__(self, bus: can.BusABC, after: int, seconds: float) -> None:
        self.bus, self.after, self.seconds = bus, after, seconds
        self.syncs = 0
        self.since: float | None = None
        self.refused = 0

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if msg.arbitration_id == 0x080:
            self.syncs += 1
        if self.syncs >= self.after:
            self.since = self.since or time.monotonic()
            if time.monotonic() - self.since < self.seconds:
                self.refused += 1
                raise can.CanOperationError(ENOBUFS)
        self.bus.send(msg, timeout)

    def __getattr__(self, name):
        return getattr(self.bus, name)


def _stopped_whole(d: CanopenDrive) -> None:
    """Quick stop then disable voltage, the heartbeat watchdog disarmed, pre-operational."""
    assert wait_for(lambda: d.nmt and d.nmt[-1] == 0x80), d.nmt
    assert d.controlwords[-2:] == [0x02, 0x00], d.controlwords
    assert d.written(0x1016, 1)[-1] == 0
    assert d.state == "switch on disabled"
    assert not d.torques or d.torques[-1] == 0


def test_a_send_error_during_the_run_still_ends_in_the_whole_stop(glue_bus, capsys,
                                                                   monkeypatch):
    network, channel = glue_bus
    drives = [CanopenDrive(network, 1), CanopenDrive(network, 2, PDO1_INVALID)]
    refusing: list[RefusingBus] = []

    def bus_that_refuses(spec):
        refusing.append(RefusingBus(open_bus(spec), after=300, seconds=0.03))
        return refusing[0]

    monkeypatch.setattr(control, "open_bus", bus_that_refuses)
    rc = control.main(control_args(channel, "--duration", "2"))
    out = capsys.readouterr()
    summary = json.loads(out.out)
    assert rc == 1, out.err
    assert refusing[0].refused > 0
    assert summary["stop_reason"].startswith("the bus refused frames (send: ")
    assert ENOBUFS in summary["stop_reason"] and "Traceback" not in out.err
    assert sum(summary["frames"]["send_failures"].values()) > 0
    assert summary["timing"]["cycles"] < 2000
    for d in drives:
        _stopped_whole(d)


def test_a_receive_error_is_counted_and_the_run_goes_on(glue_bus, capsys, monkeypatch):
    network, channel = glue_bus
    for n in (1, 2):
        CanopenDrive(network, n)

    class Flaky:
        def __init__(self, bus):
            self.bus, self.calls = bus, 0

        def recv(self, timeout=None):
            self.calls += 1
            if self.calls == 500:
                raise can.CanOperationError("Error receiving: [Errno 100] Network is down")
            return self.bus.recv(timeout)

        def __getattr__(self, name):
            return getattr(self.bus, name)

    monkeypatch.setattr(control, "open_bus", lambda spec: Flaky(open_bus(spec)))
    rc = control.main(control_args(channel))
    summary = json.loads(capsys.readouterr().out)
    assert rc == 0
    assert any("Network is down" in k for k in summary["frames"]["bus_errors"])


def test_a_silent_drive_never_delays_the_others_stop(glue_bus, capsys):
    """Node 2 goes silent (no TPDO, no SDO answer): node 1 gets zero torque and quick stop
    within 2 cycles of the detection; node 2 one bounded SDO try, aborted 0x05040000."""
    network, channel = glue_bus
    capture = Capture(channel)
    drives = [CanopenDrive(network, 1), CanopenDrive(network, 2, silent_after=150)]
    rc = control.main(control_args(channel, "--duration", "2"))
    frames = capture.stop()
    summary = json.loads(capsys.readouterr().out)
    assert rc == 1
    assert summary["stop_reason"].startswith(f"node 2: no TPDO for {MAX_MISSING} cycles")
    last_answer = max(i for i, m in enumerate(frames) if m.arbitration_id == 0x182)
    syncs = [i for i, m in enumerate(frames) if m.arbitration_id == 0x080 and i > last_answer]
    detection = syncs[MAX_MISSING - 1]  # the 10th SYNC node 2 left unanswered
    stop = next(i for i, m in enumerate(frames) if i > detection and m.arbitration_id == 0x201
                and bytes(m.data[:2]) == b"\x02\x00")
    assert bytes(frames[stop].data[2:4]) == b"\x00\x00"  # zero torque with the quick stop
    cycles = sum(1 for i in syncs if detection < i < stop)
    assert cycles <= 1, [Capture.line(m) for m in frames[detection:stop + 1]]
    # node 1: the whole stop through its RPDO, confirmed by its statusword
    _stopped_whole(drives[0])
    assert summary["stop"]["silent"] == [2]
    assert "Switch On Disabled" in summary["stop"]["drives"]["1"]
    # node 2: at most one SDO request of the stop, then the abort of CiA 301's timeout
    sdo = [m for m in frames[detection:] if m.arbitration_id == 0x602]
    assert len(sdo) == 2 and sdo[0].data[0] >> 5 == 1  # one download initiate
    assert sdo[1].data[0] == 0x80 and bytes(sdo[1].data[4:]) == (0x05040000).to_bytes(4, "little")
    assert frames[-1].arbitration_id == 0x000 or any(
        m.arbitration_id == 0x000 and bytes(m.data) == b"\x80\x02" for m in frames[detection:])


def test_a_drive_that_ignores_our_torque_is_a_safe_stop(glue_bus, capsys):
    network, channel = glue_bus
    drives = [CanopenDrive(network, 1, ignore_torque_after=100), CanopenDrive(network, 2)]
    rc = control.main(control_args(channel, "--duration", "2"))
    summary = json.loads(capsys.readouterr().out)
    assert rc == 1
    assert summary["stop_reason"].startswith("node 1: the drive ignores our torque for 10 cycles")
    assert "bit 12 clear: target torque ignored" in summary["stop_reason"]
    for d in drives:
        _stopped_whole(d)


def test_a_drive_under_local_control_stops_the_enable_with_the_reason(glue_bus, capsys):
    network, channel = glue_bus
    drives = [CanopenDrive(network, 1, local=True), CanopenDrive(network, 2)]
    rc = control.main(control_args(channel))
    summary = json.loads(capsys.readouterr().out)
    assert rc == 1
    assert summary["stop_reason"].startswith("did not reach Operation Enabled within 2 s: "
                                             "node 1 (Switch On Disabled, statusword 0x")
    assert "bit 9 (remote) clear, the drive is under local control" in summary["stop_reason"]
    for d in drives:
        _stopped_whole(d)


def test_a_drive_that_limits_our_torque_is_a_safe_stop(glue_bus, capsys):
    """Bit 11 (internal limit active) for 10 cycles: another limit than our 0x6072 cuts
    the torque the observer believes applied."""
    network, channel = glue_bus
    drives = [CanopenDrive(network, 1, own_limit=1), CanopenDrive(network, 2)]
    rc = control.main(control_args(channel, "--duration", "2"))
    summary = json.loads(capsys.readouterr().out)
    assert rc == 1
    assert summary["stop_reason"].startswith("node 1: the drive limits our torque for 10 cycles")
    assert summary["internal_limit_cycles"]["x"] >= 10
    for d in drives:
        _stopped_whole(d)


def test_an_rpdo_mapping_that_cannot_change_is_one_line_and_nothing_armed(glue_bus):
    """RPDO1 keeps one more object (0x6060) and its mapping is read-only: refused with the
    abort's text, the stop in `finally` does not crash, no watchdog was armed."""
    network, channel = glue_bus
    from support.eds import GEAR_POLARITY

    drives = [CanopenDrive(network, 1, GEAR_POLARITY, static_rpdo=True), CanopenDrive(network, 2)]
    with pytest.raises(ServohilError) as err:
        control.main(control_args(channel))
    assert str(err.value) == ("node 1: SDO write 0x1600:0 (RPDO1 mapping) aborted by the drive: "
                              "0x06010002 attempt to write a read only object; nothing was "
                              "enabled")
    assert all(d.controlwords == [] and d.written(0x1016, 1) == [] for d in drives)
    assert 0x01 not in drives[0].nmt


def test_an_exception_in_the_loop_still_ends_in_the_whole_stop(glue_bus, monkeypatch):
    """Whatever leaves the session (here a bug in the loop, once the drives are enabled),
    its exit runs the stop sequence: quick stop, disable, watchdogs disarmed, NMT
    pre-operational."""
    network, channel = glue_bus
    drives = [CanopenDrive(network, 1), CanopenDrive(network, 2, PDO1_INVALID)]

    def broken(self, cyc):
        raise RuntimeError("a bug in the loop")

    monkeypatch.setattr(control.cyclic.Loop, "_cycles", broken)
    with pytest.raises(RuntimeError, match="a bug in the loop"):
        control.main(control_args(channel))
    for d in drives:
        assert "enabled" in d.states  # it had been enabled
        _stopped_whole(d)


def test_a_drive_that_faults_in_the_run_is_stopped_and_its_fault_named(glue_bus, capsys):
    """A drive that goes to Fault mid-run (no EMCY): the one stderr line names the fault as
    its 0x603F states it, read after the stop; the fault is left as it is (no reset)."""
    network, channel = glue_bus
    drives = [CanopenDrive(network, 1, PDO1_INVALID, fault_after=(100, 0x23A0)),
              CanopenDrive(network, 2)]
    rc = control.main(control_args(channel))
    err = capsys.readouterr().err.strip()
    assert rc == 1
    assert "node 1: drive left Operation Enabled (Fault" in err and "\n" not in err
    assert ("node 1 reports error code 0x603F = 0x23A0 (current device output side, "
            "class 0x2300)") in err
    assert drives[0].state == "fault" and drives[0].states[-1] == "fault"
    assert drives[0].get(0x603F) == 0x23A0 and drives[0].nmt[-1] == 0x80  # pre-operational
    assert not any(cw & 0x80 for cw in drives[0].controlwords)  # never a fault reset
    wait_for(lambda: drives[1].nmt and drives[1].nmt[-1] == 0x80)
    assert drives[1].state == "switch on disabled"


def test_an_emcy_from_an_enabled_drive_stops_the_run_and_is_named(glue_bus, capsys):
    """A drive that stays enabled but sends an EMCY of an error: the run stops on it, the
    line names the code, and both drives get the whole stop sequence."""
    network, channel = glue_bus
    drives = [CanopenDrive(network, 1, PDO1_INVALID),
              CanopenDrive(network, 2, emcy_after=(100, 0x4210))]
    rc = control.main(control_args(channel))
    err = capsys.readouterr().err.strip()
    assert rc == 1 and "\n" not in err
    assert "node 2: EMCY 0x4210 (device over temperature)" in err
    for d in drives:
        wait_for(lambda d=d: d.nmt and d.nmt[-1] == 0x80)
        assert d.state == "switch on disabled"
