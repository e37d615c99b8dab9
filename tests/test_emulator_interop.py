"""The `canopen` package as master (BaseNode402 from the drive's EDS) against our emulator,
as our own drive and impersonating foreign ones.

The emulator loop runs on a thread on a `virtual` bus; canopen's Network is the other end:
boot (NMT reset node, boot-up), identity and scaling over SDO, the CiA 402 state machine
walked to Operation Enabled by canopen's own logic (controlword by RPDO, statusword from
TPDO), mode 10, then torque by RPDO with canopen's SYNC producer, and the position moving
in canopen's received TPDOs.
"""

import contextlib
import time
import uuid

import can
import canopen
import pytest
from support.canopen_drive import network as canopen_network
from support.eds import FOREIGN

from servohil.emulator.clock import make_clock
from servohil.emulator.process import Emulator, running
from servohil.plant import machine
from servohil.protocol.od import EDS_PATH, load_od

CYCLE_S = 0.005  # canopen's SYNC and RPDO threads; slow enough for a loaded CI host
WAIT_S = 5.0  # upper bound for things to arrive; never asserted on


@contextlib.contextmanager
def canopen_master(eds=None):
    """canopen's Network and a BaseNode402 from the drive's EDS, against our emulator (our
    own drive, or impersonating the drive of `eds`) running on a thread."""
    channel = f"emu-interop-{uuid.uuid4()}"
    emu = Emulator(can.Bus(interface="virtual", channel=channel), machine.load("plant"),
                   make_clock("lockstep", 1e-3, 10), eds=eds)
    network = canopen_network(channel)
    drive = canopen.BaseNode402(1, str(eds or EDS_PATH))
    drive.sdo.RESPONSE_TIMEOUT = WAIT_S
    drive.TIMEOUT_SWITCH_STATE_SINGLE = drive.TIMEOUT_SWITCH_STATE_FINAL = WAIT_S
    drive.TIMEOUT_SWITCH_OP_MODE = WAIT_S
    network.add_node(drive)
    try:
        with running(emu):
            yield network, drive, emu
    finally:
        network.sync.stop()
        for pdo in drive.rpdo.values():
            pdo.stop()
        network.disconnect()
        emu.bus.shutdown()


@pytest.fixture
def master_and_emulator():
    with canopen_master() as parts:
        yield parts


def test_canopen_master_drives_the_emulator(master_and_emulator):
    network, drive, emu = master_and_emulator
    drive.nmt.state = "RESET"
    drive.nmt.wait_for_bootup(WAIT_S)

    # Identity and scaling.
    assert drive.sdo[0x1000].raw == 0x00020192
    assert [drive.sdo[0x1018][i].raw for i in (1, 2, 3, 4)] == [0, 1, 0x00010000, 1]
    assert drive.sdo["Manufacturer device name"].raw == "servohil drive emulator"
    assert drive.sdo[0x608F][1].raw == 250000 and drive.sdo[0x608F][2].raw == 1
    assert drive.sdo[0x6076].raw == 640
    assert drive.sdo[0x6072].raw == 2968
    assert drive.is_op_mode_supported("CYCLIC SYNCHRONOUS TORQUE")

    # canopen reads our PDO configuration and finds statusword/controlword mapped.
    drive.nmt.state = "PRE-OPERATIONAL"
    drive.setup_402_state_machine()
    assert [v.index for v in drive.tpdo[1].map] == [0x6041, 0x6064, 0x6077]
    assert [v.index for v in drive.rpdo[1].map] == [0x6040, 0x6071]

    network.sync.start(CYCLE_S)
    drive.nmt.state = "OPERATIONAL"
    drive.rpdo[1]["Target torque"].raw = 0
    drive.rpdo[1].start(CYCLE_S)
    drive.op_mode = "CYCLIC SYNCHRONOUS TORQUE"
    assert drive.sdo[0x6061].raw == 10
    assert drive.op_mode == "CYCLIC SYNCHRONOUS TORQUE"

    drive.state = "OPERATION ENABLED"
    assert drive.state == "OPERATION ENABLED"
    assert emu.nodes[1].summary()["cia402"] == "Operation Enabled"

    start = drive.tpdo[1]["Position actual value"].raw
    drive.rpdo[1]["Target torque"].raw = 40  # 25.6 mN m, well above the friction
    deadline = time.monotonic() + WAIT_S
    moved = start
    while moved - start < 1000 and time.monotonic() < deadline:
        drive.tpdo[1].wait_for_reception(WAIT_S)
        moved = drive.tpdo[1]["Position actual value"].raw
    assert moved - start >= 1000
    assert drive.tpdo[1]["Torque actual value"].raw == 40

    drive.rpdo[1]["Target torque"].raw = 0
    drive.state = "SWITCH ON DISABLED"
    drive.tpdo[1].wait_for_reception(WAIT_S)
    assert drive.tpdo[1]["Torque actual value"].raw == 0
    summary = emu.summary()
    assert summary["frames"]["bad"].get("internal_error", 0) == 0
    assert summary["frames"]["received"]["sync"] > 0


