"""The emulator's struct-compiled PDO codec agrees with protocol.pdo.PdoLayout."""

import can
import pytest
from hypothesis import given
from hypothesis import strategies as st

from servohil.emulator.drive import DriveValues
from servohil.emulator.pdo_codec import PdoCodec
from servohil.protocol import objects as obj
from servohil.protocol.frames import FrameError
from servohil.protocol.od import load_od
from servohil.protocol.pdo import RPDO1, TPDO1, PdoLayout, PdoLengthError

OD = load_od()


@given(sw=st.integers(0, 0xFFFF), pos=st.integers(-(2**31), 2**31 - 1),
       tq=st.integers(-(2**15), 2**15 - 1))
def test_tpdo_encode_matches_the_layout(sw, pos, tq):
    values = DriveValues(OD, 1)
    values.set(*obj.STATUSWORD, sw)
    values.set(*obj.POSITION_ACTUAL, pos)
    values.set(*obj.TORQUE_ACTUAL, tq)
    layout = PdoLayout.from_values(values, TPDO1)
    fast = PdoCodec(layout).encode(values)
    slow = layout.encode({k: values.get(*k) for k in layout.keys})
    assert (fast.arbitration_id, bytes(fast.data), fast.is_extended_id) == (
        slow.arbitration_id, bytes(slow.data), slow.is_extended_id)


@given(data=st.binary(max_size=8), cob=st.sampled_from([0x201, 0x202]),
       dlc_offset=st.sampled_from([0, 0, 0, 1]), ext=st.booleans(), rtr=st.booleans())
def test_rpdo_decode_matches_the_layout(data, cob, dlc_offset, ext, rtr):
    layout = PdoLayout.from_values(DriveValues(OD, 1), RPDO1)
    msg = can.Message(arbitration_id=cob, data=data, dlc=len(data) + dlc_offset,
                      is_extended_id=ext, is_remote_frame=rtr, check=False)
    try:
        expected = layout.decode(msg)
    except FrameError as exc:
        with pytest.raises(type(exc)):
            PdoCodec(layout).decode(msg)
    else:
        assert PdoCodec(layout).decode(msg) == expected


def test_length_error_keeps_its_emcy_code():
    layout = PdoLayout.from_values(DriveValues(OD, 1), RPDO1)
    with pytest.raises(PdoLengthError) as info:
        PdoCodec(layout).decode(can.Message(arbitration_id=0x201, data=b"\x0f",
                                            is_extended_id=False))
    assert info.value.emcy_code == 0x8210
