"""The foreign EDS files say what their headers claim (read by canopen, an independent parser)."""

from __future__ import annotations

import canopen
import pytest
from support.eds import GEAR_POLARITY, MODE_IN_RPDO, NO_CST, PDO1_INVALID

NODE = 5


def _od(path) -> canopen.LocalNode:
    return canopen.LocalNode(NODE, str(path))


def test_pdo1_invalid_traits():
    n = _od(PDO1_INVALID)
    assert n.sdo[0x1800][1].raw == 0x8000_0180 + NODE  # TPDO1 invalid
    assert [n.sdo[0x1A00][s].raw for s in range(2)] == [1, 0x6041_0010]
    assert [n.sdo[0x1600][s].raw for s in range(2)] == [1, 0x6040_0010]
    assert n.sdo[0x1400][2].raw == n.sdo[0x1800][2].raw == 255
    valid = [ch for ch in (0x1800, 0x1801, 0x1802, 0x1803) if not n.sdo[ch][1].raw >> 31]
    assert valid == [0x1801, 0x1802]
    assert n.sdo[0x1801][5].raw == 10 and n.sdo[0x1802][5].raw == 5  # event timers [ms]
    assert 0x1008 not in n.object_dictionary and 0x1003 not in n.object_dictionary
    assert n.object_dictionary[0x1018][4].default is None  # serial number left empty
    with pytest.raises(canopen.SdoAbortedError) as err:
        n.sdo.upload(0x1018, 4)
    assert err.value.code == 0x060A0023
    assert n.sdo[0x608F][1].raw == 1 << 17
    assert (n.sdo[0x60C2][1].raw, n.sdo[0x60C2][2].raw) == (2, -3)
    assert n.sdo[0x6502].raw >> 9 & 1


def test_gear_polarity_traits():
    n = _od(GEAR_POLARITY)
    assert all(n.sdo[ch][2].raw == 254 for ch in (0x1400, 0x1401, 0x1800, 0x1801))
    assert [n.sdo[0x1600][s].raw for s in range(3)] == [2, 0x6040_0010, 0x6060_0008]
    assert [n.sdo[0x1A00][s].raw for s in range(3)] == [2, 0x6041_0010, 0x6061_0008]
    assert n.object_dictionary[0x1A00][0].max == 4
    assert not n.object_dictionary[0x6077].pdo_mappable
    assert n.sdo[0x6076].raw == 950 and n.sdo[0x6072].raw == 3000
    assert (n.sdo[0x608F][1].raw, n.sdo[0x6091][1].raw, n.sdo[0x6091][2].raw) == (1 << 20, 4, 1)
    assert n.sdo[0x6092][1].raw // n.sdo[0x6091][1].raw == 250_000
    assert n.sdo[0x607E].raw == 0xC0
    assert 0x60E0 in n.object_dictionary and 0x60E1 in n.object_dictionary
    assert 0x1003 in n.object_dictionary and 0x1008 in n.object_dictionary
    assert n.sdo[0x1018][0].raw == 1 and 2 not in n.object_dictionary[0x1018]
    assert n.sdo[0x605A].raw == 6


def test_mode_in_rpdo_traits():
    n = _od(MODE_IN_RPDO)
    assert n.sdo[0x1400][1].raw == 0x200 + NODE and n.sdo[0x1400][2].raw == 255
    assert [n.sdo[0x1600][s].raw for s in range(3)] == [2, 0x6040_0010, 0x6060_0008]
    assert n.sdo[0x1800][1].raw == 0x180 + NODE  # TPDO1 valid
    assert (n.sdo[0x1800][2].raw, n.sdo[0x1800][3].raw) == (255, 10)  # inhibit 1 ms
    assert [n.sdo[0x1A00][s].raw for s in range(2)] == [1, 0x6041_0010]
    assert n.sdo[0x1801][1].raw == 0x280 + NODE
    assert (n.sdo[0x1801][2].raw, n.sdo[0x1801][5].raw) == (254, 20)
    assert [n.sdo[0x1A01][s].raw for s in range(3)] == [2, 0x6064_0020, 0x606C_0020]
    assert all(n.sdo[ch][1].raw >> 31 for ch in (0x1401, 0x1802, 0x1803))
    assert n.sdo[0x6076].raw == 2390 and n.sdo[0x608F][1].raw == 10_000
    assert n.sdo[0x1016][0].raw == 1 and list(n.object_dictionary[0x1016].subindices) == [0, 1]
    assert 0x60C2 not in n.object_dictionary and 0x1003 not in n.object_dictionary
    assert n.sdo[0x1018][4].raw == 0x12345 and n.sdo[0x1008].raw == "TEST-D servo"
    assert n.sdo[0x605A].raw == 1 and n.sdo[0x6502].raw >> 9 & 1


def test_no_cst_traits():
    n = _od(NO_CST)
    assert 0x6071 not in n.object_dictionary
    assert not n.sdo[0x6502].raw >> 9 & 1
    assert n.object_dictionary[0x6060].max == 9


def test_our_eds_reader_takes_them_too():
    from servohil.protocol.od import load_od

    for path in (PDO1_INVALID, GEAR_POLARITY, MODE_IN_RPDO, NO_CST):
        od = load_od(path)
        assert (0x6041, 0) in od and ((0x6071, 0) in od) == (path != NO_CST)
