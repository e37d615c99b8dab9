"""Interoperability with the canopen package on a virtual bus.

A canopen master (Network + RemoteNode from drive.eds) talks to our SdoServer, and our client
codec talks to a canopen LocalNode built from drive.eds.
"""

import threading
import uuid
from collections.abc import Iterator

import can
import canopen
import pytest
from canopen.sdo.exceptions import SdoAbortedError
from support.canopen_drive import network as connect

from servohil.protocol import objects
from servohil.protocol.frames import (
    FrameError,
    decode_sdo_request,
    decode_sdo_response,
    encode_sdo_request,
    encode_sdo_response,
)
from servohil.protocol.od import EDS_PATH, DataType, OdValues, load_od
from servohil.protocol.pdo import TPDO1, PdoLayout
from servohil.protocol.sdo import SdoServer
from servohil.protocol.sdo_abort import AbortCode
from servohil.protocol.sdo_client import RemoteSdoAbort, SdoDownload, SdoUpload

NODE = 1
RECV_TIMEOUT = 2.0  # upper bound for a reply to arrive; never asserted on


class SdoServerLoop:
    """Test helper: a thread that feeds SDO requests from a bus to SdoServer.handle."""

    def __init__(self, bus: can.BusABC, server: SdoServer) -> None:
        self.bus, self.server = bus, server
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(0.02)
            if msg is None:
                continue
            try:
                node_id, payload = decode_sdo_request(msg)
            except FrameError:
                continue
            if node_id == self.server.node_id:
                response = self.server.handle(payload)
                if response is not None:
                    self.bus.send(encode_sdo_response(node_id, response))

    def __enter__(self) -> "SdoServerLoop":
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()


@pytest.fixture
def channel() -> str:
    return f"interop-{uuid.uuid4()}"


@pytest.fixture
def master_and_server(channel) -> Iterator[tuple[canopen.RemoteNode, SdoServer]]:
    server = SdoServer(OdValues(load_od(), NODE))
    network = connect(channel)
    node = canopen.RemoteNode(NODE, str(EDS_PATH))
    node.sdo.RESPONSE_TIMEOUT = RECV_TIMEOUT
    network.add_node(node)
    with can.Bus(interface="virtual", channel=channel) as bus, SdoServerLoop(bus, server):
        try:
            yield node, server
        finally:
            network.disconnect()


def test_canopen_master_reads_our_server(master_and_server):
    node, _ = master_and_server
    assert node.sdo[0x1000].raw == 0x00020192
    assert node.sdo["Manufacturer device name"].raw == "servohil drive emulator"
    assert node.sdo[0x1018][1].raw == 0
    assert node.sdo[0x608F][1].raw == 250000
    assert node.sdo[0x6502].raw & 1 << 9
    assert node.sdo.upload(0x1008, 0) == b"servohil drive emulator"


def test_canopen_master_writes_our_server(master_and_server):
    node, server = master_and_server
    node.sdo[0x6060].raw = 10
    node.sdo[0x6071].raw = -300
    node.sdo[0x1017].raw = 100
    node.sdo[0x1016][1].raw = objects.consumer_heartbeat_entry(0x7F, 250)
    assert server.values[objects.MODES_OF_OPERATION] == 10
    assert server.values[objects.TARGET_TORQUE] == -300
    assert node.sdo[0x1017].raw == 100
    assert server.values[objects.CONSUMER_HEARTBEAT_TIME] == 0x7F << 16 | 250


