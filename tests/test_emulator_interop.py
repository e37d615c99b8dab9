"""The `canopen` package as master (BaseNode402 from our drive.eds) against our emulator.

The emulator loop runs on a thread on a `virtual` bus; canopen's Network is the other end:
boot (NMT reset node, boot-up), identity and scaling over SDO, the CiA 402 state machine
walked to Operation Enabled by canopen's own logic (controlword by RPDO, statusword from
TPDO), mode 10, then torque by RPDO with canopen's SYNC producer, and the position moving
in canopen's received TPDOs.
"""

import time
import uuid

import can
import canopen
import pytest

from servohil.emulator.clock import make_clock
from servohil.emulator.process import Emulator, running
from servohil.plant import machine
from servohil.protocol.od import EDS_PATH

CYCLE_S = 0.005  # canopen's SYNC and RPDO threads; slow enough for a loaded CI host
WAIT_S = 5.0  # upper bound for things to arrive; never asserted on


@pytest.fixture
def master_and_emulator():
    channel = f"emu-interop-{uuid.uuid4()}"
    emu = Emulator(can.Bus(interface="virtual", channel=channel), machine.load("plant"),
                   make_clock("lockstep", 1e-3, 10))
    network = canopen.Network()
    network.NOTIFIER_CYCLE = 0.02
    network.connect(interface="virtual", channel=channel)
    drive = canopen.BaseNode402(1, str(EDS_PATH))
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
