"""Software position limits 0x607D on the emulated drive: off by default, else a fault.

Frame by frame at scripted times (support.emulator.Script), then once with the
`canopen` package as master (BaseNode402 from our EDS) over a `virtual` bus; and the
controller's configure step, which writes the model's safety window, widened, as the
drive's hard limit.
"""

from __future__ import annotations

import math
import time
import uuid

import can
import pytest
from support.emulator import Script, make_emulator, rpdo, tpdo_fields
from test_emulator_interop import WAIT_S, master_and_emulator  # noqa: F401 (a fixture)

from servohil.controller import configuration, inspection, master
from servohil.controller.busio import MasterPort
from servohil.emulator.clock import make_clock
from servohil.emulator.process import Emulator, running
from servohil.plant import machine
from servohil.plant.machine import Safety
from servohil.protocol import objects as obj
from servohil.protocol.cia402 import State, state_from_statusword
from servohil.protocol.emcy import EmcyCode, ErrorRegister, decode_emcy
from servohil.protocol.frames import NmtCommand
from servohil.protocol.od import DataType

LIMIT = 2000  # counts: 0.05 rev, a few hundred SYNCs of push
PUSH = 300  # per mille of rated torque
MAX_SYNCS = 5000  # bound on the loops that push the axis out (never reached)


def emcys(frames, node: int = 1) -> list[tuple[int, int]]:
    """(error code, error register) of each EMCY of ``node`` among ``frames``."""
    return [(e.error_code, e.error_register) for e in
            (decode_emcy(m) for m in frames if m.arbitration_id == 0x80 + node)]


def enabled(low: int, high: int) -> tuple[Script, object]:
    """Node 1 in Operation Enabled (mode 10) with 0x607D = [low, high] written by SDO."""
    emu, bus = make_emulator()
    script = Script(emu, bus)
    script.write(1, *obj.SOFTWARE_POSITION_LIMIT_MIN, low)
    script.write(1, *obj.SOFTWARE_POSITION_LIMIT_MAX, high)
    script.enable(1)
    return script, emu.nodes[1]


def push_until_fault(script: Script, torque: int, controlword: int = 0x0F):
    """RPDO ``torque`` every SYNC until the TPDO says Fault: (TPDOs seen, last frames)."""
    seen = []
    for _ in range(MAX_SYNCS):
        script.send(rpdo(1, controlword, torque))
        frames = script.sync()
        tpdo = [tpdo_fields(m) for m in frames if m.arbitration_id == 0x181]
        seen += tpdo
        if tpdo and state_from_statusword(tpdo[0][0]) is State.FAULT:
            return seen, frames
    raise AssertionError(f"no fault within {MAX_SYNCS} SYNCs; last TPDO {seen[-1:]}")


def test_default_limits_are_off():
    script, node = enabled(0, 0)
    assert script.read(1, *obj.SOFTWARE_POSITION_LIMIT_MIN) == 0
    assert script.read(1, *obj.SOFTWARE_POSITION_LIMIT_MAX) == 0
    for _ in range(600):
        script.send(rpdo(1, 0x0F, PUSH))
        assert emcys(script.sync()) == []
    assert node.values.get_int(*obj.POSITION_ACTUAL) > 10 * LIMIT
    assert node.state is State.OPERATION_ENABLED and node.torque_permille == PUSH