@pytest.mark.parametrize(
    ("index", "sub", "data", "code"),
    [
        (0x2000, 0, b"\x00\x00", AbortCode.OBJECT_DOES_NOT_EXIST),
        (0x1018, 7, b"\x00\x00\x00\x00", AbortCode.SUBINDEX_DOES_NOT_EXIST),
        (0x6041, 0, b"\x00\x00", AbortCode.WRITE_TO_READ_ONLY),
        (0x605A, 0, b"\x09\x00", AbortCode.VALUE_TOO_HIGH),
        (0x6040, 0, b"\x00", AbortCode.DATA_TYPE_LENGTH_MISMATCH),
    ],
)
def test_canopen_master_sees_our_abort_codes(master_and_server, index, sub, data, code):
    node, _ = master_and_server
    with pytest.raises(SdoAbortedError) as info:
        node.sdo.download(index, sub, data)
    assert info.value.code == code


def test_canopen_master_remaps_tpdo1_and_our_codec_follows(master_and_server):
    node, server = master_and_server
    node.tpdo.read()
    assert [v.index for v in node.tpdo[1].map] == [0x6041, 0x6064, 0x6077]
    tpdo = node.tpdo[1]
    tpdo.clear()
    tpdo.add_variable(0x6041)
    tpdo.add_variable(0x606C)
    tpdo.add_variable(0x6061)
    tpdo.enabled = True
    tpdo.trans_type = 1
    tpdo.save()
    layout = PdoLayout.from_values(server.values, TPDO1)
    assert layout.valid and layout.cob_id == 0x181
    assert layout.keys == (
        objects.STATUSWORD,
        objects.VELOCITY_ACTUAL,
        objects.MODES_OF_OPERATION_DISPLAY,
    )


def test_canopen_remap_while_operational_is_refused(master_and_server):
    node, server = master_and_server
    server.operational = True
    node.tpdo.read()
    node.tpdo[1].add_variable(0x606C)
    with pytest.raises(SdoAbortedError) as info:
        node.tpdo[1].save()
    assert info.value.code == AbortCode.CANNOT_STORE_DEVICE_STATE


class LocalNodeClient:
    """Our pure client codec driven over a bus against a canopen LocalNode."""

    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus

    def run(self, transfer):
        request = transfer.request()
        while request is not None:
            self.bus.send(encode_sdo_request(NODE, request))
            request = transfer.feed(self._response())
        return transfer

    def _response(self) -> bytes:
        while (msg := self.bus.recv(RECV_TIMEOUT)) is not None:
            try:
                node_id, payload = decode_sdo_response(msg)
            except FrameError:
                continue
            if node_id == NODE:
                return payload
        raise AssertionError("no SDO response from the LocalNode")


@pytest.fixture
def local_node(channel) -> Iterator[tuple[canopen.LocalNode, LocalNodeClient]]:
    network = connect(channel)
    node = canopen.LocalNode(NODE, str(EDS_PATH))
    network.add_node(node)
    with can.Bus(interface="virtual", channel=channel) as bus:
        try:
            yield node, LocalNodeClient(bus)
        finally:
            network.disconnect()


def test_our_client_reads_a_canopen_local_node(local_node):
    _, client = local_node
    assert client.run(SdoUpload(0x1008, 0)).data == b"servohil drive emulator"
    assert client.run(SdoUpload(0x1000, 0)).value(DataType.UNSIGNED32) == 0x00020192
    assert client.run(SdoUpload(0x1800, 1)).value(DataType.UNSIGNED32) == 0x180 + NODE


def test_our_client_writes_a_canopen_local_node(local_node):
    node, client = local_node
    client.run(SdoDownload.of_value(0x6071, 0, DataType.INTEGER16, -123))
    assert node.sdo[0x6071].raw == -123
    data = (objects.consumer_heartbeat_entry(2, 500)).to_bytes(4, "little")
    client.run(SdoDownload(0x1016, 1, data, segmented=True))
    assert node.sdo[0x1016][1].raw == 2 << 16 | 500


def test_our_client_gets_a_canopen_local_node_abort(local_node):
    _, client = local_node
    with pytest.raises(RemoteSdoAbort) as info:
        client.run(SdoUpload(0x2000, 0))
    assert info.value.code == AbortCode.OBJECT_DOES_NOT_EXIST
