"""The emulator impersonating drives from EDS files we did not write for it: each answers as
its EDS says (mappings, transmission types, units, which objects exist, the remapping
rules), frame by frame at scripted times."""

import itertools

import pytest
from support.eds import GEAR_POLARITY, NO_CST, PDO1_INVALID
from support.emulator import PERIOD, Script, make_emulator

from servohil.emulator.dictionary import check_drive_dictionary
from servohil.plant import machine
from servohil.protocol import objects as obj
from servohil.protocol.cia402 import SW_FOLLOWING_COMMAND, SW_TARGET_REACHED, State
from servohil.protocol.frames import NmtCommand, message
from servohil.protocol.od import DataType, EdsError, load_od, parse_eds
from servohil.protocol.sdo_abort import AbortCode
from servohil.protocol.sdo_client import RemoteSdoAbort, SdoDownload, SdoUpload

PLANT = machine.load("plant")


def foreign(eds) -> Script:
    emu, bus = make_emulator(eds=eds)
    return Script(emu, bus)


def abort_of(script: Script, transfer, node: int = 1) -> int:
    with pytest.raises(RemoteSdoAbort) as info:
        script._transfer(node, transfer)
    return info.value.code


def frames_of(frames, cob_id: int) -> list[bytes]:
    return [bytes(m.data) for m in frames if m.arbitration_id == cob_id]


def u16(data: bytes, at: int = 0) -> int:
    return int.from_bytes(data[at:at + 2], "little")


def i32(data: bytes, at: int) -> int:
    return int.from_bytes(data[at:at + 4], "little", signed=True)


# --- what the dictionary holds ----------------------------------------------------------


@pytest.mark.parametrize("eds", [PDO1_INVALID, GEAR_POLARITY, NO_CST])
def test_the_default_mappings_and_types_read_back_as_the_eds_says(eds):
    script = foreign(eds)
    od = load_od(eds)
    for (index, sub), entry in od.items():
        if 0x1400 <= index < 0x1C00 and entry.access.readable:
            expected = entry.default_for(2)
            assert script.read(2, index, sub) == expected, (hex(index), sub)


def test_absent_objects_and_sub_indices_abort():
    script = foreign(GEAR_POLARITY)
    assert abort_of(script, SdoUpload(0x1018, 2)) == AbortCode.SUBINDEX_DOES_NOT_EXIST
    assert abort_of(script, SdoUpload(0x2100, 0)) == AbortCode.OBJECT_DOES_NOT_EXIST
    assert abort_of(script, SdoUpload(0x60C2, 1)) == AbortCode.OBJECT_DOES_NOT_EXIST
    script = foreign(PDO1_INVALID)
    assert abort_of(script, SdoUpload(0x1008, 0)) == AbortCode.OBJECT_DOES_NOT_EXIST
    assert abort_of(script, SdoUpload(0x1003, 0)) == AbortCode.OBJECT_DOES_NOT_EXIST
    assert abort_of(script, SdoUpload(0x1018, 4)) == AbortCode.RESOURCE_NOT_AVAILABLE  # empty
    assert script.read(1, 0x60C2, 1) == 2 and script.read(1, 0x60C2, 2) == -3
    script = foreign(NO_CST)
    assert abort_of(script, SdoDownload.of_value(0x6071, 0, DataType.INTEGER16, 5)) == (
        AbortCode.OBJECT_DOES_NOT_EXIST)


def test_the_eds_values_stand_where_given_and_the_plant_is_in_its_units():
    script = foreign(GEAR_POLARITY)
    assert script.read(1, *obj.RATED_TORQUE) == 950  # the EDS's, not the plant's 640
    assert script.read(1, *obj.MAX_TORQUE) == 3000
    assert script.read(1, *obj.ENCODER_INCREMENTS) == 1 << 20
    assert script.read(1, 0x2200) == pytest.approx(24.5)  # a REAL32 manufacturer object
    script = foreign(PDO1_INVALID)
    assert script.read(1, *obj.ENCODER_INCREMENTS) == 1 << 17


def test_a_dictionary_the_emulator_cannot_run_is_one_line(tmp_path):
    od = parse_eds("[1000]\nParameterName=Device type\nDataType=7\nAccessType=ro\n"
                   "DefaultValue=0x20192\n[6040]\nParameterName=Controlword\nDataType=6\n"
                   "AccessType=rw\n", source="half.eds")
    with pytest.raises(EdsError, match=r"^half.eds: no object 0x6041"):
        check_drive_dictionary(od)


# --- PDOs as the EDS configures them ----------------------------------------------------


