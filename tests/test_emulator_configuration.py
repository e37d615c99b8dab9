"""What a CiA 402 master's configuration phase writes, in the CiA 301 order, our drive takes;
out of that order it answers the aborts a real drive gives."""

import pytest
from support.emulator import Script, make_emulator, rpdo, tpdo_fields

from servohil.protocol import objects as obj
from servohil.protocol.cia402 import State
from servohil.protocol.frames import NmtCommand
from servohil.protocol.sdo_abort import AbortCode
from servohil.protocol.sdo_client import RemoteSdoAbort


@pytest.fixture
def script():
    emu, bus = make_emulator()
    return Script(emu, bus)


def configure_pdo(script: Script, node: int, comm: int, entries: list[int], kind: int,
                  cob_id: int) -> list[tuple[int, int, int]]:
    """The CiA 301 remapping order: disable, count 0, entries, count, type, enable."""
    writes = [(comm, 1, 0x80000000 | cob_id), (comm + 0x200, 0, 0)]
    writes += [(comm + 0x200, sub, e) for sub, e in enumerate(entries, start=1)]
    writes += [(comm + 0x200, 0, len(entries)), (comm, 2, kind), (comm, 1, cob_id)]
    for index, sub, value in writes:
        script.write(node, index, sub, value)
    return writes


def refused(script: Script, node: int, index: int, sub: int, value: int) -> int:
    with pytest.raises(RemoteSdoAbort) as info:
        script.write(node, index, sub, value)
    return info.value.code


def test_the_configuration_phase_is_taken_and_read_back(script):
    configure_pdo(script, 1, 0x1400, [0x60400010, 0x60710010], 1, 0x201)
    configure_pdo(script, 1, 0x1800, [0x60410010, 0x60640020, 0x60770010], 1, 0x181)
    script.write(1, 0x60C2, 1, 1)
    script.write(1, 0x60C2, 2, -3)
    script.write(1, *obj.MODES_OF_OPERATION, 10)
    script.write(1, *obj.COMMUNICATION_CYCLE_PERIOD, 1000)
    script.write(1, *obj.MAX_TORQUE, 1500)
    script.write(1, 0x60E0, 0, 1200)
    script.write(1, 0x60E1, 0, 1400)
    assert [script.read(1, 0x1600, s) for s in range(3)] == [2, 0x60400010, 0x60710010]
    assert [script.read(1, 0x1A00, s) for s in range(4)] == [3, 0x60410010, 0x60640020,
                                                               0x60770010]
    assert script.read(1, 0x1400, 2) == script.read(1, 0x1800, 2) == 1
    assert (script.read(1, 0x60C2, 1), script.read(1, 0x60C2, 2)) == (1, -3)
    assert script.read(1, *obj.MODES_OF_OPERATION_DISPLAY) == 10
    assert script.read(1, *obj.MAX_TORQUE) == 1500
    script.enable(1, torque=3000)
    node = script.emu.nodes[1]
    assert node.state is State.OPERATION_ENABLED
    assert node.torque_permille == 1200  # the tightest of 0x6072 and 0x60E0
    script.send(rpdo(1, 0x0F, -3000))
    statusword, _, _ = tpdo_fields(next(m for m in script.sync() if m.arbitration_id == 0x181))
    assert statusword & 1 << 11  # internal limit active
    script.sync()
    assert node.torque_permille == -1400


def test_a_shorter_tpdo_after_remapping(script):
    configure_pdo(script, 1, 0x1800, [0x60410010, 0x60640020], 1, 0x181)
    script.nmt(NmtCommand.START, 1)
    frames = [m for m in script.sync() if m.arbitration_id == 0x181]
    assert len(frames) == 1 and len(frames[0].data) == 6


@pytest.mark.parametrize(("index", "sub", "value", "code"), [
    (0x1A00, 0, 0, AbortCode.UNSUPPORTED_ACCESS),  # the PDO still valid
    (0x1A00, 1, 0x60410010, AbortCode.UNSUPPORTED_ACCESS),
    (0x1800, 1, 0x182, AbortCode.VALUE_RANGE_EXCEEDED),  # a new CAN-ID while valid
    (0x1800, 2, 252, AbortCode.VALUE_RANGE_EXCEEDED),  # RTR only
    (0x1800, 3, 10, AbortCode.VALUE_RANGE_EXCEEDED),  # inhibit time while valid
    (0x6060, 0, 8, AbortCode.VALUE_RANGE_EXCEEDED),  # a mode this drive cannot run
    (0x2000, 0, 1, AbortCode.OBJECT_DOES_NOT_EXIST),
])
def test_out_of_order_or_impossible_writes_abort(script, index, sub, value, code):
    from servohil.protocol.od import DataType
    from servohil.protocol.sdo_client import SdoDownload

    if index == 0x2000:  # not in the dictionary: the client names the type itself
        with pytest.raises(RemoteSdoAbort) as info:
            script._transfer(1, SdoDownload.of_value(index, sub, DataType.UNSIGNED8, value))
        assert info.value.code == code
        return
    assert refused(script, 1, index, sub, value) == code


def test_entries_need_the_count_at_zero_and_mapping_its_rules(script):
    script.write(1, 0x1800, 1, 0x80000181)
    assert refused(script, 1, 0x1A00, 1, 0x60410010) == AbortCode.UNSUPPORTED_ACCESS
    script.write(1, 0x1A00, 0, 0)
    assert refused(script, 1, 0x1A00, 1, 0x10000020) == AbortCode.OBJECT_CANNOT_BE_MAPPED
    assert refused(script, 1, 0x1A00, 1, 0x60640010) == AbortCode.OBJECT_CANNOT_BE_MAPPED
    assert refused(script, 1, 0x1A00, 1, 0x20000020) == AbortCode.OBJECT_DOES_NOT_EXIST
    assert refused(script, 1, 0x1800, 1, 0x181) == AbortCode.VALUE_RANGE_EXCEEDED  # count 0
    for sub, entry in enumerate([0x60640020, 0x606C0020, 0x60410010], start=1):
        script.write(1, 0x1A00, sub, entry)
    assert refused(script, 1, 0x1A00, 0, 3) == AbortCode.MAPPING_LENGTH_EXCEEDED  # 80 bits
    script.write(1, 0x1A00, 0, 2)
    script.write(1, 0x1800, 1, 0x181)
    assert [script.read(1, 0x1A00, s) for s in range(3)] == [2, 0x60640020, 0x606C0020]


def test_no_remapping_while_operational(script):
    script.nmt(NmtCommand.START, 1)
    script.write(1, 0x1800, 1, 0x80000181)
    assert refused(script, 1, 0x1A00, 0, 0) == AbortCode.CANNOT_STORE_DEVICE_STATE
