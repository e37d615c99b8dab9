"""Frame codecs: round trips, exact byte layouts, and FrameError for everything else."""

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from servohil.protocol import frames, objects
from servohil.protocol.emcy import (
    Emcy,
    EmcyCode,
    ErrorRegister,
    decode_emcy,
    encode_emcy,
    error_text,
)
from servohil.protocol.frames import (
    FrameError,
    Heartbeat,
    NmtCommand,
    NmtRequest,
    NmtState,
    decode_heartbeat,
    decode_nmt,
    decode_sdo_request,
    decode_sdo_response,
    decode_sync,
    encode_heartbeat,
    encode_nmt,
    encode_sdo_request,
    encode_sdo_response,
    encode_sync,
)
from servohil.protocol.od import OdValues, load_od
from servohil.protocol.pdo import RPDO1, TPDO1, PdoLayout, PdoLengthError

VALUES = OdValues(load_od(), node_id=1)
RPDO1_LAYOUT = PdoLayout.from_values(VALUES, RPDO1)
TPDO1_LAYOUT = PdoLayout.from_values(VALUES, TPDO1)


def msg(cob_id: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=cob_id, data=data, is_extended_id=False)


@pytest.mark.parametrize("command", list(NmtCommand))
@pytest.mark.parametrize("node_id", [0, 1, 2, 127])
def test_nmt_round_trip(command, node_id):
    m = encode_nmt(command, node_id)
    assert (m.arbitration_id, bytes(m.data)) == (0x000, bytes([command, node_id]))
    assert decode_nmt(m) == NmtRequest(command, node_id)


def test_nmt_addressing():
    assert NmtRequest(NmtCommand.START, 0).addresses(2)
    assert not NmtRequest(NmtCommand.START, 1).addresses(2)


@pytest.mark.parametrize(
    ("state", "byte"),
    [
        (NmtState.BOOT_UP, 0x00),
        (NmtState.STOPPED, 0x04),
        (NmtState.OPERATIONAL, 0x05),
        (NmtState.PRE_OPERATIONAL, 0x7F),
    ],
)
def test_heartbeat_round_trip(state, byte):
    m = encode_heartbeat(2, state)
    assert (m.arbitration_id, bytes(m.data)) == (0x702, bytes([byte]))
    assert decode_heartbeat(m) == Heartbeat(2, state)


def test_node_guarding_toggle_bit_is_reported():
    assert decode_heartbeat(msg(0x701, b"\x85")) == Heartbeat(1, NmtState.OPERATIONAL, True)


def test_sync_with_and_without_counter():
    assert (encode_sync().arbitration_id, bytes(encode_sync().data)) == (0x080, b"")
    assert decode_sync(encode_sync()) is None
    assert decode_sync(encode_sync(240)) == 240
    with pytest.raises(ValueError):
        encode_sync(0)


def test_emcy_layout_and_round_trip():
    m = encode_emcy(1, EmcyCode.FOLLOWING_ERROR, ErrorRegister.GENERIC, b"\x01\x02")
    assert m.arbitration_id == 0x081
    assert bytes(m.data) == b"\x11\x86\x01\x01\x02\x00\x00\x00"
    emcy = decode_emcy(m)
    assert emcy == Emcy(1, 0x8611, 1, b"\x01\x02\x00\x00\x00")
    assert emcy.code is EmcyCode.FOLLOWING_ERROR
    assert Emcy(1, 0x1234, 0).code == 0x1234


def test_emcy_codes_a_drive_needs():
    assert EmcyCode.COMMUNICATION == 0x8100
    assert EmcyCode.HEARTBEAT_OR_LIFE_GUARD == 0x8130
    assert EmcyCode.RPDO_TIMEOUT == 0x8250
    assert EmcyCode.FOLLOWING_ERROR == 0x8611
    assert EmcyCode.NO_ERROR == 0


def test_sdo_transport():
    payload = bytes(range(8))
    assert decode_sdo_request(encode_sdo_request(3, payload)) == (3, payload)
    assert decode_sdo_response(encode_sdo_response(3, payload)) == (3, payload)
    assert encode_sdo_request(3, payload).arbitration_id == 0x603
    assert encode_sdo_response(3, payload).arbitration_id == 0x583
    with pytest.raises(ValueError):
        encode_sdo_request(3, b"short")


def test_rpdo1_default_layout_is_controlword_and_target_torque():
    m = RPDO1_LAYOUT.encode({objects.CONTROLWORD: 0x000F, objects.TARGET_TORQUE: -1000})
    assert (m.arbitration_id, bytes(m.data)) == (0x201, b"\x0f\x00\x18\xfc")
    assert RPDO1_LAYOUT.decode(m) == {objects.CONTROLWORD: 0x0F, objects.TARGET_TORQUE: -1000}


def test_tpdo1_default_layout_is_status_position_torque():
    fields = {objects.STATUSWORD: 0x0237, objects.POSITION_ACTUAL: -2, objects.TORQUE_ACTUAL: 5}
    m = TPDO1_LAYOUT.encode(fields)
    assert (m.arbitration_id, bytes(m.data)) == (0x181, b"\x37\x02\xfe\xff\xff\xff\x05\x00")
    assert TPDO1_LAYOUT.decode(m) == fields


def test_pdo_encode_needs_every_mapped_value_in_range():
    with pytest.raises(ValueError):
        RPDO1_LAYOUT.encode({objects.CONTROLWORD: 0})
    with pytest.raises(ValueError):
        RPDO1_LAYOUT.encode({objects.CONTROLWORD: 0, objects.TARGET_TORQUE: 1 << 15})


