"""Our controller (CiA 402 master) against drives we did not write: canopen LocalNodes.

canopen's slave side answers SDO from the object dictionary of our EDS but neither runs
a CiA 402 state machine, nor routes RPDOs, nor sends TPDOs on SYNC, nor a boot-up on
NMT reset; the small glue below adds exactly that, with its own minimal state table.
"""

from __future__ import annotations

import argparse
import itertools
import struct
import threading
import time

import canopen
import pytest

from servohil.commands import control
from servohil.errors import ServohilError
from servohil.protocol.od import EDS_PATH

_channels = itertools.count()

# controlword (masked) -> statusword, the CiA 402 patterns for the states the master visits
GLUE_STATES = {0x06: 0x0021, 0x07: 0x0023, 0x0F: 0x0027, 0x02: 0x0007, 0x00: 0x0040}


class GlueDrive:
    """A canopen LocalNode made to behave like a CST drive, for the test."""

    def __init__(self, network: canopen.Network, node_id: int, cst: bool = True,
                 reboot_after: int | None = None) -> None:
        self.node = canopen.LocalNode(node_id, str(EDS_PATH))
        network.add_node(self.node)
        self.network = network
        self.id = node_id
        self.lock = threading.Lock()
        self.controlwords: list[int] = []
        self.torques: list[int] = []
        self.nmt: list[int] = []
        self.writes: list[tuple[int, int, bytes]] = []
        self.position = 0
        self.torque = 0
        self.statusword = 0x0040
        self.syncs = 0
        self.reboot_after = reboot_after
        if not cst:
            self.node.sdo[0x6502].raw = 0x0000_0001  # profile position only
        self.node.sdo[0x6041].raw = self.statusword
        self.node.add_write_callback(self._on_write)
        network.subscribe(0x000, self._on_nmt)
        network.subscribe(0x080, self._on_sync)
        network.subscribe(0x200 + node_id, self._on_rpdo)

    def _controlword(self, cw: int) -> None:
        self.controlwords.append(cw)
        if cw in GLUE_STATES:
            self.statusword = GLUE_STATES[cw]
            self.node.sdo[0x6041].raw = self.statusword

    def _on_write(self, index, subindex, od, data):
        self.writes.append((index, subindex, bytes(data)))
        if index == 0x6040:
            self._controlword(struct.unpack("<H", data)[0])
        if index == 0x6060:
            self.node.sdo[0x6061].raw = struct.unpack("<b", data)[0]

    def _on_nmt(self, can_id, data, timestamp):
        if data[1] in (0, self.id):
            self.nmt.append(data[0])
            if data[0] in (0x81, 0x82):
                self.network.send_message(0x700 + self.id, [0x00])

    def _on_rpdo(self, can_id, data, timestamp):
        cw, torque = struct.unpack("<Hh", bytes(data))
        with self.lock:
            self.torque = torque
            self.torques.append(torque)
            if not self.controlwords or cw != self.controlwords[-1]:
                self._controlword(cw)

    def _on_sync(self, can_id, data, timestamp):
        self.syncs += 1
        if self.reboot_after is not None and self.syncs == self.reboot_after:
            self.statusword = 0x0040  # a reset drive is back in Switch On Disabled
            self.network.send_message(0x700 + self.id, [0x00])
            return
        with self.lock:
            self.position += self.torque  # a crude "plant": counts follow torque
            payload = struct.pack("<HiH", self.statusword, self.position, 0)
        self.network.send_message(0x180 + self.id, payload)


@pytest.fixture
def glue_bus():
    channel = f"servohil-test-ctrl-{next(_channels)}"
    network = canopen.Network()
    network.connect(interface="virtual", channel=channel)
    yield network, channel
    network.disconnect()


def _wait_for(condition, seconds: float = 5.0) -> None:
    end = time.monotonic() + seconds
    while not condition() and time.monotonic() < end:
        time.sleep(0.01)


