"""Drive-node logic of the emulator, frame by frame at scripted times (no threads)."""

import itertools
import math

import can
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from support.emulator import PERIOD, Script, make_emulator, rpdo

from servohil.plant import dynamics, machine
from servohil.protocol import cia402
from servohil.protocol import objects as obj
from servohil.protocol.cia402 import State
from servohil.protocol.frames import (
    NmtCommand,
    decode_heartbeat,
    decode_sdo_response,
    encode_heartbeat,
    encode_sdo_request,
    message,
)
from servohil.protocol.sdo_abort import AbortCode
from servohil.protocol.sdo_client import RemoteSdoAbort

PLANT = machine.load("plant")


@pytest.fixture
def script():
    emu, bus = make_emulator()
    return Script(emu, bus)


def test_boot_up_then_pre_operational_and_switch_on_disabled():
    emu, bus = make_emulator()
    emu.boot(0.0)
    sent = bus.take()
    assert [(m.arbitration_id, bytes(m.data)) for m in sent] == [(0x701, b"\x00"), (0x702, b"\x00")]
    for node in emu.nodes.values():
        assert node.summary()["nmt"] == "pre-operational"
        assert node.state is State.SWITCH_ON_DISABLED
        assert cia402.state_from_statusword(node.values.get_int(*obj.STATUSWORD)) is (
            State.SWITCH_ON_DISABLED)


def test_identity_and_scaling_over_sdo(script):
    axis = PLANT.axes["x"]
    assert script.read(1, 0x1000) == 0x00020192
    assert script.read(1, 0x1018, 1) == 0
    assert script.read(1, 0x1018, 2) == 1
    assert script.read(1, 0x1008) == "servohil drive emulator"
    assert script.read(1, *obj.ENCODER_INCREMENTS) == axis.encoder_counts
    assert script.read(1, *obj.MOTOR_REVOLUTIONS) == 1
    assert script.read(1, *obj.RATED_TORQUE) == round(axis.rated_torque * 1000) == 640
    assert script.read(2, *obj.MAX_TORQUE) == math.floor(axis.max_torque / axis.rated_torque * 1000)
    assert script.read(1, *obj.SUPPORTED_DRIVE_MODES) & obj.CST_SUPPORTED_BIT
    assert script.read(1, *obj.COMMUNICATION_TIMEOUT_PERIODS) == 20


def test_nmt_transitions_and_pdos_only_when_operational(script):
    assert script.tpdos() == {}  # pre-operational: no PDOs
    script.nmt(NmtCommand.START, 1)
    assert set(script.tpdos()) == {1}
    script.nmt(NmtCommand.START)  # node 0 = all
    assert set(script.tpdos()) == {1, 2}
    script.nmt(NmtCommand.STOP, 2)
    assert set(script.tpdos()) == {1}
    # Stopped: no SDO either (ignored, counted), NMT still taken.
    assert script.send(encode_sdo_request(2, bytes([0x40, 0, 0x10, 0, 0, 0, 0, 0]))) == []
    assert script.emu.bad["sdo_not_served"] == 1
    script.nmt(NmtCommand.ENTER_PRE_OPERATIONAL)
    assert script.tpdos() == {}
    assert script.read(2, 0x1000) == 0x00020192
    assert [n.summary()["nmt"] for n in script.emu.nodes.values()] == ["pre-operational"] * 2


def test_rpdo_ignored_unless_operational(script):
    script.send(rpdo(1, 0x06))
    script.sync()
    assert script.emu.nodes[1].state is State.SWITCH_ON_DISABLED
    assert script.emu.bad["rpdo_not_operational"] == 1


def test_enable_sequence_by_rpdo_at_syncs(script):
    script.nmt(NmtCommand.START, 1)
    script.write(1, *obj.MODES_OF_OPERATION, 10)
    assert script.read(1, *obj.MODES_OF_OPERATION_DISPLAY) == 10
    seen = []
    for cw in (0x06, 0x07, 0x0F, 0x0F):
        script.send(rpdo(1, cw))
        # The TPDO of this SYNC is latched before the RPDO is applied: one cycle late.
        seen.append(cia402.state_from_statusword(script.tpdos()[1][0]))
    assert seen == [State.SWITCH_ON_DISABLED, State.READY_TO_SWITCH_ON, State.SWITCHED_ON,
                    State.OPERATION_ENABLED]
    names = [e[2] for e in script.emu.nodes[1].events.entries if e[1] == "cia402"]
    assert [n.split(" (")[1].split(",")[0] for n in names] == ["2", "3", "4"]


