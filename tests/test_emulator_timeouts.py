"""Communication watchdogs: armed only by the master, EMCY + 0x6007 reaction when they fire.

Deterministic: the master is scripted at explicit times (support.emulator.Script).
One test at the end runs the real loop on a thread against wall-clock time.
"""

import time
import uuid

import can
import pytest
from support.emulator import Script, make_emulator, rpdo

from servohil.emulator.clock import make_clock
from servohil.emulator.process import Emulator, running
from servohil.plant import machine
from servohil.protocol import objects as obj
from servohil.protocol.cia402 import State
from servohil.protocol.emcy import decode_emcy
from servohil.protocol.frames import (
    NmtCommand,
    encode_heartbeat,
    encode_nmt,
    encode_sdo_request,
    encode_sync,
)

CYCLE_US = 1000
PERIODS = 5
MASTER = 0x7F
PERIODS_LIVE = 100  # 100 ms: the scripted master's SDO exchanges take a few ms each


def emcys(frames, node=1):
    return [decode_emcy(m).error_code for m in frames if m.arbitration_id == 0x80 + node]


def armed_script(option: int = 1, *, heartbeat_ms: int = 0, cycle_us: int = CYCLE_US):
    emu, bus = make_emulator()
    script = Script(emu, bus)
    script.write(1, *obj.COMMUNICATION_CYCLE_PERIOD, cycle_us)
    script.write(1, *obj.COMMUNICATION_TIMEOUT_PERIODS, PERIODS)
    script.write(1, *obj.ABORT_CONNECTION_OPTION, option)
    if heartbeat_ms:
        script.write(1, *obj.CONSUMER_HEARTBEAT_TIME,
                     obj.consumer_heartbeat_entry(MASTER, heartbeat_ms))
        script.send(encode_heartbeat(MASTER, 0x05))
    script.enable(1)
    for _ in range(5):
        script.send(rpdo(1, 0x0F, 200))
        script.sync()
        if heartbeat_ms:
            script.send(encode_heartbeat(MASTER, 0x05))
    node = emu.nodes[1]
    assert node.state is State.OPERATION_ENABLED and node.torque_permille == 200
    return script, node


def silence(script, seconds: float, step: float = 2e-4) -> list:
    """Let time pass without SYNC or RPDO; the frames the emulator sent."""
    sent = []
    for _ in range(round(seconds / step)):
        sent += script.at(step)
    return sent


def test_sync_loss_faults_sends_emcy_and_zeroes_torque():
    script, node = armed_script()
    timeout = PERIODS * CYCLE_US * 1e-6
    assert emcys(silence(script, 0.9 * timeout)) == []
    assert node.state is State.OPERATION_ENABLED
    sent = silence(script, 0.2 * timeout)
    assert emcys(sent) == [0x8100]
    emcy = decode_emcy(next(m for m in sent if m.arbitration_id == 0x81))
    assert emcy.error_register == 0x11  # generic + communication
    assert node.state is State.FAULT and node.torque_permille == 0
    assert script.read(1, *obj.ERROR_CODE) == 0x8100
    assert script.read(1, *obj.ERROR_REGISTER) == 0x11
    assert script.read(1, *obj.TORQUE_ACTUAL) == 0
    names = [e[1] for e in node.events.entries]
    assert names[-6:] == ["timeout", "emcy", "abort_connection", "fault", "cia402", "cia402"]
    assert emu_state(script, 2) is State.SWITCH_ON_DISABLED  # the other node is unarmed


def emu_state(script, node):
    return script.emu.nodes[node].state


def test_rpdo_loss_with_syncs_running():
    script, node = armed_script()
    for _ in range(PERIODS - 1):
        assert emcys(script.sync()) == []
    assert node.torque_permille == 200
    assert emcys(script.sync()) == [0x8250]  # the N-th SYNC in a row without RPDO1
    assert node.state is State.FAULT and node.torque_permille == 0


def test_heartbeat_loss():
    script, node = armed_script(heartbeat_ms=50, cycle_us=0)  # SYNC watchdog off
    sent = []
    for _ in range(40):  # SYNC and RPDO keep coming, the master's heartbeat does not
        script.send(rpdo(1, 0x0F, 200))
        sent += script.sync(dt=2e-3)
    assert emcys(sent) == [0x8130]
    assert node.state is State.FAULT and node.torque_permille == 0
    assert script.read(1, *obj.ERROR_CODE) == 0x8130