def test_pdo1_invalid_drive_sends_its_event_driven_tpdos_only():
    """TPDO1 invalid; TPDO2 (0x6041, 0x6064; inhibit 1 ms, event timer 10 ms) and TPDO3
    (0x6041, 0x606C; event timer 5 ms) type 255: on change and by their timers, no SYNC
    needed; RPDO1 (0x6040 only) type 255 acts on arrival."""
    script = foreign(PDO1_INVALID)
    first = script.nmt(NmtCommand.START, 1)
    assert sorted(m.arbitration_id for m in first) == [0x281, 0x381]  # their first data
    sent = []
    for _ in range(100):  # 100 ms without SYNC
        sent += script.at(0.001)
    assert len(frames_of(sent, 0x281)) == 10 and len(frames_of(sent, 0x381)) == 20
    assert frames_of(sent, 0x181) == []
    # the controlword acts at once (type 255): the statusword changes, TPDO2 goes out
    changed = script.send(message(0x201, (0x06).to_bytes(2, "little")))
    assert script.emu.nodes[1].state is State.READY_TO_SWITCH_ON
    tpdo2 = frames_of(changed + script.at(0.001), 0x281)
    assert tpdo2 and u16(tpdo2[0]) & 0x6F == 0x21


def test_inhibit_time_holds_a_change_back():
    script = foreign(PDO1_INVALID)
    script.nmt(NmtCommand.START, 1)
    script.at(0.0)
    got = script.send(message(0x201, (0x06).to_bytes(2, "little")), dt=0.0002)
    assert frames_of(got, 0x281) == []  # 0.2 ms after the last: inhibited (1 ms)
    later = script.at(0.0008)
    assert len(frames_of(later, 0x281)) == 1


def test_gear_polarity_drive_reports_in_its_units_and_polarity():
    """250 000 units per motor revolution (2^20 increments, gear 4:1, feed 10^6), polarity
    0xC0: position and velocity negated, and the torque with the position."""
    script = foreign(GEAR_POLARITY)
    node = script.emu.nodes[1]
    script.nmt(NmtCommand.START, 1)
    script.write(1, *obj.MODES_OF_OPERATION, 10)
    script.write(1, *obj.TARGET_TORQUE, 200)
    for cw in (0x06, 0x07, 0x0F):
        script.send(message(0x201, cw.to_bytes(2, "little") + b"\x0a"))
    assert node.state is State.OPERATION_ENABLED and node.torque_permille == 200
    assert node.torque_nm == pytest.approx(-0.19)  # 200 per mille of 0.95 N m, polarity
    positions = []
    for _ in range(30):
        tpdo2 = frames_of(script.sync(), 0x281)
        if tpdo2:
            positions.append((i32(tpdo2[0], 0), i32(tpdo2[0], 4)))
    position, velocity = positions[-1]
    assert position > 0 and velocity > 0  # positive torque drives the reported position up
    assert position == -node.encoder_counts  # the plant's 250 000 counts: the same units
    assert node.plant[0] < 0


def test_gear_polarity_event_driven_tpdo2_respects_its_inhibit_time():
    """TPDO2 (position, velocity) is type 254 with a 2 ms inhibit time: while the axis moves
    at every 1 ms SYNC, it goes out every second SYNC."""
    script = foreign(GEAR_POLARITY)
    script.nmt(NmtCommand.START, 1)
    script.write(1, *obj.MODES_OF_OPERATION, 10)
    script.write(1, *obj.TARGET_TORQUE, 300)
    for cw in (0x06, 0x07, 0x0F):
        script.send(message(0x201, cw.to_bytes(2, "little") + b"\x0a"))
    counts = [len(frames_of(script.sync(), 0x281)) for _ in range(40)]
    assert sum(counts[10:]) == 15


def test_remapping_a_foreign_drive_in_the_cia_301_order():
    script = foreign(GEAR_POLARITY)
    assert abort_of(script, SdoDownload.of_value(0x1A00, 0, DataType.UNSIGNED8, 0)) == (
        AbortCode.UNSUPPORTED_ACCESS)  # TPDO1 valid
    script.write(1, 0x1800, 1, 0x80000181)
    script.write(1, 0x1A00, 0, 0)
    assert abort_of(script, SdoDownload.of_value(0x1A00, 1, DataType.UNSIGNED32,
                                                 0x60770010)) == AbortCode.OBJECT_CANNOT_BE_MAPPED
    for sub, entry in enumerate([0x60410010, 0x60640020], start=1):
        script.write(1, 0x1A00, sub, entry)
    assert abort_of(script, SdoDownload.of_value(0x1A00, 0, DataType.UNSIGNED8, 5)) == (
        AbortCode.VALUE_TOO_HIGH)  # its mapping takes 4 entries
    script.write(1, 0x1A00, 0, 2)
    script.write(1, 0x1800, 2, 1)
    script.write(1, 0x1800, 1, 0x181)
    script.nmt(NmtCommand.START, 1)
    tpdo1 = [frames_of(script.sync(), 0x181) for _ in range(3)]
    assert all(len(f) == 1 and len(f[0]) == 6 for f in tpdo1)  # every SYNC now