def _args(channel: str, *extra: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    control.add_arguments(p)
    return p.parse_args(["--bus", f"virtual:{channel}", "--clock", "lockstep", "--duration",
                         "0.2", "--json", "--boot-timeout", "3", *extra])


def test_controller_boots_enables_and_runs_against_canopen_local_nodes(glue_bus, capsys):
    network, channel = glue_bus
    drives = [GlueDrive(network, 1), GlueDrive(network, 2)]
    rc = control.main(_args(channel))
    out = capsys.readouterr()
    assert rc == 0, out.err
    import json

    summary = json.loads(out.out)
    assert summary["timing"]["cycles"] == 200
    assert summary["bridged_tpdo"] == 0
    assert [d["device_type"] for d in summary["drives"]] == ["0x00020192"] * 2
    assert {d["counts_per_rev"] for d in summary["drives"]} == {250000}
    for d in drives:  # the glue hears the last frames on canopen's own thread
        _wait_for(lambda d=d: d.nmt and d.nmt[-1] == 0x80)
    for d in drives:
        # NMT reset communication, start, pre-operational at the end
        assert d.nmt[0] == 0x82 and 0x01 in d.nmt and d.nmt[-1] == 0x80
        # the standard enable sequence (by RPDO at SYNCs), then quick stop and disable voltage
        first = d.controlwords.index(0x06)
        assert d.controlwords[first:first + 3] == [0x06, 0x07, 0x0F]
        assert d.controlwords[-2:] == [0x02, 0x00]
        assert len(d.torques) >= 200 and any(t != 0 for t in d.torques)
        assert d.torques[-1] == 0
        assert d.node.sdo[0x6060].raw == 10
        hb = [int.from_bytes(v, "little") for i, sub, v in d.writes if (i, sub) == (0x1016, 1)]
        assert hb == [(0x7F << 16) | 200, 0]  # heartbeat watchdog armed, disarmed at the end


def test_controller_refuses_a_drive_without_cst(glue_bus):
    network, channel = glue_bus
    drives = [GlueDrive(network, 1, cst=False), GlueDrive(network, 2)]
    with pytest.raises(ServohilError, match="cyclic synchronous torque"):
        control.main(_args(channel))
    assert drives[0].controlwords == []  # never enabled


def test_controller_reports_missing_drives(glue_bus):
    _network, channel = glue_bus
    with pytest.raises(ServohilError, match=r"no boot-up from node\(s\) \[1, 2\]"):
        control.main(_args(channel, "--boot-timeout", "0.3"))


def test_dry_run_reads_drives_and_enables_nothing(glue_bus, capsys):
    import json

    network, channel = glue_bus
    drives = [GlueDrive(network, 1), GlueDrive(network, 2)]
    rc = control.main(_args(channel, "--dry-run"))
    out = json.loads(capsys.readouterr().out)
    assert rc == 0 and out["dry_run"] is True
    assert [d["cia402"] for d in out["drives"]] == ["Switch On Disabled"] * 2
    assert [d["device_type"] for d in out["drives"]] == ["0x00020192"] * 2
    assert {d["rated_torque_mNm"] for d in out["drives"]} == {640}
    for d in drives:
        assert d.controlwords == [] and d.torques == []  # nothing enabled, no torque sent
        assert 0x01 not in d.nmt  # never started


def test_unexpected_boot_up_stops_the_run(glue_bus, capsys):
    import json

    network, channel = glue_bus
    GlueDrive(network, 1, reboot_after=150)
    GlueDrive(network, 2)
    rc = control.main(_args(channel, "--duration", "2"))
    out = json.loads(capsys.readouterr().out)
    assert rc == 1
    assert out["stop_reason"] == "node(s) [1]: unexpected boot-up (the drive reset itself)"
    assert out["timing"]["cycles"] < 2000


def test_following_error_limit_stops_the_run(glue_bus, capsys, tmp_path):
    """The glue's crude plant cannot follow the reference: a tight bound trips at once."""
    import json

    from servohil.plant import machine

    text = machine.dumps(machine.load("model")).replace(
        "[axes.y]", "[axes.x.safety]\nfollowing_error = 0.001\n\n[axes.y]", 1)
    model = tmp_path / "tight.toml"
    model.write_text(text)
    network, channel = glue_bus
    drives = [GlueDrive(network, 1), GlueDrive(network, 2)]
    rc = control.main(_args(channel, "--model", str(model), "--duration", "2"))
    out = json.loads(capsys.readouterr().out)
    assert rc == 1
    assert out["stop_reason"].startswith("node 1: following error ")
    for d in drives:  # stopped safely: zero torque, quick stop, disable
        _wait_for(lambda d=d: d.nmt and d.nmt[-1] == 0x80)
        assert d.torques[-1] == 0
        assert d.controlwords[-2:] == [0x02, 0x00]