def test_torque_only_in_operation_enabled_and_mode_10(script):
    node = script.emu.nodes[1]
    script.nmt(NmtCommand.START, 1)
    for cw in (0x06, 0x07, 0x0F):
        script.send(rpdo(1, cw, 100))
        script.sync()
    assert node.state is State.OPERATION_ENABLED
    assert node.torque_permille == 0  # mode 0 ("no mode")
    script.write(1, *obj.MODES_OF_OPERATION, 10)  # immediate
    assert node.torque_permille == 100
    script.send(rpdo(1, 0x07, 100))  # disable operation (transition 5)
    script.sync()
    assert node.state is State.SWITCHED_ON and node.torque_permille == 0


def test_modes_other_than_cst_are_refused(script):
    for mode in (1, 3, 8, 9):
        with pytest.raises(RemoteSdoAbort) as info:
            script.write(1, *obj.MODES_OF_OPERATION, mode)
        assert info.value.code == AbortCode.VALUE_RANGE_EXCEEDED
    assert script.read(1, *obj.MODES_OF_OPERATION) == 0
    script.write(1, *obj.MODES_OF_OPERATION, 10)
    script.write(1, *obj.MODES_OF_OPERATION, 0)
    assert script.read(1, *obj.MODES_OF_OPERATION_DISPLAY) == 0


def test_clamp_to_max_torque_and_per_mille_quantisation(script):
    node = script.emu.nodes[1]
    script.enable(1)
    limit = script.read(1, *obj.MAX_TORQUE)
    for target, applied in ((500, 500), (limit + 1, limit), (-32768, -limit), (-7, -7)):
        script.send(rpdo(1, 0x0F, target))
        script.sync()
        assert node.torque_permille == applied
        assert node.torque_nm == applied * ((640 / 1000.0) / 1000.0)
        sw = node.values.get_int(*obj.STATUSWORD)
        assert bool(sw & cia402.SW_INTERNAL_LIMIT) == (abs(target) > limit)
    script.write(1, *obj.MAX_TORQUE, 100)
    assert node.torque_permille == -7
    script.send(rpdo(1, 0x0F, 300))
    tpdo = script.tpdos()[1]
    assert tpdo[2] == -7  # torque actual of the interval that just ended
    assert script.tpdos()[1][2] == 100


def test_position_moves_in_tpdo_and_velocity_actual(script):
    script.enable(1)
    positions = []
    for _ in range(20):
        script.send(rpdo(1, 0x0F, 50))
        positions.append(script.tpdos()[1][1])
    assert positions[0] <= positions[1] < positions[-1]
    assert all(b >= a for a, b in itertools.pairwise(positions))
    node = script.emu.nodes[1]
    assert node.values.get_int(*obj.VELOCITY_ACTUAL) == round(
        node.plant[1] * PLANT.axes["x"].encoder_counts / (2 * math.pi))
    assert script.emu.nodes[2].plant[0] == 0.0  # the other axis got no torque


def test_lockstep_dt_is_0x1006_else_period(script):
    node = script.emu.nodes[1]
    script.sync(dt=0.5)  # first SYNC: no step
    assert node.plant_time == 0.0
    script.sync(dt=0.5)  # wall time is irrelevant in lockstep
    assert node.plant_time == PERIOD
    script.write(1, *obj.COMMUNICATION_CYCLE_PERIOD, 2500)
    script.sync(dt=0.0)
    assert node.plant_time == pytest.approx(PERIOD + 2.5e-3)
    assert script.emu.nodes[2].plant_time == 2 * PERIOD


def test_realtime_dt_is_measured_wall_time():
    emu, bus = make_emulator(clock="realtime")
    script = Script(emu, bus)
    node = emu.nodes[1]
    script.sync(dt=0.1)
    script.sync(dt=0.0037)
    assert node.plant_time == pytest.approx(0.0037)
    script.sync(dt=0.0011)
    assert node.plant_time == pytest.approx(0.0048)


def test_realtime_torque_change_between_syncs_acts_from_then():
    """In realtime a mid-interval torque change (here an SDO write) splits the interval."""
    emu, bus = make_emulator(clock="realtime")
    script = Script(emu, bus)
    script.enable(1)
    node = emu.nodes[1]
    state = node.plant.copy()
    before = node.plant_time
    script.at(0.0004)
    script.write(1, *obj.TARGET_TORQUE, 200)
    script.sync(dt=0.0006)
    dynamics.advance(state, 0.0, 0.0004, 4, node.p, node.cog)
    dynamics.advance(state, 200 * ((640 / 1000.0) / 1000.0), 0.0006, 6, node.p, node.cog)
    assert node.plant[0] > 0.0
    assert node.plant == pytest.approx(state, rel=1e-9)
    assert node.plant_time - before == pytest.approx(PERIOD)


def test_controlword_by_sdo_is_immediate(script):
    node = script.emu.nodes[1]
    for cw, state in ((0x06, State.READY_TO_SWITCH_ON), (0x07, State.SWITCHED_ON),
                      (0x0F, State.OPERATION_ENABLED)):
        script.write(1, *obj.CONTROLWORD, cw)
        assert node.state is state
        assert cia402.state_from_statusword(script.read(1, *obj.STATUSWORD)) is state