def test_a_drive_without_cst_refuses_mode_10_and_takes_its_own(tmp_path):
    script = foreign(NO_CST)
    assert abort_of(script, SdoDownload.of_value(0x6060, 0, DataType.INTEGER8, 10)) == (
        AbortCode.VALUE_TOO_HIGH)  # its EDS limits 0x6060 to 9
    script.write(1, *obj.MODES_OF_OPERATION, 8)  # csp: 0x6502 bit 7 (the emulator drives no
    assert script.read(1, *obj.MODES_OF_OPERATION_DISPLAY) == 8  # plant in it: torque 0)
    assert not script.emu.nodes[1].device.cst_capable
    unlimited = tmp_path / "no_cst_unlimited.eds"
    unlimited.write_text(NO_CST.read_text().replace("HighLimit=9\n", "", 1))
    script = foreign(unlimited)
    assert abort_of(script, SdoDownload.of_value(0x6060, 0, DataType.INTEGER8, 10)) == (
        AbortCode.VALUE_RANGE_EXCEEDED)  # 0x6502 bit 9 clear: not a mode it has


# --- CiA 402 behaviour a careful master relies on ---------------------------------------


def enable_cst(script: Script, node: int, torque: int) -> None:
    """Our own drive: operational, mode 10, target torque, enabled by RPDO at SYNCs."""
    from support.emulator import rpdo

    script.nmt(NmtCommand.START, node)
    script.write(node, *obj.MODES_OF_OPERATION, 10)
    for cw in (0x06, 0x07, 0x0F):
        script.send(rpdo(node, cw, torque))
        script.sync()


def test_statusword_bits_12_and_10_in_cst():
    emu, bus = make_emulator()
    script = Script(emu, bus)
    enable_cst(script, 1, 100)
    sw = emu.nodes[1].values.get_int(*obj.STATUSWORD)
    assert sw & SW_FOLLOWING_COMMAND and sw & SW_TARGET_REACHED and sw & 1 << 9
    script.write(1, *obj.MODES_OF_OPERATION, 0)  # no mode: the target torque is ignored
    sw = emu.nodes[1].values.get_int(*obj.STATUSWORD)
    assert not sw & SW_FOLLOWING_COMMAND and emu.nodes[1].torque_permille == 0


@pytest.mark.parametrize(("option", "final"), [(2, State.SWITCH_ON_DISABLED),
                                               (6, State.QUICK_STOP_ACTIVE)])
def test_quick_stop_ramps_at_the_torque_slope_then_ends_as_0x605a_says(option, final):
    """0x6087 = 5000 per mille/s: 1000 per mille take 0.2 s (200 SYNCs) to ramp out; the
    statusword shows Quick Stop Active all the while."""
    from support.emulator import rpdo

    script = foreign(GEAR_POLARITY)
    node = script.emu.nodes[1]
    script.write(1, *obj.QUICK_STOP_OPTION, option)
    for key, value in (((0x1400, 1), 0x80000201), ((0x1600, 0), 0), ((0x1600, 1), 0x60400010),
                       ((0x1600, 2), 0x60710010), ((0x1600, 0), 2), ((0x1400, 2), 1),
                       ((0x1400, 1), 0x201)):
        script.write(1, *key, value)
    enable_cst(script, 1, 1000)
    assert node.torque_permille == 1000
    script.send(rpdo(1, 0x02, 1000))  # quick stop
    script.sync()
    states, torques = [], []
    for _ in range(250):
        script.sync()
        states.append(node.state)
        torques.append(node.torque_permille)
    assert states[0] is State.QUICK_STOP_ACTIVE and torques[0] == 1000 - 5
    ramp = torques.index(0)
    assert 195 <= ramp <= 201 and all(a >= b for a, b in itertools.pairwise(torques))
    assert set(states[:ramp]) == {State.QUICK_STOP_ACTIVE}
    assert states[-1] is final
    if final is State.QUICK_STOP_ACTIVE:
        assert node.values.get_int(*obj.STATUSWORD) & SW_TARGET_REACHED


def test_a_fault_fills_the_error_history_0x1003():
    script = foreign(GEAR_POLARITY)
    node = script.emu.nodes[1]
    script.send(message(0x000, b"\x01\x01"))
    script.emu._send(node.inject_fault(script.t, 0x2310), script.t)
    assert script.read(1, 0x1003, 0) == 1 and script.read(1, 0x1003, 1) == 0x2310
    script.emu._send(node.inject_fault(script.t, 0x4310), script.t)
    assert node.state is State.FAULT
    assert abort_of(script, SdoDownload.of_value(0x1003, 0, DataType.UNSIGNED8, 1)) == (
        AbortCode.VALUE_RANGE_EXCEEDED)
    script.write(1, 0x1003, 0, 0)
    assert script.read(1, 0x1003, 0) == 0 and script.read(1, 0x1003, 1) == 0


def test_a_dcf_value_and_the_node_id(tmp_path):
    text = GEAR_POLARITY.read_text().replace("[6072]\n", "[6072]\nParameterValue=1500\n", 1)
    dcf = tmp_path / "drive.dcf"
    dcf.write_text(text)
    script = foreign(dcf)
    assert script.read(2, *obj.MAX_TORQUE) == 1500
    assert script.read(2, 0x1400, 1) == 0x202  # $NODEID from the plant's axis
    assert PERIOD == 1e-3