@pytest.mark.parametrize("torque", [PUSH, -PUSH], ids=["max", "min"])
def test_leaving_the_window_faults_with_emcy_0x8612(torque):
    script, node = enabled(-LIMIT, LIMIT)
    seen, frames = push_until_fault(script, torque)
    *inside, (_sw, position, torque_actual) = seen
    assert all(-LIMIT <= p <= LIMIT for _, p, _ in inside)
    assert abs(position) > LIMIT and (position > 0) == (torque > 0)
    assert torque_actual == 0 and node.torque_permille == 0 and node.torque_nm == 0.0
    register = ErrorRegister.GENERIC | ErrorRegister.DEVICE_PROFILE
    assert emcys(frames) == [(EmcyCode.REFERENCE_LIMIT, register)]
    ids = [m.arbitration_id for m in frames]
    assert ids.index(0x81) < ids.index(0x181)  # the EMCY before the TPDO that shows Fault
    assert script.read(1, *obj.ERROR_CODE) == 0x8612
    assert script.read(1, *obj.ERROR_REGISTER) == register
    reasons = [e[2] for e in node.events.entries if e[1] == "fault"]
    assert reasons == [f"position {position} outside the software position limits "
                       f"[{-LIMIT}, {LIMIT}] (0x607D)"]


def test_fault_reset_only_by_the_standard_sequence():
    """Bit 7 held high while the fault comes resets nothing; only its rising edge does,
    and a drive enabled again outside the window faults again."""
    script, node = enabled(-LIMIT, LIMIT)
    script.send(rpdo(1, 0x8F, 0))  # enable operation with bit 7 already set: no effect
    script.sync()
    assert node.state is State.OPERATION_ENABLED
    push_until_fault(script, PUSH, controlword=0x8F)
    for cw in (0x8F, 0x0F, 0x06, 0x07):  # no rising edge of bit 7: stays Fault
        script.send(rpdo(1, cw, PUSH))
        assert emcys(script.sync()) == []
        assert node.state is State.FAULT and node.torque_permille == 0
    script.send(rpdo(1, 0x80))  # the rising edge: transition 15
    frames = script.sync()
    assert node.state is State.SWITCH_ON_DISABLED
    assert emcys(frames) == [(EmcyCode.NO_ERROR, 0)]
    assert script.read(1, *obj.ERROR_CODE) == 0
    for cw in (0x06, 0x07, 0x0F):  # enabled again, still outside the window
        script.send(rpdo(1, cw, 0))
        script.sync()
    frames = script.sync()
    assert node.state is State.FAULT
    assert [c for c, _ in emcys(frames)] == [EmcyCode.REFERENCE_LIMIT]
    # a window that holds the position again: reset and enable stay enabled
    script.write(1, *obj.SOFTWARE_POSITION_LIMIT_MAX, 100 * LIMIT)
    for cw in (0x80, 0x06, 0x07, 0x0F, 0x0F, 0x0F):
        script.send(rpdo(1, cw, 0))
        script.sync()
    assert node.state is State.OPERATION_ENABLED


def test_an_empty_window_fails_closed():
    script, node = enabled(LIMIT, -LIMIT)  # min > max: no position is inside
    assert node.state is State.OPERATION_ENABLED  # since this SYNC's apply step
    assert [c for c, _ in emcys(script.sync())] == [EmcyCode.REFERENCE_LIMIT]
    assert node.state is State.FAULT
    assert any(e[1] == "fault" and "0x607D" in e[2] for e in node.events.entries)


def test_limits_do_not_act_outside_operation_enabled():
    emu, bus = make_emulator()
    script = Script(emu, bus)
    script.write(1, *obj.SOFTWARE_POSITION_LIMIT_MIN, 10)  # 0 is outside [10, 20]
    script.write(1, *obj.SOFTWARE_POSITION_LIMIT_MAX, 20)
    script.nmt(NmtCommand.START, 1)
    for cw in (0x06, 0x07):
        script.send(rpdo(1, cw))
        assert emcys(script.sync()) == []
    assert emu.nodes[1].state is State.SWITCHED_ON