def test_quick_stop_is_torque_off_then_switch_on_disabled(script):
    node = script.emu.nodes[1]
    script.enable(1, torque=100)
    script.send(rpdo(1, 0x0F, 100))
    script.sync()
    assert node.torque_permille == 100
    script.send(rpdo(1, cia402.QUICK_STOP, 100))
    script.sync()
    assert node.state is State.SWITCH_ON_DISABLED and node.torque_permille == 0
    script.write(1, *obj.QUICK_STOP_OPTION, 6)  # stay in Quick Stop Active
    script.enable(1)
    script.send(rpdo(1, cia402.QUICK_STOP))
    script.sync()
    assert node.state is State.QUICK_STOP_ACTIVE and node.torque_permille == 0


def test_reset_node_restores_defaults_keeps_plant_and_boots_again(script):
    node = script.emu.nodes[1]
    script.enable(1)
    script.write(1, *obj.PRODUCER_HEARTBEAT_TIME, 100)
    script.write(1, *obj.COMMUNICATION_TIMEOUT_PERIODS, 5)
    for _ in range(5):
        script.send(rpdo(1, 0x0F, 300))
        script.sync()
    theta = node.plant[0]
    sent = script.nmt(NmtCommand.RESET_NODE, 1)
    assert [(m.arbitration_id, bytes(m.data)) for m in sent] == [(0x701, b"\x00")]
    assert node.state is State.SWITCH_ON_DISABLED and node.torque_permille == 0
    assert node.summary()["nmt"] == "pre-operational"
    assert node.plant[0] == theta
    assert script.read(1, *obj.PRODUCER_HEARTBEAT_TIME) == 0
    assert script.read(1, *obj.COMMUNICATION_TIMEOUT_PERIODS) == 20
    assert script.read(1, *obj.MODES_OF_OPERATION_DISPLAY) == 0
    assert script.read(1, *obj.RATED_TORQUE) == 640  # scaling from the plant again
    assert not [e for e in script.emu.nodes[2].events.entries if e[1] == "nmt_reset"]


def test_reset_communication_restores_comm_objects_only(script):
    script.write(1, *obj.PRODUCER_HEARTBEAT_TIME, 100)
    script.write(1, *obj.QUICK_STOP_OPTION, 5)
    script.nmt(NmtCommand.START)
    sent = script.nmt(NmtCommand.RESET_COMMUNICATION)
    assert sorted(m.arbitration_id for m in sent) == [0x701, 0x702]
    assert script.read(1, *obj.PRODUCER_HEARTBEAT_TIME) == 0
    assert script.read(1, *obj.QUICK_STOP_OPTION) == 5
    assert all(n.summary()["nmt"] == "pre-operational" for n in script.emu.nodes.values())


def test_heartbeat_producer(script):
    script.write(2, *obj.PRODUCER_HEARTBEAT_TIME, 50)
    assert script.at(0.049) == []
    beats = [decode_heartbeat(m) for m in script.at(0.002)]
    assert [(b.node_id, b.state) for b in beats] == [(2, 0x7F)]
    count = sum(len(script.at(0.01)) for _ in range(100))
    assert count == 20
    script.write(2, *obj.PRODUCER_HEARTBEAT_TIME, 0)
    assert sum(len(script.at(0.05)) for _ in range(10)) == 0


def test_sync_with_counter_and_tpdo_every_second_sync(script):
    script.write(1, 0x1800, 2, 2)  # TPDO1 of node 1 on every second SYNC
    script.nmt(NmtCommand.START)
    sent = [m.arbitration_id for c in range(1, 9) for m in script.sync(counter=c)]
    assert sent.count(0x181) == 4 and sent.count(0x182) == 8
    assert script.emu.nodes[1].plant_time == 7 * PERIOD


def test_own_echoes_are_not_bad(script):
    script.nmt(NmtCommand.START)
    for cob in (0x181, 0x182, 0x081, 0x581, 0x701, 0x702):
        script.send(message(cob, bytes(1 if cob >= 0x700 else 8)))
    assert script.emu.received["echo"] == 6
    assert dict(script.emu.bad) == {}


