"""PDO remapping over SDO follows CiA 301, and the codecs follow the new mapping."""

import pytest

from servohil.protocol import objects
from servohil.protocol.od import DataType, OdValues, load_od
from servohil.protocol.pdo import (
    RPDO1,
    TPDO1,
    MappedObject,
    PdoLayout,
    channel_of,
)
from servohil.protocol.sdo import SdoServer
from servohil.protocol.sdo_abort import AbortCode
from servohil.protocol.sdo_client import RemoteSdoAbort, SdoDownload

U8, U32 = DataType.UNSIGNED8, DataType.UNSIGNED32


def write(server: SdoServer, index: int, sub: int, data_type: DataType, value: int) -> None:
    transfer = SdoDownload.of_value(index, sub, data_type, value)
    request = transfer.request()
    while request is not None:
        request = transfer.feed(server.handle(request))


def refused(server, index, sub, data_type, value) -> int:
    with pytest.raises(RemoteSdoAbort) as info:
        write(server, index, sub, data_type, value)
    return info.value.code


@pytest.fixture
def server() -> SdoServer:
    return SdoServer(OdValues(load_od(), node_id=1))


def remap_tpdo1(server: SdoServer, entries: list[int]) -> None:
    """The CiA 301 procedure: invalidate, count 0, entries, count n, validate."""
    write(server, 0x1800, 1, U32, 0x80000181)
    write(server, 0x1A00, 0, U8, 0)
    for sub, entry in enumerate(entries, start=1):
        write(server, 0x1A00, sub, U32, entry)
    write(server, 0x1A00, 0, U8, len(entries))
    write(server, 0x1800, 1, U32, 0x181)


def test_remap_tpdo1_and_the_codec_follows(server):
    remap_tpdo1(server, [0x60410010, 0x606C0020, 0x60610008])
    layout = PdoLayout.from_values(server.values, TPDO1)
    assert layout.keys == (
        objects.STATUSWORD,
        objects.VELOCITY_ACTUAL,
        objects.MODES_OF_OPERATION_DISPLAY,
    )
    fields = {
        objects.STATUSWORD: 0x27,
        objects.VELOCITY_ACTUAL: -12345,
        objects.MODES_OF_OPERATION_DISPLAY: 10,
    }
    m = layout.encode(fields)
    assert len(m.data) == 7 and layout.decode(m) == fields


def test_mapping_is_refused_while_the_pdo_is_valid(server):
    assert refused(server, 0x1A00, 0, U8, 0) == AbortCode.UNSUPPORTED_ACCESS
    assert refused(server, 0x1A00, 1, U32, 0x60770010) == AbortCode.UNSUPPORTED_ACCESS


def test_mapping_entries_need_count_zero_first(server):
    write(server, 0x1800, 1, U32, 0x80000181)
    assert refused(server, 0x1A00, 1, U32, 0x60770010) == AbortCode.UNSUPPORTED_ACCESS


def test_mapping_is_refused_while_operational(server):
    write(server, 0x1800, 1, U32, 0x80000181)
    server.operational = True
    assert refused(server, 0x1A00, 0, U8, 0) == AbortCode.CANNOT_STORE_DEVICE_STATE


@pytest.mark.parametrize(
    ("channel_index", "entry", "code"),
    [
        (0x1A00, 0x20000020, AbortCode.OBJECT_DOES_NOT_EXIST),
        (0x1A00, 0x10000020, AbortCode.OBJECT_CANNOT_BE_MAPPED),  # device type: not mappable
        (0x1A00, 0x60640010, AbortCode.OBJECT_CANNOT_BE_MAPPED),  # wrong length
        (0x1600, 0x60410010, AbortCode.OBJECT_CANNOT_BE_MAPPED),  # RPDO of read-only object
    ],
)
def test_bad_mapping_entries(server, channel_index, entry, code):
    comm = channel_index - 0x200
    write(server, comm, 1, U32, 0x80000000 | server.values.get_int(comm, 1))
    write(server, channel_index, 0, U8, 0)
    assert refused(server, channel_index, 1, U32, entry) == code