def test_canopen_master_sets_limits_and_sees_the_fault(master_and_emulator):  # noqa: F811
    """BaseNode402 writes 0x607D by SDO, drives out of the window, gets EMCY and Fault,
    and resets the fault with its own state machine (controlword 0x80)."""
    network, drive, emu = master_and_emulator
    drive.nmt.state = "RESET"
    drive.nmt.wait_for_bootup(WAIT_S)
    drive.sdo[0x607D][1].raw = -3000
    drive.sdo[0x607D][2].raw = 3000
    assert (drive.sdo[0x607D][1].raw, drive.sdo[0x607D][2].raw) == (-3000, 3000)

    drive.nmt.state = "PRE-OPERATIONAL"
    drive.setup_402_state_machine()
    network.sync.start(0.005)
    drive.nmt.state = "OPERATIONAL"
    drive.rpdo[1]["Target torque"].raw = 0
    drive.rpdo[1].start(0.005)
    drive.op_mode = "CYCLIC SYNCHRONOUS TORQUE"
    drive.state = "OPERATION ENABLED"
    assert drive.state == "OPERATION ENABLED"

    drive.rpdo[1]["Target torque"].raw = 100
    emcy = drive.emcy.wait(0x8612, WAIT_S)
    assert emcy is not None and emcy.code == 0x8612
    deadline = time.monotonic() + WAIT_S
    while drive.state != "FAULT" and time.monotonic() < deadline:
        drive.tpdo[1].wait_for_reception(WAIT_S)
    assert drive.state == "FAULT"
    assert drive.tpdo[1]["Position actual value"].raw > 3000
    assert drive.tpdo[1]["Torque actual value"].raw == 0
    assert drive.sdo[0x603F].raw == 0x8612
    assert emu.nodes[1].summary()["cia402"] == "Fault"

    drive.rpdo[1]["Target torque"].raw = 0
    drive.state = "SWITCH ON DISABLED"  # canopen's transition 15: controlword 0x80
    assert drive.state == "SWITCH ON DISABLED"
    assert drive.sdo[0x603F].raw == 0
    assert emu.summary()["frames"]["bad"].get("internal_error", 0) == 0


def test_hard_limits_are_the_safety_window_widened():
    d = inspection.Drive(node_id=1, axis="x", counts_per_rev=250_000)
    assert configuration.position_limits(d, Safety()) == (-2_750_000, 2_750_000)  # ±11 rev
    # [0, 1 rev]: centre 0.5 rev, half-width 0.55 rev
    assert configuration.position_limits(d, Safety(position_min=0.0, position_max=2 * math.pi)) == (
        -12_500, 262_500)
    tiny = configuration.position_limits(d, Safety(position_min=0.0, position_max=1e-9))
    assert tiny != (0, 0) and tiny[0] < tiny[1]  # (0, 0) would switch them off
    huge = Safety(position_min=-1e12, position_max=1e12)
    assert configuration.position_limits(d, huge) == (-(1 << 31), (1 << 31) - 1)


def test_configure_writes_the_hard_limits_the_drive_then_holds():
    channel = f"limits-configure-{uuid.uuid4()}"
    plant = machine.load("plant")
    emu = Emulator(can.Bus(interface="virtual", channel=channel), plant,
                   make_clock("lockstep", 1e-3, 10))
    bus = can.Bus(interface="virtual", channel=channel)
    port = MasterPort(bus, [1, 2])
    safety = Safety(position_min=-math.pi, position_max=3 * math.pi)
    try:
        with running(emu):
            master.boot(port)
            for name in ("x", "y"):
                d = inspection.inspect(port, plant.axis(name).node_id, name)
                configuration.configure(port, d, 0, 0, safety)
                want = configuration.position_limits(d, safety)
                assert want == (-150_000, 400_000)  # centre 0.5 rev, half 1.1 rev
                got = tuple(port.read(d.node_id, *key, DataType.INTEGER32)
                            for key in (obj.SOFTWARE_POSITION_LIMIT_MIN,
                                        obj.SOFTWARE_POSITION_LIMIT_MAX))
                assert got == want
                node = emu.nodes[d.node_id]
                assert (node.values.get_int(*obj.SOFTWARE_POSITION_LIMIT_MIN),
                        node.values.get_int(*obj.SOFTWARE_POSITION_LIMIT_MAX)) == want
    finally:
        bus.shutdown()
        emu.bus.shutdown()
