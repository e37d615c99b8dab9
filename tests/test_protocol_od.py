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
        "[2000]\nParameterName=x\nDataType=0x0099\nAccessType=rw\n",
        "[2000]\nParameterName=x\nDataType=0x0007\nAccessType=rw\nDefaultValue=zz\n",
        "[2000sub1]\nParameterName=x\nDataType=0x0007\nAccessType=rw\n",
    ],
)
def test_malformed_eds_raises_eds_error(text):
    with pytest.raises(EdsError):
        parse_eds(text)