def test_mapping_length_exceeded(server):
    write(server, 0x1800, 1, U32, 0x80000181)
    write(server, 0x1A00, 0, U8, 0)
    write(server, 0x1A00, 4, U32, 0x606C0020)  # 16 + 32 + 16 + 32 = 96 bits
    assert refused(server, 0x1A00, 0, U8, 4) == AbortCode.MAPPING_LENGTH_EXCEEDED
    assert server.values.get(0x1A00, 0) == 0


def test_count_over_empty_entries_is_refused(server):
    write(server, 0x1800, 1, U32, 0x80000181)
    write(server, 0x1A00, 0, U8, 0)
    assert refused(server, 0x1A00, 0, U8, 5) == AbortCode.OBJECT_DOES_NOT_EXIST


@pytest.mark.parametrize("cob_id", [0x182, 0x20000181, 0x800])
def test_cob_id_of_a_valid_pdo_cannot_change(server, cob_id):
    assert refused(server, 0x1800, 1, U32, cob_id) == AbortCode.VALUE_RANGE_EXCEEDED


def test_cob_id_can_change_through_invalid(server):
    write(server, 0x1400, 1, U32, 0x80000201)
    write(server, 0x1400, 1, U32, 0x80000301)
    write(server, 0x1400, 1, U32, 0x40000301)
    layout = PdoLayout.from_values(server.values, RPDO1)
    assert (layout.cob_id, layout.valid) == (0x301, True)


def test_mapped_object_packing():
    assert MappedObject.from_u32(0x60710010) == MappedObject(0x6071, 0, 16)
    assert MappedObject(0x6064, 0, 32).to_u32() == 0x60640020


@pytest.mark.parametrize(
    ("index", "expected"),
    [(0x1400, RPDO1), (0x1600, RPDO1), (0x1800, TPDO1), (0x1A00, TPDO1), (0x6040, None)],
)
def test_channel_of(index, expected):
    assert channel_of(index) == expected


def test_other_objects_are_not_pdo_checked(server):
    server.operational = True
    write(server, *objects.TARGET_TORQUE, DataType.INTEGER16, 100)
    assert server.values[objects.TARGET_TORQUE] == 100


@pytest.mark.parametrize("kind", [0, 1, 240, 254, 255])
def test_transmission_types_the_drive_takes(server, kind):
    write(server, 0x1800, 2, U8, kind)
    write(server, 0x1400, 2, U8, kind)
    assert server.values[(0x1800, 2)] == server.values[(0x1400, 2)] == kind


@pytest.mark.parametrize("kind", [241, 251, 252, 253])
def test_reserved_and_rtr_transmission_types_are_invalid(server, kind):
    assert refused(server, 0x1800, 2, U8, kind) == AbortCode.VALUE_RANGE_EXCEEDED


def test_inhibit_time_only_while_the_pdo_is_invalid(server):
    assert refused(server, 0x1800, 3, DataType.UNSIGNED16, 10) == AbortCode.VALUE_RANGE_EXCEEDED
    write(server, 0x1800, 1, U32, 0x80000181)
    write(server, 0x1800, 3, DataType.UNSIGNED16, 10)
    write(server, 0x1800, 5, DataType.UNSIGNED16, 100)  # the event timer: any time
    write(server, 0x1800, 1, U32, 0x181)
    write(server, 0x1800, 5, DataType.UNSIGNED16, 50)
    assert server.values[(0x1800, 3)] == 10 and server.values[(0x1800, 5)] == 50


def test_enabling_a_pdo_without_mapping_is_invalid(server):
    write(server, 0x1800, 1, U32, 0x80000181)
    write(server, 0x1A00, 0, U8, 0)
    assert refused(server, 0x1800, 1, U32, 0x181) == AbortCode.VALUE_RANGE_EXCEEDED


