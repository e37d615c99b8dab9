"""drive.eds: our parser and the canopen package's agree, and the objects are what CiA 402 says."""

import canopen
import pytest
from canopen.objectdictionary import ODArray, ODRecord, ODVariable

from servohil.protocol.od import (
    EDS_PATH,
    Access,
    DataType,
    EdsError,
    OdValues,
    decode_value,
    encode_value,
    load_od,
    parse_eds,
)

NODE_ID = 1


def _canopen_variables(od: canopen.ObjectDictionary) -> dict[tuple[int, int], ODVariable]:
    out: dict[tuple[int, int], ODVariable] = {}
    for obj in od.values():
        if isinstance(obj, ODRecord | ODArray):
            for sub in obj.values():
                out[(sub.index, sub.subindex)] = sub
        else:
            out[(obj.index, 0)] = obj
    return out


def test_canopen_loads_the_eds_and_agrees_with_od_py():
    ours = load_od()
    theirs = _canopen_variables(canopen.import_od(str(EDS_PATH), node_id=NODE_ID))
    assert set(ours) == set(theirs)
    for key, entry in ours.items():
        var = theirs[key]
        assert var.name == entry.name, key
        assert var.data_type == entry.data_type, key
        assert var.access_type == entry.access.value, key
        assert var.default == entry.default_for(NODE_ID), key
        assert var.pdo_mappable == entry.pdo_mappable, key
        assert var.min == entry.low and var.max == entry.high, key


@pytest.mark.parametrize(
    ("key", "data_type", "access", "default"),
    [
        ((0x1000, 0), DataType.UNSIGNED32, Access.RO, 0x00020192),
        ((0x1006, 0), DataType.UNSIGNED32, Access.RW, 0),
        ((0x1008, 0), DataType.VISIBLE_STRING, Access.CONST, "servohil drive emulator"),
        ((0x1016, 1), DataType.UNSIGNED32, Access.RW, 0),
        ((0x1017, 0), DataType.UNSIGNED16, Access.RW, 0),
        ((0x1400, 1), DataType.UNSIGNED32, Access.RW, 0x200 + NODE_ID),
        ((0x1400, 2), DataType.UNSIGNED8, Access.RW, 1),
        ((0x1600, 1), DataType.UNSIGNED32, Access.RW, 0x60400010),
        ((0x1600, 2), DataType.UNSIGNED32, Access.RW, 0x60710010),
        ((0x1800, 1), DataType.UNSIGNED32, Access.RW, 0x180 + NODE_ID),
        ((0x1A00, 1), DataType.UNSIGNED32, Access.RW, 0x60410010),
        ((0x1A00, 2), DataType.UNSIGNED32, Access.RW, 0x60640020),
        ((0x1A00, 3), DataType.UNSIGNED32, Access.RW, 0x60770010),
        ((0x6007, 0), DataType.INTEGER16, Access.RW, 1),
        ((0x6040, 0), DataType.UNSIGNED16, Access.RW, 0),
        ((0x6041, 0), DataType.UNSIGNED16, Access.RO, 0),
        ((0x6060, 0), DataType.INTEGER8, Access.RW, 0),
        ((0x6064, 0), DataType.INTEGER32, Access.RO, 0),
        ((0x606C, 0), DataType.INTEGER32, Access.RO, 0),
        ((0x6071, 0), DataType.INTEGER16, Access.RW, 0),
        ((0x6077, 0), DataType.INTEGER16, Access.RO, 0),
        ((0x607D, 1), DataType.INTEGER32, Access.RW, 0),
        ((0x608F, 1), DataType.UNSIGNED32, Access.RO, 250000),
        ((0x608F, 2), DataType.UNSIGNED32, Access.RO, 1),
    ],
)
def test_key_objects(key, data_type, access, default):
    entry = load_od()[key]
    assert (entry.data_type, entry.access, entry.default_for(NODE_ID)) == (
        data_type,
        access,
        default,
    )


def test_supported_drive_modes_has_cst_bit_9():
    assert load_od()[(0x6502, 0)].default == 1 << 9


def test_device_name_needs_segmented_upload():
    assert len(str(load_od()[(0x1008, 0)].default)) > 4


def test_cyclic_objects_are_mappable():
    od = load_od()
    for index in (0x6040, 0x6041, 0x6064, 0x6071, 0x6077):
        assert od[(index, 0)].pdo_mappable


def test_object_vs_subindex_existence():
    od = load_od()
    assert od.has_index(0x1018) and (0x1018, 5) not in od
    assert not od.has_index(0x2000)