@pytest.mark.parametrize(("option", "state", "torque"), [
    (0, State.OPERATION_ENABLED, 200),
    (2, State.SWITCH_ON_DISABLED, 0),
    (3, State.SWITCH_ON_DISABLED, 0),
])
def test_abort_connection_option_code(option, state, torque):
    script, node = armed_script(option)
    sent = silence(script, 2 * PERIODS * CYCLE_US * 1e-6)
    assert emcys(sent) == [0x8100]  # once, not every poll
    assert node.state is state and node.torque_permille == torque
    # SYNC comes back: the communication error of a non-fault reaction goes away.
    assert emcys(script.sync()) == [0x0000]
    assert script.read(1, *obj.ERROR_CODE) == 0


def unarmed_enabled():
    """Node 1 enabled with torque 200 by a master that set up no watchdog."""
    emu, bus = make_emulator()
    script = Script(emu, bus)
    script.enable(1)
    script.send(rpdo(1, 0x0F, 200))
    script.sync()
    return script, emu.nodes[1]


def test_nothing_armed_no_fault():
    script, node = unarmed_enabled()
    sent = silence(script, 1.0, step=5e-3)
    assert emcys(sent) == []
    assert node.state is State.OPERATION_ENABLED and node.torque_permille == 200


def test_0x1006_without_0x2100_periods_is_off():
    emu, bus = make_emulator()
    script = Script(emu, bus)
    script.write(1, *obj.COMMUNICATION_CYCLE_PERIOD, CYCLE_US)
    script.write(1, *obj.COMMUNICATION_TIMEOUT_PERIODS, 0)
    script.enable(1)
    assert emcys(silence(script, 0.1, step=1e-3)) == []
    assert emu.nodes[1].state is State.OPERATION_ENABLED


def test_fault_reset_only_by_the_standard_sequence():
    script, node = armed_script()
    silence(script, 2 * PERIODS * CYCLE_US * 1e-6)
    assert node.state is State.FAULT
    script.send(rpdo(1, 0x0F, 200))  # enable while faulted: ignored
    script.sync()
    assert node.state is State.FAULT
    script.send(rpdo(1, 0x80))  # bit 7 rising edge: transition 15
    sent = script.sync()
    assert node.state is State.SWITCH_ON_DISABLED
    assert emcys(sent) == [0x0000]
    assert script.read(1, *obj.ERROR_CODE) == 0 and script.read(1, *obj.ERROR_REGISTER) == 0
    for cw in (0x06, 0x07, 0x0F):
        script.send(rpdo(1, cw, 150))
        script.sync()
    assert node.state is State.OPERATION_ENABLED and node.torque_permille == 150


def test_nmt_stop_while_enabled_reacts_as_0x6007():
    script, node = unarmed_enabled()
    script.nmt(NmtCommand.STOP, 1)
    assert node.state is State.FAULT and node.torque_permille == 0


def test_watchdog_in_the_running_loop_on_a_virtual_bus():
    """The real loop: a master enables over SDO, SYNCs at 1 ms, then falls silent."""
    channel = f"emu-timeout-{uuid.uuid4()}"
    emu = Emulator(can.Bus(interface="virtual", channel=channel), machine.load("plant"),
                   make_clock("lockstep", 1e-3, 10))
    master = can.Bus(interface="virtual", channel=channel)
    try:
        with running(emu):
            def sdo(index, sub, value, size):
                cmd = {1: 0x2F, 2: 0x2B, 4: 0x23}[size]
                payload = bytes([cmd]) + index.to_bytes(2, "little") + bytes([sub])
                master.send(encode_sdo_request(1, payload + value.to_bytes(4, "little")))
                time.sleep(0.005)

            master.send(encode_nmt(NmtCommand.START, 1))
            sdo(0x6060, 0, 10, 1)
            sdo(0x1006, 0, CYCLE_US, 4)
            sdo(0x2100, 0, PERIODS_LIVE, 2)
            for cw in (0x06, 0x07, 0x0F):
                sdo(0x6040, 0, cw, 2)
            sdo(0x6071, 0, 100, 2)
            for _ in range(50):
                master.send(encode_sync())
                last_sync = time.monotonic() - emu.t0
                time.sleep(CYCLE_US * 1e-6)
            deadline = time.monotonic() + 5.0
            emcy = None
            while emcy is None and time.monotonic() < deadline:
                msg = master.recv(0.1)
                if msg is not None and msg.arbitration_id == 0x81:
                    emcy = decode_emcy(msg)
    finally:
        master.shutdown()
        emu.bus.shutdown()
    assert emcy is not None and emcy.error_code == 0x8100
    node = emu.nodes[1]
    assert node.state is State.FAULT and node.torque_permille == 0
    fired = next(e[0] for e in node.events.entries if e[1] == "timeout")
    configured = PERIODS_LIVE * CYCLE_US * 1e-6
    assert fired >= last_sync + configured  # never early; how late is printed, not asserted
    print(f"watchdog fired {1e3 * (fired - last_sync):.2f} ms after the last SYNC "
          f"(configured {1e3 * configured:g} ms)")