@pytest.mark.parametrize("can_id", [0x000, 0x07F, 0x101, 0x581, 0x601, 0x701, 0x7FF])
def test_restricted_can_ids_are_invalid(server, can_id):
    write(server, 0x1800, 1, U32, 0x80000181)
    assert refused(server, 0x1800, 1, U32, can_id) == AbortCode.VALUE_RANGE_EXCEEDED
    write(server, 0x1800, 1, U32, 0x80000000 | can_id)  # stored, as long as it is invalid


def test_missing_sub_index_in_a_mapping_entry(server):
    write(server, 0x1800, 1, U32, 0x80000181)
    write(server, 0x1A00, 0, U8, 0)
    assert refused(server, 0x1A00, 1, U32, 0x608F0320) == AbortCode.SUBINDEX_DOES_NOT_EXIST


def test_the_cia_301_sequence_with_zero_entries_for_padding(server):
    """canopen's save() pads a fixed-size mapping with 0x00000000 entries: accepted."""
    write(server, 0x1800, 1, U32, 0x80000181)
    write(server, 0x1A00, 0, U8, 0)
    write(server, 0x1A00, 1, U32, 0x60410010)
    write(server, 0x1A00, 2, U32, 0)
    write(server, 0x1A00, 0, U8, 1)
    write(server, 0x1800, 2, U8, 255)
    write(server, 0x1800, 1, U32, 0x40000181)  # bit 30: no RTR
    layout = PdoLayout.from_values(server.values, TPDO1)
    assert layout.valid and layout.keys == (objects.STATUSWORD,)


def test_count_beyond_the_entries_present():
    from servohil.protocol.od import parse_eds

    od = parse_eds(EDS_TWO_ENTRIES)
    server = SdoServer(OdValues(od, node_id=1))
    write(server, 0x1A00, 0, U8, 0)
    assert refused(server, 0x1A00, 0, U8, 3) == AbortCode.MAPPING_LENGTH_EXCEEDED


EDS_TWO_ENTRIES = """
[DummyUsage]
Dummy0005=1
[1800]
ParameterName=TPDO1
ObjectType=0x9
[1800sub1]
ParameterName=COB-ID
DataType=0x0007
AccessType=rw
DefaultValue=$NODEID+0x80000180
[1A00]
ParameterName=TPDO1 mapping
ObjectType=0x9
[1A00sub0]
ParameterName=count
DataType=0x0005
AccessType=rw
DefaultValue=0
[1A00sub1]
ParameterName=entry 1
DataType=0x0007
AccessType=rw
DefaultValue=0
[1A00sub2]
ParameterName=entry 2
DataType=0x0007
AccessType=rw
DefaultValue=0
[6041]
ParameterName=Statusword
DataType=0x0006
AccessType=ro
PDOMapping=1
"""


def test_dummy_entries_where_the_eds_allows_them():
    from servohil.protocol.od import parse_eds

    od = parse_eds(EDS_TWO_ENTRIES)
    server = SdoServer(OdValues(od, node_id=1))
    write(server, 0x1A00, 1, U32, 0x00050008)  # UNSIGNED8 dummy: allowed by [DummyUsage]
    write(server, 0x1A00, 2, U32, 0x60410010)
    write(server, 0x1A00, 0, U8, 2)
    assert refused(server, 0x1A00, 1, U32, 0x00060010) == AbortCode.UNSUPPORTED_ACCESS
    write(server, 0x1800, 1, U32, 0x181)
    layout = PdoLayout.from_values(server.values, TPDO1)
    msg = layout.encode({objects.STATUSWORD: 0x1234})
    assert bytes(msg.data) == b"\x00\x34\x12" and layout.decode(msg) == {objects.STATUSWORD: 0x1234}
    write(server, 0x1800, 1, U32, 0x80000181)
    write(server, 0x1A00, 0, U8, 0)
    assert refused(server, 0x1A00, 1, U32, 0x00060010) == AbortCode.OBJECT_CANNOT_BE_MAPPED
