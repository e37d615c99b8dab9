"""The master's bus port: SDO corner cases of CiA 301 and python-can errors never escaping."""

from __future__ import annotations

import collections

import can
import pytest

from servohil.controller.busio import MasterPort, SdoError
from servohil.protocol.od import DataType
from servohil.protocol.sdo_abort import AbortCode, abort_text


class ScriptedBus:
    """Answers each SDO request with ``reply(payload)`` (None: silence); records sends."""

    def __init__(self, reply, fail_sends: int = 0) -> None:
        self.reply, self.fail_sends = reply, fail_sends
        self.sent: list[can.Message] = []
        self.queue: collections.deque[can.Message] = collections.deque()

    def send(self, msg, timeout=None):
        if self.fail_sends:
            self.fail_sends -= 1
            raise can.CanOperationError("Failed to transmit: [Errno 105] No buffer space")
        self.sent.append(msg)
        if msg.arbitration_id & 0x780 == 0x600:
            answer = self.reply(bytes(msg.data))
            if answer is not None:
                self.queue.append(can.Message(arbitration_id=0x580 + (msg.arbitration_id & 0x7F),
                                              data=answer, is_extended_id=False))

    def recv(self, timeout=None):
        return self.queue.popleft() if self.queue else None

    def shutdown(self):
        pass


def test_an_expedited_upload_without_size_indication_is_read_by_the_type():
    # 0x42: expedited, size not indicated: all four bytes carry data (CiA 301 7.2.4.3.3)
    bus = ScriptedBus(lambda req: bytes((0x42,)) + req[1:4] + bytes((0x07, 0x00, 0xAA, 0xBB)))
    port = MasterPort(bus, [1])
    assert port.read(1, 0x6041, 0, DataType.UNSIGNED16) == 0x0007
    assert port.read(1, 0x6061, 0, DataType.INTEGER8) == 7
    assert port.read(1, 0x1000, 0, DataType.UNSIGNED32) == 0xBBAA0007


def test_an_sdo_timeout_is_aborted_with_0x05040000_before_each_retry():
    bus = ScriptedBus(lambda req: None)
    port = MasterPort(bus, [3])
    port.sdo_timeout, port.sdo_retries = 0.02, 2
    with pytest.raises(SdoError) as err:
        port.read(3, 0x1018, 4, DataType.UNSIGNED32)
    assert err.value.code is None and "no SDO response to 0x1018:4 (identity)" in str(err.value)
    requests = [bytes(m.data) for m in bus.sent if m.arbitration_id == 0x603]
    assert [r[0] for r in requests] == [0x40, 0x80, 0x40, 0x80]  # upload, abort, upload, abort
    assert requests[1][1:4] == bytes((0x18, 0x10, 4))
    assert int.from_bytes(requests[1][4:], "little") == AbortCode.SDO_PROTOCOL_TIMED_OUT


@pytest.mark.parametrize("code", [0x060A0023, 0x06040041, 0x06040042, 0x06090011, 0x06020000])
def test_an_abort_is_one_line_naming_node_object_and_the_standard_text(code):
    bus = ScriptedBus(lambda req: bytes((0x80,)) + req[1:4] + code.to_bytes(4, "little"))
    port = MasterPort(bus, [2])
    with pytest.raises(SdoError) as err:
        port.write(2, 0x1A00, 3, DataType.UNSIGNED32, 0x6077_0010)
    text = str(err.value)
    assert text == (f"node 2: SDO write 0x1A00:3 (TPDO1 mapping) aborted by the drive: "
                    f"0x{code:08X} {abort_text(code)}")
    assert "unknown" not in text and "\n" not in text and err.value.code == code


def test_the_standard_abort_texts():
    assert abort_text(0x060A0023) == "resource not available: SDO connection"
    assert abort_text(0x06040041) == "object cannot be mapped to the PDO"
    assert abort_text(0x06090011) == "sub-index does not exist"
    assert abort_text(0x06020000) == "object does not exist in the object dictionary"
    assert abort_text(0x0BAD0000) == "manufacturer-specific or unknown abort code"


def test_a_send_error_is_retried_briefly_then_reported_never_raised():
    bus = ScriptedBus(lambda req: None, fail_sends=3)
    port = MasterPort(bus, [1])
    assert port.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
    assert port.syncs == 1 and not port.send_failures  # the retry got it out
    bus.fail_sends = 10**9
    assert not port.send(can.Message(arbitration_id=0x201, data=b"\x02\x00\x00\x00",
                                     is_extended_id=False))
    assert port.send_failures == {"rpdo1": 1}
    assert any("No buffer space" in k for k in port.bus_errors)


def test_an_sdo_request_the_bus_refused_is_not_waited_for():
    bus = ScriptedBus(lambda req: None, fail_sends=10**9)
    port = MasterPort(bus, [1])
    port.sdo_timeout = 5.0  # would take 15 s if it waited
    with pytest.raises(SdoError, match="not sent"):
        port.write(1, 0x6040, 0, DataType.UNSIGNED16, 0)


def test_a_faults_cause_comes_from_0x603f_else_the_last_emcy():
    """`master.fault_cause`: 0x603F where the drive answers with an error in it; else the
    last EMCY of that node, unless it was the error reset; a silent node is not asked."""
    from servohil.controller import master

    class Port:
        def __init__(self, code: int | None, emcy: list) -> None:
            self.code, self.emcy, self.asked = code, emcy, 0

        def read(self, node, index, subindex, data_type, **kw):
            self.asked += 1
            if self.code is None:
                raise SdoError("no such object", node, index, subindex, 0x06020000)
            return self.code

    emcy = [(0.1, 1, 0x8130), (0.2, 2, 0x2310), (0.3, 3, 0x2310), (0.4, 3, 0x0000)]
    assert master.fault_cause(Port(0x5530, emcy), 1) == (
        "node 1 reports error code 0x603F = 0x5530 (device hardware, class 0x5000)")
    assert master.fault_cause(Port(None, emcy), 1) == (
        "node 1's last EMCY was 0x8130 (heartbeat or life guard)")
    assert master.fault_cause(Port(0, emcy), 2) == (
        "node 2's last EMCY was 0x2310 (continuous over current)")
    assert master.fault_cause(Port(None, emcy), 3) is None  # reset since: gone
    assert master.fault_cause(Port(None, []), 1) is None
    silent = Port(0x2310, emcy)
    assert master.fault_cause(silent, 1, silent=True).startswith("node 1's last EMCY was 0x8130")
    assert silent.asked == 0