@pytest.mark.parametrize(
    ("data", "emcy_code"),
    [(b"\x0f\x00\x00", EmcyCode.PDO_LENGTH_ERROR), (bytes(5), EmcyCode.PDO_LENGTH_EXCEEDED)],
)
def test_pdo_length_errors_name_their_emcy_code(data, emcy_code):
    with pytest.raises(PdoLengthError) as info:
        RPDO1_LAYOUT.decode(msg(0x201, data))
    assert info.value.emcy_code is emcy_code


@pytest.mark.parametrize(
    ("decoder", "message", "reason"),
    [
        (decode_nmt, msg(0x000, b"\x03\x00"), "bad command byte"),
        (decode_nmt, msg(0x000, b"\x01"), "DLC"),
        (decode_nmt, msg(0x001, b"\x01\x00"), "not NMT"),
        (decode_nmt, msg(0x000, b"\x01\x80"), "node id"),
        (decode_heartbeat, msg(0x701, b"\x03"), "NMT state"),
        (decode_heartbeat, msg(0x700, b"\x05"), "node id"),
        (decode_sync, msg(0x080, b"\x00"), "counter"),
        (decode_sync, msg(0x080, b"\x01\x02"), "DLC"),
        (decode_emcy, msg(0x080, bytes(8)), "node id"),
        (decode_emcy, msg(0x081, bytes(7)), "DLC"),
        (decode_sdo_request, msg(0x581, bytes(8)), "node id"),
        (RPDO1_LAYOUT.decode, msg(0x202, bytes(4)), "is not RPDO1"),
        (
            decode_nmt,
            can.Message(arbitration_id=0, data=b"\x01\x00", is_extended_id=True),
            "11-bit",
        ),
        (decode_nmt, can.Message(arbitration_id=0, dlc=2, is_remote_frame=True), "remote"),
        (
            decode_nmt,
            can.Message(
                arbitration_id=0, dlc=5, data=b"\x01\x00", is_extended_id=False, check=False
            ),
            "DLC 5",
        ),
        (decode_nmt, b"\x01\x00", "not a can.Message"),
    ],
)
def test_decoders_reject_with_one_line_reason(decoder, message, reason):
    with pytest.raises(FrameError, match=reason) as info:
        decoder(message)
    assert "\n" not in str(info.value)


def test_disabled_pdo_does_not_decode():
    values = OdValues(load_od(), node_id=1)
    values.set(0x1400, 1, 0x80000201)
    with pytest.raises(FrameError, match="not valid"):
        PdoLayout.from_values(values, RPDO1).decode(msg(0x201, bytes(4)))


DECODERS = [
    decode_nmt,
    decode_heartbeat,
    decode_sync,
    decode_emcy,
    decode_sdo_request,
    decode_sdo_response,
    RPDO1_LAYOUT.decode,
    TPDO1_LAYOUT.decode,
    frames.frame_payload,
]


@st.composite
def messages(draw) -> can.Message:
    """Any CAN message python-can lets one build, including inconsistent ones."""
    data = draw(st.binary(max_size=12))
    dlc = draw(st.one_of(st.just(len(data)), st.integers(-2, 16), st.none()))
    return can.Message(
        arbitration_id=draw(
            st.one_of(
                st.sampled_from([0x000, 0x080, 0x081, 0x181, 0x201, 0x581, 0x601, 0x701]),
                st.integers(0, 0x7FF),
                st.integers(-5, 0x1FFFFFFF + 5),
            )
        ),
        data=data,
        dlc=dlc,
        is_extended_id=draw(st.booleans()),
        is_remote_frame=draw(st.booleans()),
        is_error_frame=draw(st.booleans()),
        is_fd=draw(st.booleans()),
        check=False,
    )


@settings(max_examples=400)
@given(messages(), st.sampled_from(DECODERS))
def test_decoders_return_a_value_or_frame_error(message, decoder):
    try:
        decoder(message)
    except FrameError as exc:
        assert str(exc) and "\n" not in str(exc)


@settings(max_examples=300)
@given(
    st.sampled_from([0x000, 0x080, 0x081, 0x181, 0x201, 0x581, 0x601, 0x701]),
    st.binary(max_size=8),
    st.sampled_from(DECODERS),
)
def test_decoders_on_well_formed_frames_of_any_content(cob_id, data, decoder):
    try:
        decoder(msg(cob_id, data))
    except FrameError as exc:
        assert str(exc) and "\n" not in str(exc)


@given(st.one_of(st.none(), st.binary(), st.integers(), st.text()), st.sampled_from(DECODERS))
def test_decoders_on_non_messages(thing, decoder):
    with pytest.raises(FrameError):
        decoder(thing)


def test_an_error_code_is_named_by_its_entry_else_its_class():
    """CiA 301/402 names where the code has one; a manufacturer's code by the class its
    high byte or nibble names (never by 0x0000, no error); hex alone otherwise."""
    assert error_text(0x8130) == "0x8130 (heartbeat or life guard)"
    assert error_text(0x23A0) == "0x23A0 (current device output side, class 0x2300)"
    assert error_text(0x2050) == "0x2050 (current, class 0x2000)"
    assert error_text(0x8201) == "0x8201 (protocol error, class 0x8200)"
    assert error_text(0x8180) == "0x8180 (communication, class 0x8100)"
    assert error_text(0x8300) == "0x8300 (monitoring, class 0x8000)"
    assert error_text(0x7500) == "0x7500 (additional modules, class 0x7000)"
    assert error_text(0x9001) == "0x9001 (external error, class 0x9000)"
    assert error_text(0xF001) == "0xF001 (additional functions, class 0xF000)"
    assert error_text(0xFF42) == "0xFF42 (device specific, class 0xFF00)"
    assert error_text(0x0042) == "0x0042"
