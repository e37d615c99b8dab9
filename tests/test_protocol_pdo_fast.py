"""PdoLayout's compiled fast paths agree with its checked paths, bad frames and values too."""

import re

import can
import pytest
from hypothesis import given
from hypothesis import strategies as st

from servohil.protocol import objects as obj
from servohil.protocol.frames import FrameError
from servohil.protocol.od import OdValues, load_od
from servohil.protocol.pdo import RPDO1, TPDO1, PdoLayout, PdoLengthError

OD = load_od()
RPDO = PdoLayout.from_values(OdValues(OD, 1), RPDO1)
TPDO = PdoLayout.from_values(OdValues(OD, 1), TPDO1)


def _frame(msg: can.Message) -> tuple:
    return msg.arbitration_id, bytes(msg.data), msg.dlc, msg.is_extended_id


@given(sw=st.integers(-5, 0x1_0005), pos=st.integers(-(2**31) - 5, 2**31 + 5),
       tq=st.one_of(st.integers(-(2**15) - 5, 2**15 + 5), st.floats(-4e4, 4e4)))
def test_encode_matches_the_checked_path(sw, pos, tq):
    fields = {obj.STATUSWORD: sw, obj.POSITION_ACTUAL: pos, obj.TORQUE_ACTUAL: tq}
    try:
        expected = TPDO._encode_checked(fields)
    except ValueError:
        with pytest.raises(ValueError):
            TPDO.encode(fields)
        with pytest.raises(ValueError):
            TPDO.encode_values([sw, pos, tq])
    else:
        assert _frame(TPDO.encode(fields)) == _frame(expected)
        assert _frame(TPDO.encode_values([sw, pos, tq])) == _frame(expected)


def test_encode_names_a_missing_field():
    with pytest.raises(ValueError, match="no value for 0x6071"):
        RPDO.encode({obj.CONTROLWORD: 0x0F})


@given(data=st.binary(max_size=9), cob=st.sampled_from([0x201, 0x202, 0x181]),
       dlc_offset=st.sampled_from([0, 0, 0, 1]), ext=st.booleans(), rtr=st.booleans(),
       err=st.booleans(), float_id=st.booleans())
def test_decode_matches_the_checked_path(data, cob, dlc_offset, ext, rtr, err, float_id):
    msg = can.Message(arbitration_id=float(cob) if float_id else cob, data=data,
                      dlc=len(data) + dlc_offset, is_extended_id=ext, is_remote_frame=rtr,
                      is_error_frame=err, check=False)
    try:
        expected = RPDO._decode_checked(msg)
    except FrameError as exc:
        with pytest.raises(type(exc), match=re.escape(str(exc))):
            RPDO.decode(msg)
    else:
        assert RPDO.decode(msg) == expected


def test_length_error_keeps_its_emcy_code():
    with pytest.raises(PdoLengthError) as info:
        RPDO.decode(can.Message(arbitration_id=0x201, data=b"\x0f", is_extended_id=False))
    assert info.value.emcy_code == 0x8210


def test_invalid_pdo_is_refused():
    values = OdValues(OD, 1)
    values.set(RPDO1.communication_index, 1, 0x8000_0201)
    invalid = PdoLayout.from_values(values, RPDO1)
    with pytest.raises(FrameError, match="not valid"):
        invalid.decode(can.Message(arbitration_id=0x201, data=bytes(4), is_extended_id=False))


def test_a_layout_pickles_with_its_fast_path():
    """The recorders hand layouts to their writer processes."""
    import pickle

    copy = pickle.loads(pickle.dumps(TPDO))
    assert copy == TPDO
    fields = {obj.STATUSWORD: 0x0237, obj.POSITION_ACTUAL: -5, obj.TORQUE_ACTUAL: 12}
    assert _frame(copy.encode(fields)) == _frame(TPDO._encode_checked(fields))