@pytest.mark.parametrize(("msg", "reason"), [
    (can.Message(arbitration_id=0x080, is_error_frame=True), "error_frame"),
    (can.Message(arbitration_id=0x601, is_remote_frame=True, dlc=8), "remote_frame"),
    (can.Message(arbitration_id=0x601, is_extended_id=True, data=bytes(8)), "extended_id"),
    (message(0x123, b"\x01"), "unknown_cob_id"),
    (message(0x000, b"\x01"), "nmt_malformed"),
    (message(0x000, b"\x55\x01"), "nmt_malformed"),
    (message(0x080, b"\x00\x00"), "sync_malformed"),
    (message(0x080, b"\xf5"), "sync_malformed"),
    (message(0x601, b"\x40\x00\x10"), "sdo_malformed"),
    (message(0x201, b"\x0f\x00\x00"), "rpdo_length"),
    (can.Message(arbitration_id=0x201, data=b"\x0f\x00\x00\x00", dlc=3,
                 is_extended_id=False, check=False),
     "rpdo_malformed"),
])
def test_bad_frames_are_counted_and_survived(script, msg, reason):
    script.nmt(NmtCommand.START)
    sent = script.send(msg)
    assert dict(script.emu.bad) == {reason: 1}
    if reason == "rpdo_length":
        assert [(m.arbitration_id, bytes(m.data[:2])) for m in sent] == [(0x081, b"\x10\x82")]
    assert script.read(1, 0x1000) == 0x00020192
    assert set(script.tpdos()) == {1, 2}


def test_consumed_heartbeat_routes_follow_0x1016(script):
    hb = encode_heartbeat(0x7F, 0x05)
    script.send(hb)
    assert script.emu.bad["unknown_cob_id"] == 1
    script.write(1, *obj.CONSUMER_HEARTBEAT_TIME, obj.consumer_heartbeat_entry(0x7F, 100))
    script.write(2, *obj.CONSUMER_HEARTBEAT_TIME, obj.consumer_heartbeat_entry(0x7F, 100))
    script.send(hb)
    assert script.emu.received["heartbeat"] == 1
    assert script.emu.bad["unknown_cob_id"] == 1


def test_sdo_segmented_read_of_device_name(script):
    request = bytes([0x40, 0x08, 0x10, 0, 0, 0, 0, 0])
    reply = script.send(encode_sdo_request(1, request))
    assert decode_sdo_response(reply[0])[1][0] == 0x41  # segmented upload, size indicated


frame_strategy = st.builds(
    lambda cob, data, dlc, ext, rtr, err: can.Message(
        arbitration_id=cob, data=data, dlc=dlc if dlc is not None else len(data),
        is_extended_id=ext, is_remote_frame=rtr, is_error_frame=err, check=False),
    cob=st.one_of(st.sampled_from([0x000, 0x080, 0x201, 0x202, 0x601, 0x602, 0x77F, 0x181]),
                  st.integers(0, 0x7FF)),
    data=st.binary(max_size=8),
    dlc=st.one_of(st.none(), st.integers(0, 15)),
    ext=st.booleans(),
    rtr=st.booleans(),
    err=st.booleans(),
)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(frames=st.lists(frame_strategy, max_size=30))
def test_random_frames_never_stop_the_emulator(frames):
    emu, bus = make_emulator()
    script = Script(emu, bus)
    script.nmt(NmtCommand.START)
    for msg in frames:
        if msg.arbitration_id == 0x000 and not msg.is_error_frame and len(msg.data) == 2:
            continue  # a valid NMT (e.g. reset) is legitimate traffic, not garbage
        script.send(msg, dt=1e-4)
    assert emu.bad["internal_error"] == 0
    assert script.read(1, 0x1000) == 0x00020192
    assert script.read(2, *obj.RATED_TORQUE) == 640


def test_lockstep_integration_ahead_is_bit_for_bit_the_integration_at_the_sync():
    """`integrate_ahead` (the next period integrated while the master computes) gives the
    states and TPDOs of integrating at the SYNC, also when the torque changes between
    SYNCs (a new RPDO, a lower 0x6072, a quick stop) and the result must be thrown away."""
    runs = []
    for ahead in (True, False):
        emu, bus = make_emulator()
        if not ahead:
            for node in emu.nodes.values():
                node.integrate_ahead = lambda: None
        s = Script(emu, bus)
        s.enable(1, 300)
        s.enable(2, -200)
        frames, states = [], []
        for k in range(60):
            if k % 7 == 0:
                s.send(rpdo(1, 0x0F, 300 + 40 * k))
            if k % 11 == 0:
                s.send(rpdo(2, 0x0F, -200 - 30 * k))
            if k == 25:
                s.write(1, *obj.MAX_TORQUE, 500)  # between SYNCs: the torque is clamped
            if k == 40:
                s.send(rpdo(2, 0x0B, 0))  # quick stop
            frames.append([(m.arbitration_id, bytes(m.data)) for m in s.sync()])
            states.append(np.concatenate([n.plant for n in emu.nodes.values()]))
        runs.append((frames, np.array(states)))
    assert runs[0][0] == runs[1][0]
    assert np.array_equal(runs[0][1], runs[1][1])
    assert runs[0][1][-1, 0] != runs[0][1][0, 0]  # it moved
