"""SDO server and client codecs against each other: every object, abort codes, segmenting."""

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from servohil.protocol import objects
from servohil.protocol.od import Access, DataType, OdValues, encode_value, load_od, parse_eds
from servohil.protocol.sdo import SdoServer, abort_payload, mux
from servohil.protocol.sdo_abort import AbortCode, SdoAbort
from servohil.protocol.sdo_client import RemoteSdoAbort, SdoDownload, SdoUpload

OD = load_od()
NODE = 1


def key_id(key) -> str:
    return f"{key[0]:04X}sub{key[1]}"


def run(server: SdoServer, transfer):
    """Drive a client transfer against the server; return the number of request frames."""
    request = transfer.request()
    frames = 0
    while request is not None:
        frames += 1
        response = server.handle(request)
        assert response is not None and len(response) == 8
        request = transfer.feed(response)
    assert transfer.done
    return frames


def abort_code(server: SdoServer, transfer) -> int:
    with pytest.raises(RemoteSdoAbort) as info:
        run(server, transfer)
    return info.value.code


@pytest.fixture
def server() -> SdoServer:
    return SdoServer(OdValues(OD, NODE))


@pytest.mark.parametrize("key", [k for k, e in OD.items() if e.access.readable], ids=key_id)
def test_read_every_readable_object(server, key):
    entry = OD[key]
    upload = SdoUpload(*key)
    run(server, upload)
    assert upload.value(entry.data_type) == entry.default_for(NODE)


def _test_value(entry):
    if entry.data_type is DataType.VISIBLE_STRING:
        return "x"
    lo, hi = entry.limits()
    return hi if hi - lo < 1000 else lo + 1


WRITABLE = [k for k, e in OD.items() if e.access.writable and not 0x1400 <= k[0] < 0x1C00]


@pytest.mark.parametrize("key", WRITABLE, ids=key_id)
def test_write_every_writable_object(server, key):
    entry = OD[key]
    value = _test_value(entry)
    run(server, SdoDownload.of_value(*key, entry.data_type, value))
    assert server.values[key] == value
    upload = SdoUpload(*key)
    run(server, upload)
    assert upload.value(entry.data_type) == value


@pytest.mark.parametrize(
    "key", [k for k, e in OD.items() if e.access in (Access.RO, Access.CONST)], ids=key_id
)
def test_write_to_read_only_aborts_0x06010002(server, key):
    entry = OD[key]
    data = encode_value(entry.data_type, entry.default_for(NODE))
    assert abort_code(server, SdoDownload(*key, data)) == AbortCode.WRITE_TO_READ_ONLY
    assert server.values[key] == entry.default_for(NODE)


@pytest.mark.parametrize(
    ("key", "code"),
    [
        ((0x2000, 0), AbortCode.OBJECT_DOES_NOT_EXIST),
        ((0x6042, 0), AbortCode.OBJECT_DOES_NOT_EXIST),
        ((0x1018, 9), AbortCode.SUBINDEX_DOES_NOT_EXIST),
        ((0x6040, 1), AbortCode.SUBINDEX_DOES_NOT_EXIST),
    ],
)
def test_missing_object_or_subindex(server, key, code):
    assert abort_code(server, SdoUpload(*key)) == code
    assert abort_code(server, SdoDownload(*key, b"\x00\x00")) == code


@pytest.mark.parametrize(
    ("key", "data_type", "value", "code"),
    [
        (objects.QUICK_STOP_OPTION, DataType.INTEGER16, 9, AbortCode.VALUE_TOO_HIGH),
        (objects.QUICK_STOP_OPTION, DataType.INTEGER16, -1, AbortCode.VALUE_TOO_LOW),
        (objects.ABORT_CONNECTION_OPTION, DataType.INTEGER16, 4, AbortCode.VALUE_TOO_HIGH),
        (objects.MODES_OF_OPERATION, DataType.INTEGER8, 11, AbortCode.VALUE_TOO_HIGH),
        (objects.MODES_OF_OPERATION, DataType.INTEGER8, -1, AbortCode.VALUE_TOO_LOW),
        (objects.RATED_TORQUE, DataType.UNSIGNED32, 0, AbortCode.VALUE_TOO_LOW),
        ((0x1600, 0), DataType.UNSIGNED8, 9, AbortCode.VALUE_TOO_HIGH),
        ((0x1400, 2), DataType.UNSIGNED8, 241, AbortCode.VALUE_RANGE_EXCEEDED),
        ((0x1800, 2), DataType.UNSIGNED8, 252, AbortCode.VALUE_RANGE_EXCEEDED),
    ],
)
def test_out_of_range_aborts(server, key, data_type, value, code):
    before = server.values[key]
    assert abort_code(server, SdoDownload.of_value(*key, data_type, value)) == code
    assert server.values[key] == before