@pytest.mark.parametrize(
    ("data_type", "value", "raw"),
    [
        (DataType.INTEGER8, -2, b"\xfe"),
        (DataType.INTEGER16, -1000, b"\x18\xfc"),
        (DataType.INTEGER32, -1, b"\xff\xff\xff\xff"),
        (DataType.UNSIGNED8, 255, b"\xff"),
        (DataType.UNSIGNED16, 0x6041, b"\x41\x60"),
        (DataType.UNSIGNED32, 0x00020192, b"\x92\x01\x02\x00"),
        (DataType.VISIBLE_STRING, "abc", b"abc"),
    ],
)
def test_value_codec_is_little_endian(data_type, value, raw):
    assert encode_value(data_type, value) == raw
    assert decode_value(data_type, raw) == value


@pytest.mark.parametrize(
    ("data_type", "value"),
    [(DataType.INTEGER8, 128), (DataType.UNSIGNED16, -1), (DataType.UNSIGNED32, "x")],
)
def test_value_codec_rejects_misfits(data_type, value):
    with pytest.raises(ValueError):
        encode_value(data_type, value)


def test_decode_rejects_wrong_length():
    with pytest.raises(ValueError):
        decode_value(DataType.UNSIGNED16, b"\x00")


def test_values_store_defaults_range_checks_and_reset():
    values = OdValues(load_od(), node_id=2)
    assert values.get(0x1800, 1) == 0x182
    values.set(0x6071, 0, -500)
    assert values[(0x6071, 0)] == -500
    with pytest.raises(ValueError):
        values.set(0x6071, 0, 40000)
    with pytest.raises(KeyError):
        values.set(0x2000, 0, 1)
    values.reset()
    assert values.get_int(0x6071) == 0


def test_signed_hex_limits_are_twos_complement():
    od = parse_eds(
        "[2000]\nParameterName=x\nObjectType=0x7\nDataType=0x0003\nAccessType=wo\n"
        "DefaultValue=0\nLowLimit=0xFC18\nHighLimit=1000\n"
    )
    assert od[(0x2000, 0)].limits() == (-1000, 1000)
    assert od[(0x2000, 0)].access is Access.WO


@pytest.mark.parametrize(
    "text",
    [
        "not an ini [",
        "[2000]\nParameterName=x\nDataType=zz\nAccessType=rw\n",
        "[2000]\nParameterName=x\nDataType=0x0007\nAccessType=rx\n",
        "[2000]\nParameterName=x\nAccessType=rw\n",
        "[2000]\nParameterName=x\nDataType=0x0005\nAccessType=rw\nDefaultValue=256\n",
        "[2000]\nParameterName=x\nObjectType=0x3\n",
        "[2000]\nParameterName=x\nDataType=0x0007\nAccessType=rw\nDefaultValue=zz\n",
        "[2000sub1]\nParameterName=x\nDataType=0x0007\nAccessType=rw\n",
    ],
)
def test_malformed_eds_raises_eds_error(text):
    with pytest.raises(EdsError):
        parse_eds(text)


VENDOR_LIKE = """; a vendor tool's output: comments, odd spellings, DCF values
[FileInfo]
FileName=vendor.dcf
[DeviceInfo]
ProductName=Servo 3000
Granularity=8
[DeviceComissioning]
NodeID=5
[DummyUsage]
Dummy0001=0
Dummy0002=1
Dummy0003=0
Dummy0004=0
Dummy0005=0
Dummy0006=0
Dummy0007=0
[1018]
ParameterName=Identity Object
ObjectType=9
SubNumber=2
[1018sub0]
ParameterName=Number of entries
DataType=5
AccessType=RO
DefaultValue=0x01
[1018sub1]
ParameterName=Vendor Id
DataType=0x0007
AccessType=ro
DefaultValue=0x000000AB
[1014]
ParameterName=COB-ID EMCY
ObjectType=0x07
DataType=0x0007
AccessType=rw
DefaultValue=0x80 + $NODEID
[1400]
ParameterName=RPDO1
ObjectType=0x9
[1400sub1]
ParameterName=COB-ID
DataType=0x0007
AccessType=rw
DefaultValue=$NODEID+0x80000200
[1003]
ParameterName=Pre-defined error field
ObjectType=0x8
DataType=0x0007
AccessType=ro
CompactSubObj=4
[1003Name]
NrOfEntries=1
1=Newest error
[2000]
ParameterName=Gain (float)
DataType=0x0008
AccessType=rww
DefaultValue=1.5
ParameterValue=2.25 ; commissioned
PDOMapping=1
[2001]
ParameterName=Serial
DataType=0x000A
AccessType=const
DefaultValue=DEADBEEF
[2002]
ParameterName=Firmware blob
ObjectType=0x2
DataType=0x000F
AccessType=rw
[2003]
ParameterName=Counter
DataType=0x0015
AccessType=rwr
DefaultValue=-0x10
[2004]
ParameterName=Octal
DataType=0x0006
AccessType=rw
DefaultValue=010
LowLimit=0
HighLimit=0x00FF
[2005]
ParameterName=Manufacturer record type
DataType=0x0040
AccessType=rw
[6060]
ParameterName=Modes of operation
DataType=0x0002
AccessType=rw
DefaultValue=0
ParameterValue=0x0A
[6071]
ParameterName=Target torque
DataType=0x0003
AccessType=RW
DefaultValue=0xFFFF
PDOMapping=1
"""