@pytest.mark.parametrize("eds", FOREIGN, ids=lambda p: p.stem)
def test_canopen_master_configures_and_runs_a_foreign_emulated_drive(eds):
    """canopen, built from the foreign EDS, reads the emulated drive's PDO configuration
    back as the EDS has it, remaps it as a CST master would (canopen's own save(): the
    CiA 301 order), and drives it to Operation Enabled and torque."""
    od = load_od(eds)
    with canopen_master(eds) as (network, drive, emu):
        drive.nmt.state = "RESET"
        drive.nmt.wait_for_bootup(WAIT_S)
        assert drive.sdo[0x6076].raw == od[(0x6076, 0)].default
        with pytest.raises(canopen.SdoAbortedError) as info:
            drive.sdo.upload(0x2100, 0)  # our drive's object, not this one's
        assert info.value.code == 0x06020000

        drive.tpdo.read()
        drive.rpdo.read()
        for pdo, base in ((drive.tpdo, 0x1800), (drive.rpdo, 0x1400)):
            for n, pdo_map in pdo.map.items():
                mapping = base + 0x200 + n - 1
                count = od[(mapping, 0)].default
                assert [v.index for v in pdo_map.map] == [
                    od[(mapping, s)].default >> 16 for s in range(1, count + 1)]
                assert pdo_map.trans_type == od[(base + n - 1, 2)].default
                assert pdo_map.enabled == (not od[(base + n - 1, 1)].default >> 31)

        for pdo, entries in ((drive.tpdo, (0x6041, 0x6064)), (drive.rpdo, (0x6040, 0x6071))):
            for n, pdo_map in pdo.map.items():
                pdo_map.clear()
                pdo_map.enabled = n == 1
                if n == 1:
                    for index in entries:
                        pdo_map.add_variable(index)
                    pdo_map.trans_type = 1
        drive.tpdo.save()
        drive.rpdo.save()
        assert emu.summary()["frames"]["bad"].get("internal_error", 0) == 0
        drive.setup_402_state_machine()  # reads the new configuration back
        assert [v.index for v in drive.tpdo[1].map] == [0x6041, 0x6064]
        assert drive.tpdo[1].trans_type == 1 and not drive.tpdo[2].enabled

        network.sync.start(CYCLE_S)
        drive.nmt.state = "OPERATIONAL"
        drive.rpdo[1]["Target torque"].raw = 0
        drive.rpdo[1].start(CYCLE_S)
        drive.op_mode = "CYCLIC SYNCHRONOUS TORQUE"
        drive.state = "OPERATION ENABLED"
        assert emu.nodes[1].summary()["cia402"] == "Operation Enabled"

        start = drive.tpdo[1]["Position actual value"].raw
        drive.rpdo[1]["Target torque"].raw = 40
        deadline = time.monotonic() + WAIT_S
        moved = start
        while moved - start < 1000 and time.monotonic() < deadline:
            drive.tpdo[1].wait_for_reception(WAIT_S)
            moved = drive.tpdo[1]["Position actual value"].raw
        assert moved - start >= 1000  # positive torque, position up (polarity too)
        drive.rpdo[1]["Target torque"].raw = 0
        drive.state = "SWITCH ON DISABLED"
