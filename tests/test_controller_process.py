"""Our controller (CiA 402 master) against drives we did not write: canopen LocalNodes.

The drives are `support.canopen_drive.CanopenDrive`: canopen's slave with the CiA 402
glue it lacks, on our own drive.eds here (the foreign EDS files: test_foreign_drives).
"""

from __future__ import annotations

import json

import pytest
from support.canopen_drive import CanopenDrive, wait_for
from support.control_runs import control_args

from servohil.commands import control
from servohil.errors import ServohilError
from servohil.plant import machine


def test_controller_boots_enables_and_runs_against_canopen_local_nodes(glue_bus, capsys):
    network, channel = glue_bus
    drives = [CanopenDrive(network, 1), CanopenDrive(network, 2)]
    rc = control.main(control_args(channel))
    out = capsys.readouterr()
    assert rc == 0, out.err
    summary = json.loads(out.out)
    assert summary["timing"]["cycles"] == 200
    assert summary["bridged_tpdo"] == 0
    assert [d["device_type"] for d in summary["drives"]] == ["0x00020192"] * 2
    assert {d["counts_per_rev"] for d in summary["drives"]} == {250000}
    for d in drives:  # the drives hear the last frames on canopen's own thread
        wait_for(lambda d=d: d.nmt and d.nmt[-1] == 0x80)
    for d in drives:
        # NMT reset communication, start, pre-operational at the end, addressed to the node
        assert d.nmt[0] == 0x82 and 0x01 in d.nmt and d.nmt[-1] == 0x80
        # the standard enable sequence (by RPDO at SYNCs), then quick stop and disable voltage
        first = d.controlwords.index(0x06)
        assert d.controlwords[first:first + 3] == [0x06, 0x07, 0x0F]
        assert d.controlwords[-2:] == [0x02, 0x00]
        assert len(d.torques) >= 200 and any(t != 0 for t in d.torques)
        assert d.torques[-1] == 0
        assert d.get(0x6060) == 10
        # heartbeat watchdog armed, disarmed at the end
        assert d.written(0x1016, 1) == [(0x7F << 16) | control.HEARTBEAT_TIMEOUT_MS["lockstep"], 0]
        assert d.state == "switch on disabled"


def test_controller_refuses_a_drive_without_cst(glue_bus):
    network, channel = glue_bus
    drives = [CanopenDrive(network, 1), CanopenDrive(network, 2)]
    drives[0].put(0x6502, 0, 0x0000_0001)  # profile position only
    with pytest.raises(ServohilError, match="cyclic synchronous torque"):
        control.main(control_args(channel))
    assert drives[0].controlwords == [] and drives[0].writes == []  # never touched


def test_controller_reports_missing_drives(glue_bus):
    _network, channel = glue_bus
    with pytest.raises(ServohilError, match=r"no boot-up from node\(s\) \[1, 2\]"):
        control.main(control_args(channel, "--boot-timeout", "0.3"))


def test_dry_run_reads_drives_and_enables_nothing(glue_bus, capsys):
    network, channel = glue_bus
    drives = [CanopenDrive(network, 1), CanopenDrive(network, 2)]
    rc = control.main(control_args(channel, "--dry-run"))
    out = json.loads(capsys.readouterr().out)
    assert rc == 0 and out["dry_run"] is True
    assert [d["cia402"] for d in out["drives"]] == ["Switch On Disabled"] * 2
    assert [d["device_type"] for d in out["drives"]] == ["0x00020192"] * 2
    assert {d["rated_torque_mNm"] for d in out["drives"]} == {640}
    assert 0 < out["bus_load"]["load"] < 0.8
    for d in drives:
        assert d.controlwords == [] and d.torques == [] and d.writes == []
        assert d.nmt == []  # no NMT command at all: not even a reset


def test_unexpected_boot_up_stops_the_run(glue_bus, capsys):
    network, channel = glue_bus
    CanopenDrive(network, 1, reboot_after=150)
    CanopenDrive(network, 2)
    rc = control.main(control_args(channel, "--duration", "2"))
    out = json.loads(capsys.readouterr().out)
    assert rc == 1
    assert out["stop_reason"] == "node(s) [1]: unexpected boot-up (the drive reset itself)"
    assert out["timing"]["cycles"] < 2000


def test_following_error_limit_stops_the_run(glue_bus, capsys, tmp_path):
    """The glue's crude plant cannot follow the reference: a tight bound trips at once."""
    text = machine.dumps(machine.load("model")).replace(
        "[axes.y]", "[axes.x.safety]\nfollowing_error = 0.001\n\n[axes.y]", 1)
    model = tmp_path / "tight.toml"
    model.write_text(text)
    network, channel = glue_bus
    drives = [CanopenDrive(network, 1), CanopenDrive(network, 2)]
    rc = control.main(control_args(channel, "--model", str(model), "--duration", "2"))
    out = json.loads(capsys.readouterr().out)
    assert rc == 1
    assert out["stop_reason"].startswith("node 1: following error ")
    for d in drives:  # stopped safely: zero torque, quick stop, disable
        wait_for(lambda d=d: d.nmt and d.nmt[-1] == 0x80)
        assert d.torques[-1] == 0
        assert d.controlwords[-2:] == [0x02, 0x00]


def test_the_recorder_is_what_the_session_and_the_loop_ask_for(tmp_path):
    """telemetry's ControllerLog implements the controller layer's recorder protocols."""
    from servohil.controller import references
    from servohil.controller.recorder import LoopRecorder, SessionRecorder

    args = control_args("unused", "--log-dir", str(tmp_path))
    log = control._open_log(args, machine.load(args.model), ["x", "y"],
                            references.get(args.reference), 10)
    try:
        assert isinstance(log, SessionRecorder) and isinstance(log, LoopRecorder)
        assert log.lags is False
    finally:
        log.close(None)