def test_a_vendor_like_dcf():
    od = parse_eds(VENDOR_LIKE, source="vendor.dcf")
    values = OdValues(od, node_id=5)
    assert values.get(0x1014) == 0x85 and values.get(0x1400, 1) == 0x80000205
    assert values.get(0x1018, 1) == 0xAB and od[(0x1018, 0)].access is Access.RO
    assert od.subindices(0x1003) == [0, 1, 2, 3, 4] and values.get(0x1003, 0) == 4
    assert od[(0x1003, 1)].name == "Newest error" and od[(0x1003, 2)].data_type == 7
    assert values.get(0x2000) == 2.25 and od[(0x2000, 0)].access is Access.RW  # the DCF's
    assert values.get(0x2001) == b"\xde\xad\xbe\xef" and values.get(0x2002) == b""
    assert values.get(0x2003) == -16 and od[(0x2003, 0)].data_type is DataType.INTEGER64
    assert values.get(0x2004) == 8 and od[(0x2004, 0)].limits() == (0, 255)  # CiA 306 octal
    assert od[(0x2005, 0)].data_type is DataType.DOMAIN  # a type we do not know: raw bytes
    assert values.get(0x6060) == 10 and values.get(0x6071) == -1
    assert od.dummies == {0x0002} and od.info.commissioned_node_id == 5
    assert od.info.product_name == "Servo 3000"


def test_canopen_reads_the_vendor_like_dcf_alike(tmp_path):
    path = tmp_path / "vendor.dcf"
    path.write_text(VENDOR_LIKE)
    theirs = _canopen_variables(canopen.import_od(str(path), node_id=5))
    ours = OdValues(load_od(path), node_id=5)
    for key in ((0x1014, 0), (0x1400, 1), (0x1018, 1), (0x2003, 0), (0x6060, 0)):
        var = theirs[key]
        assert ours[key] == (var.value if var.value is not None else var.default), key
    assert ours[(0x2000, 0)] == theirs[(0x2000, 0)].value
    # canopen takes a signed default in hex as unsigned (0xFFFF -> 65535, out of INTEGER16's
    # range); we read it as two's complement, as it does for the limits
    assert theirs[(0x6071, 0)].default == 0xFFFF and ours[(0x6071, 0)] == -1


def test_sub_objects_before_their_object():
    od = parse_eds("[1600sub0]\nParameterName=n\nDataType=5\nAccessType=rw\nDefaultValue=1\n"
                   "[1600]\nParameterName=RPDO1 mapping\nObjectType=0x9\n")
    assert od[(0x1600, 0)].default == 1 and od.object_names[0x1600] == "RPDO1 mapping"


def test_windows_text_loads(tmp_path):
    path = tmp_path / "win.eds"
    path.write_bytes("[2000]\nParameterName=Drehmoment \xb5Nm\nDataType=0x0007\n"
                     "AccessType=ro\nDefaultValue=7\n".encode("cp1252"))
    assert load_od(path)[(0x2000, 0)].name == "Drehmoment µNm"


@pytest.mark.parametrize(("text", "value"), [
    ("0x180+$NODEID", (0x180, True)), ("$NODEID + 0x200", (0x200, True)),
    ("$nodeid", (0, True)), ("0007", (7, False)), ("7", (7, False)), ("-12", (-12, False)),
    ("0x80000000+$NODEID", (0x80000000, True)), ("", (0, False)), ("09", (9, False)),
])
def test_eds_integer_spellings(text, value):
    from servohil.protocol.od import eds_integer

    assert eds_integer(text) == value


@pytest.mark.parametrize("text", ["1.5", "0x", "$NODEID+$NODEID", "-$NODEID", "12abc", "1++2"])
def test_eds_integer_refuses(text):
    from servohil.protocol.od import eds_integer

    with pytest.raises(ValueError):
        eds_integer(text)


def test_an_unusable_eds_is_one_line_naming_file_and_section(tmp_path):
    path = tmp_path / "bad.eds"
    path.write_text("[6071]\nParameterName=Target torque\nDataType=0x0003\nAccessType=rw\n"
                    "DefaultValue=forty\n")
    with pytest.raises(EdsError) as info:
        load_od(path)
    message = str(info.value)
    assert "\n" not in message and str(path) in message and "[6071]" in message