@pytest.mark.parametrize("data", [b"\x01", b"\x01\x02\x03", b"\x01\x02\x03\x04\x05"])
def test_data_type_length_mismatch(server, data):
    code = abort_code(server, SdoDownload(*objects.CONTROLWORD, data))
    assert code == AbortCode.DATA_TYPE_LENGTH_MISMATCH


def test_read_of_write_only():
    od = parse_eds(
        "[2000]\nParameterName=secret\nObjectType=0x7\nDataType=0x0007\nAccessType=wo\n"
        "DefaultValue=0\n"
    )
    server = SdoServer(OdValues(od, NODE))
    assert abort_code(server, SdoUpload(0x2000, 0)) == AbortCode.READ_OF_WRITE_ONLY
    run(server, SdoDownload.of_value(0x2000, 0, DataType.UNSIGNED32, 7))
    assert server.values[(0x2000, 0)] == 7


def test_segmented_upload_of_device_name(server):
    upload = SdoUpload(*objects.DEVICE_NAME)
    frames = run(server, upload)
    assert upload.data == b"servohil drive emulator"
    assert frames == 1 + -(-len(upload.data) // 7)


def test_segmented_download_of_a_four_byte_object(server):
    value = objects.consumer_heartbeat_entry(5, 250)
    data = encode_value(DataType.UNSIGNED32, value)
    frames = run(server, SdoDownload(*objects.CONSUMER_HEARTBEAT_TIME, data, segmented=True))
    assert frames == 2
    assert server.values[objects.CONSUMER_HEARTBEAT_TIME] == value
    assert objects.split_consumer_heartbeat_entry(value) == (5, 250)


def test_segmented_download_of_a_long_string():
    od = parse_eds(
        "[2001]\nParameterName=label\nObjectType=0x7\nDataType=0x0009\nAccessType=rw\n"
        "DefaultValue=\n"
    )
    server = SdoServer(OdValues(od, NODE))
    text = "axis X, 250000 counts per revolution"
    frames = run(server, SdoDownload(0x2001, 0, text.encode(), segmented=True))
    assert frames == 1 + -(-len(text) // 7)
    assert server.values[(0x2001, 0)] == text
    upload = SdoUpload(0x2001, 0)
    run(server, upload)
    assert upload.data == text.encode()


def test_segmented_download_length_mismatch(server):
    code = abort_code(server, SdoDownload(*objects.CONTROLWORD, bytes(9), segmented=True))
    assert code == AbortCode.DATA_TYPE_LENGTH_MISMATCH


def test_upload_toggle_bit_not_alternated(server):
    assert server.handle(SdoUpload(*objects.DEVICE_NAME).request())[0] == 0x41
    assert server.handle(bytes([0x60]) + bytes(7))[0] == 0x00
    response = server.handle(bytes([0x60]) + bytes(7))
    assert response == abort_payload(0x1008, 0, AbortCode.TOGGLE_BIT_NOT_ALTERNATED)


def test_download_toggle_bit_not_alternated():
    od = parse_eds(
        "[2001]\nParameterName=label\nObjectType=0x7\nDataType=0x0009\nAccessType=rw\n"
        "DefaultValue=\n"
    )
    server = SdoServer(OdValues(od, NODE))
    assert server.handle(bytes([0x21, 0x01, 0x20, 0x00, 14, 0, 0, 0]))[0] == 0x60
    assert server.handle(bytes([0x00]) + b"abcdefg")[0] == 0x20
    response = server.handle(bytes([0x01]) + b"hijklmn")
    assert response == abort_payload(0x2001, 0, AbortCode.TOGGLE_BIT_NOT_ALTERNATED)


@pytest.mark.parametrize("ccs", [5, 6, 7])
def test_unknown_or_block_command_specifier(server, ccs):
    response = server.handle(bytes([ccs << 5, 0x41, 0x60, 0, 0, 0, 0, 0]))
    assert response == abort_payload(0x6041, 0, AbortCode.COMMAND_SPECIFIER_INVALID)


def test_segment_without_transfer_is_invalid(server):
    response = server.handle(bytes([0x60]) + bytes(7))
    assert response == abort_payload(0, 0, AbortCode.COMMAND_SPECIFIER_INVALID)


def test_client_abort_ends_the_transfer(server):
    server.handle(SdoUpload(*objects.DEVICE_NAME).request())
    assert server.handle(abort_payload(0x1008, 0, AbortCode.GENERAL_ERROR)) is None
    assert server.handle(bytes([0x60]) + bytes(7))[0] == 0x80


@pytest.mark.parametrize("length", [0, 7, 9])
def test_non_8_byte_requests_are_ignored(server, length):
    assert server.handle(bytes([0x40, 0x00, 0x10, 0]).ljust(length, b"\0")[:length]) is None


def test_expedited_download_without_size(server):
    assert server.handle(bytes([0x22, 0x40, 0x60, 0x00, 0x0F, 0x00, 0xAA, 0xBB]))[0] == 0x60
    assert server.values[objects.CONTROLWORD] == 0x0F


def test_write_hooks_see_and_can_veto_writes():
    seen = []

    def refuse(index, subindex, value):
        return AbortCode.CANNOT_STORE if value == 13 else None

    def written(index, subindex, value):
        assert server.values[(index, subindex)] == value  # told after the store
        seen.append((index, subindex, value))

    server = SdoServer(OdValues(OD, NODE), refuse=refuse, written=written)
    run(server, SdoDownload.of_value(*objects.TARGET_TORQUE, DataType.INTEGER16, -250))
    assert seen == [(0x6071, 0, -250)]
    bad = SdoDownload.of_value(*objects.TARGET_TORQUE, DataType.INTEGER16, 13)
    assert abort_code(server, bad) == AbortCode.CANNOT_STORE
    assert server.values[objects.TARGET_TORQUE] == -250


def test_client_rejects_protocol_violations():
    upload = SdoUpload(0x1000, 0)
    with pytest.raises(SdoAbort) as info:
        upload.feed(bytes([0x60, 0x00, 0x10, 0, 0, 0, 0, 0]))
    assert info.value.code == AbortCode.COMMAND_SPECIFIER_INVALID
    with pytest.raises(SdoAbort):
        SdoUpload(0x1000, 0).feed(bytes([0x43, 0x01, 0x10, 0, 0, 0, 0, 0]))
    with pytest.raises(SdoAbort):
        SdoUpload(0x1000, 0).feed(b"\x43")


REQUESTS = st.one_of(
    st.binary(min_size=0, max_size=10),
    st.builds(
        lambda command, key, tail: bytes([command]) + mux(*key) + tail,
        st.integers(0, 255),
        st.sampled_from([*OD, (0x2000, 0), (0x1018, 9)]),
        st.binary(min_size=4, max_size=4),
    ),
)


@settings(max_examples=500)
@given(st.lists(REQUESTS, max_size=8))
def test_server_answers_any_request_sequence_without_raising(requests):
    server = SdoServer(OdValues(OD, NODE))
    for request in requests:
        response = server.handle(request)
        assert response is None or len(response) == 8


@settings(max_examples=300)
@given(st.lists(st.binary(min_size=8, max_size=8), min_size=1, max_size=4), st.booleans())
def test_client_raises_only_sdo_abort_on_any_response(responses, upload):
    transfer = SdoUpload(0x1008, 0) if upload else SdoDownload(0x1008, 0, b"abcdefghij")
    transfer.request()
    for response in responses:
        try:
            if transfer.feed(response) is None:
                break
        except SdoAbort:
            break


@given(st.sampled_from(WRITABLE), st.data())
def test_any_in_range_value_round_trips(key, data):
    entry = OD[key]
    lo, hi = entry.limits()
    value = data.draw(st.integers(lo, hi))
    server = SdoServer(OdValues(OD, NODE))
    run(server, SdoDownload.of_value(*key, entry.data_type, value))
    upload = SdoUpload(*key)
    run(server, upload)
    assert upload.value(entry.data_type) == value


def test_an_entry_the_eds_leaves_empty_aborts_until_written():
    od = parse_eds("[1018]\nParameterName=Identity\nObjectType=0x9\n"
                   "[1018sub4]\nParameterName=Serial number\nDataType=0x0007\nAccessType=rw\n")
    server = SdoServer(OdValues(od, NODE))
    assert abort_code(server, SdoUpload(0x1018, 4)) == AbortCode.RESOURCE_NOT_AVAILABLE
    run(server, SdoDownload.of_value(0x1018, 4, DataType.UNSIGNED32, 77))
    upload = SdoUpload(0x1018, 4)
    run(server, upload)
    assert upload.value(DataType.UNSIGNED32) == 77
    server.values.reset()
    assert abort_code(server, SdoUpload(0x1018, 4)) == AbortCode.RESOURCE_NOT_AVAILABLE
