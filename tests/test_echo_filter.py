"""The kernel acceptance filter on the multicast bus (protocol/echo_filter.py), in the kernel.

Own COB-IDs are dropped before they reach the socket; every other frame, any frame in a
layout the filter does not know, and any datagram that is no frame at all still arrive.
"""

import socket

import can
import pytest
from can.interfaces.udp_multicast.utils import pack_message

from servohil.emulator.clock import make_clock
from servohil.emulator.process import Emulator, running
from servohil.plant import machine
from servohil.protocol import echo_filter
from servohil.protocol.bus import open_bus
from servohil.protocol.frames import NmtCommand, encode_nmt, encode_sdo_request, encode_sync
from servohil.protocol.multicast import multicast_spec

RECV_S = 0.3  # how long a frame that should arrive may take; an absent one costs this wait
OWN = {0x000, 0x080, 0x201, 0x202, 0x601, 0x77F}


@pytest.fixture
def pair():
    spec = multicast_spec()
    with open_bus(spec) as filtered, open_bus(spec) as peer:
        assert echo_filter.drop_own(filtered, OWN)
        yield filtered, peer


def heard(bus: can.BusABC) -> list[can.Message]:
    out = []
    while (msg := bus.recv(RECV_S)) is not None:
        out.append(msg)
    return out


def frame(cob_id, data=b"\x01\x02", **kw) -> can.Message:
    return can.Message(arbitration_id=cob_id, data=data, is_extended_id=False, **kw)


@pytest.mark.parametrize("cob_id", sorted(OWN))
def test_own_cob_ids_do_not_come_back_but_reach_the_peer(pair, cob_id):
    filtered, peer = pair
    filtered.send(frame(cob_id))
    assert heard(filtered) == []
    assert [m.arbitration_id for m in heard(peer)] == [cob_id]


@pytest.mark.parametrize("cob_id", [0x001, 0x07F, 0x081, 0x0FF, 0x181, 0x182, 0x200, 0x581,
                                    0x701, 0x7FF])
def test_other_cob_ids_arrive_from_self_and_peer(pair, cob_id):
    """Ids on either side of each own one, in every msgpack width (fixint, u8, u16)."""
    filtered, peer = pair
    filtered.send(frame(cob_id, b"\x11"))
    peer.send(frame(cob_id, b"\x22"))
    got = heard(filtered)
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(cob_id, b"\x11"),
                                                               (cob_id, b"\x22")]


def test_the_filter_is_an_acceptance_filter_a_peer_s_own_id_is_dropped_too(pair):
    """As a CAN controller's: the id decides, not the sender (no process consumes what it
    sends itself, so nothing it needs is lost)."""
    filtered, peer = pair
    peer.send(frame(0x080))
    assert heard(filtered) == []


@pytest.mark.parametrize("kw", [{"is_extended_id": True}, {"is_remote_frame": True},
                                {"is_error_frame": True}])
def test_extended_remote_and_error_frames_with_an_own_id_still_arrive(pair, kw):
    filtered, _peer = pair
    msg = can.Message(arbitration_id=0x080, data=b"" if kw.get("is_remote_frame") else b"\x01",
                      **({"is_extended_id": False} | kw))
    filtered.send(msg)
    got = heard(filtered)
    assert len(got) == 1 and got[0].arbitration_id == 0x080
    assert all(getattr(got[0], k) == v for k, v in kw.items())


def test_large_ids_and_unknown_layouts_pass(pair):
    filtered, peer = pair
    sock = peer._multicast._socket
    dest = peer._multicast._send_destination
    own = pack_message(frame(0x080))
    int_stamp = own.replace(b"\xa9timestamp\xcb" + own[12:20], b"\xa9timestamp\x00")
    assert int_stamp != own
    for datagram in (b"\x8b", b"not msgpack at all" * 8, int_stamp):
        sock.sendto(datagram, dest)
    filtered.send(can.Message(arbitration_id=0x12345, is_extended_id=True, data=b"\x01"))
    raw = filtered._multicast._socket
    raw.settimeout(RECV_S)
    arrived = []
    try:
        while True:
            arrived.append(raw.recv(4096))
    except TimeoutError:
        pass
    # the timestamp packed as an integer moves every field: the filter lets it through
    assert arrived[:3] == [b"\x8b", b"not msgpack at all" * 8, int_stamp]
    assert len(arrived) == 4


def test_replacing_the_filter_takes_effect(pair):
    filtered, _peer = pair
    assert echo_filter.drop_own(filtered, {0x181})
    filtered.send(frame(0x080))
    filtered.send(frame(0x181))
    assert [m.arbitration_id for m in heard(filtered)] == [0x080]


def test_other_buses_get_no_filter():
    with can.Bus(interface="virtual", channel="echo-filter-test") as bus:
        assert echo_filter.drop_own(bus, OWN) is False


def test_program_is_within_the_kernel_s_limits():
    """Classic BPF: at most 4096 instructions, forward jumps of at most 255."""
    ins = echo_filter.program(range(0x800))
    assert len(ins) <= 4096
    assert all(0 <= jt <= 255 and 0 <= jf <= 255 for _c, jt, jf, _k in ins)
    with socket.socket(socket.AF_INET6, socket.SOCK_DGRAM) as s:
        echo_filter.attach(s, echo_filter.program({0x080}))


def _sdo_write_u32(bus, node, index, sub, value):
    bus.send(encode_sdo_request(node, bytes([0x23]) + index.to_bytes(2, "little")
                                + bytes([sub]) + value.to_bytes(4, "little")))
    while (msg := bus.recv(2.0)) is not None:
        if msg.arbitration_id == 0x580 + node:
            assert msg.data[0] == 0x60, f"SDO write 0x{index:04X}:{sub} refused: {msg.data}"
            return
    raise AssertionError("no SDO response")


def test_emulator_filters_its_own_frames_and_follows_a_tpdo_remap():
    """The drives' TPDO echoes never reach the emulator's loop, also after TPDO1 of node 1
    moves to another COB-ID (the filter is rebuilt with the routes)."""
    spec = multicast_spec()
    with open_bus(spec) as emu_bus, open_bus(spec) as master:
        emu = Emulator(emu_bus, machine.load("plant"), make_clock("lockstep", 1e-3, 10))
        assert emu.echo_filter
        with running(emu):
            _sdo_write_u32(master, 1, 0x1800, 1, 0x8000_0181)  # invalid first (CiA 301)
            _sdo_write_u32(master, 1, 0x1800, 1, 0x0000_0190)
            master.send(encode_nmt(NmtCommand.START))
            for _ in range(5):
                master.send(encode_sync())
            ids = [m.arbitration_id for m in heard(master)]
        assert ids.count(0x190) == 5 and ids.count(0x182) == 5 and 0x181 not in ids
        assert emu.received.get("echo", 0) == 0
        assert emu.received["sync"] == 5 and dict(emu.bad) == {}
