"""The lean udp_multicast path (protocol.udp_wire) against python-can's own, byte for byte.

`pack` must write exactly what python-can's `pack_message` writes, `unpack` must give the
message (or the exception) python-can's receive path gives, for every frame the loops
send and for anything else a foreign sender might put on the group; and the lean bus
must talk to python-can's unchanged `UdpMulticastBus` on one group, both ways.
"""

from __future__ import annotations

import math
import random
import socket
import time

import can
import pytest
from can.interfaces.udp_multicast import UdpMulticastBus
from can.interfaces.udp_multicast.utils import pack_message, unpack_message

from servohil.protocol import udp_wire
from servohil.protocol.bus import open_bus, resolve
from servohil.protocol.multicast import multicast_spec

SLOTS = ("timestamp", "arbitration_id", "is_extended_id", "is_remote_frame",
         "is_error_frame", "channel", "dlc", "data", "is_fd", "is_rx", "bitrate_switch",
         "error_state_indicator")


def fields(msg: can.Message) -> tuple:
    """Every attribute of a message, with its type (a bytes/bytearray or bool/int swap
    would show)."""
    out = []
    for name in SLOTS:
        value = getattr(msg, name)
        if isinstance(value, float) and math.isnan(value):
            value = "nan"
        out.append((name, type(value).__name__, value))
    return tuple(out)


def classic_frames():
    """Every standard COB-ID with 0..8 data bytes, as the loops build them."""
    for cob in range(0x800):
        n = cob % 9
        yield can.Message(arbitration_id=cob, data=bytes((cob + i) & 0xFF for i in range(n)),
                          is_extended_id=False)


def odd_frames():
    """Frames outside the lean layout or at its edges: extended ids, flags, channels,
    FD, timestamps, types msgpack writes differently, DLCs that disagree with the data."""
    ids = [0, 0x7F, 0x80, 0xFF, 0x100, 0x7FF, 0x800, 0xFFFF, 0x10000, 0x1FFFFFFF, 0x20000000]
    for aid in ids:
        yield can.Message(arbitration_id=aid, data=b"\x01\x02", is_extended_id=True)
        yield can.Message(arbitration_id=aid, data=b"", is_extended_id=False)
    for ts in (0.0, 1.5, 1.7e9 + 0.123456789, -1.0, math.inf, math.nan):
        yield can.Message(timestamp=ts, arbitration_id=0x181, data=b"\x00" * 6,
                          is_extended_id=False)
    yield can.Message(timestamp=3, arbitration_id=0x181, data=b"\x00", is_extended_id=False)
    yield can.Message(arbitration_id=0x181, is_remote_frame=True, dlc=6, is_extended_id=False)
    yield can.Message(arbitration_id=0x81, is_error_frame=True, is_extended_id=False)
    yield can.Message(arbitration_id=0x181, data=bytes(range(64)), is_fd=True,
                      bitrate_switch=True, error_state_indicator=True, is_extended_id=False)
    yield can.Message(arbitration_id=0x181, data=bytes(12), is_fd=True, is_extended_id=False)
    for channel in ("vcan0", 0, "ff11::1"):
        yield can.Message(arbitration_id=0x181, data=b"\x07", channel=channel,
                          is_extended_id=False)
    yield can.Message(arbitration_id=0x181, data=b"\x00" * 3, dlc=8, is_extended_id=False)
    yield can.Message(arbitration_id=0x181, data=b"\x00" * 9, is_extended_id=False)
    yield can.Message(arbitration_id=0x181, data=bytes(300), is_fd=True, is_extended_id=False)
    weird = can.Message(arbitration_id=0x181, data=b"\x01", is_extended_id=False)
    weird.is_extended_id = 0  # an int where a bool belongs: msgpack writes an int
    yield weird
    as_bytes = can.Message(arbitration_id=0x181, data=b"\x01", is_extended_id=False)
    as_bytes.data = b"\x01"  # bytes, not bytearray
    yield as_bytes
    yield can.Message(arbitration_id=0x181, data=b"\x01", is_rx=False, is_extended_id=False)


def python_can_receives(datagram: bytes, timestamp: float):
    """What python-can's receive path makes of a datagram: the message's fields, or the
    exception's type."""
    try:
        return fields(unpack_message(datagram, replace={"timestamp": timestamp}, check=True))
    except Exception as exc:
        return type(exc)


def lean_receives(datagram: bytes, timestamp: float):
    try:
        return fields(udp_wire.unpack(datagram, timestamp))
    except Exception as exc:
        return type(exc)


def test_pack_writes_python_cans_bytes():
    checked = 0
    for msg in (*classic_frames(), *odd_frames()):
        assert udp_wire.pack(msg) == pack_message(msg), msg
        checked += 1
    assert checked > 2048


def test_unpack_gives_python_cans_message_or_error():
    stamp = 1_700_000_000.123456
    lean = 0
    for msg in (*classic_frames(), *odd_frames()):
        datagram = pack_message(msg)
        assert lean_receives(datagram, stamp) == python_can_receives(datagram, stamp), msg
        lean += udp_wire._plain(datagram, stamp) is not None
    assert lean >= 2048  # every classic frame took the lean path


def test_unpack_of_damaged_datagrams_matches_python_can():
    """Byte flips, truncations and extensions of real frames: the same message or the
    same kind of failure, whichever path decodes them."""
    rng = random.Random(7)
    frames = [pack_message(m) for m in classic_frames()][::37]
    for _ in range(4000):
        d = bytearray(rng.choice(frames))
        what = rng.randrange(3)
        if what == 0:
            d[rng.randrange(len(d))] = rng.randrange(256)
        elif what == 1:
            del d[rng.randrange(len(d)):]
        else:
            d += bytes(rng.randrange(256) for _ in range(rng.randrange(1, 4)))
        stamp = rng.uniform(0, 2e9)
        assert lean_receives(bytes(d), stamp) == python_can_receives(bytes(d), stamp), d.hex()


def test_receive_timestamp_as_python_can():
    t = udp_wire._TIMESPEC.pack(1_700_000_000, 999_999_999)
    assert udp_wire.receive_timestamp([(socket.SOL_SOCKET, 35, t)]) == \
        1_700_000_000 + 999_999_999 * 1.0e-9
    for bad in ([], [(socket.SOL_SOCKET, 35, t)] * 2, [(0, 35, t)],
                [(socket.SOL_SOCKET, 35, udp_wire._TIMESPEC.pack(1, 10**9))]):
        with pytest.raises(can.CanOperationError):
            udp_wire.receive_timestamp(bad)


def _python_can_bus(spec: str) -> UdpMulticastBus:
    kwargs = resolve(spec)
    del kwargs["interface"]
    return UdpMulticastBus(**kwargs)  # type: ignore[arg-type]


def _recv(bus: can.BusABC, timeout: float = 2.0) -> can.Message | None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        msg = bus.recv(0.1)
        if msg is not None:
            return msg
    return None


def test_lean_bus_and_python_can_bus_hear_each_other():
    spec = multicast_spec()
    with open_bus(spec) as lean, _python_can_bus(spec) as plain:
        assert isinstance(lean, udp_wire.LeanUdpMulticastBus)
        sent = list(odd_frames())[:12] + [m for m in classic_frames()][0x180:0x190]
        sent = [m for m in sent if m.timestamp == 0.0]
        for sender, receiver in ((lean, plain), (plain, lean)):
            for msg in sent:
                sender.send(msg)
                before = time.time()
                got = _recv(receiver)
                assert got is not None, msg
                own = _recv(sender, 0.2)  # multicast loops it back to the sender too
                assert own is not None and fields(own)[1:] == fields(got)[1:]
                assert abs(got.timestamp - before) < 1.0  # the kernel's receive time
                expect = unpack_message(pack_message(msg), replace={"timestamp":
                                                                      got.timestamp})
                assert fields(got) == fields(expect)


def test_lean_bus_timeouts_and_filters():
    spec = multicast_spec()
    with open_bus(spec, can_filters=[{"can_id": 0x181, "can_mask": 0x7FF}]) as lean, \
            _python_can_bus(spec) as plain:
        assert lean.recv(0.0) is None
        t0 = time.perf_counter()
        assert lean.recv(0.05) is None
        assert time.perf_counter() - t0 >= 0.05
        plain.send(can.Message(arbitration_id=0x182, data=b"\x01", is_extended_id=False))
        plain.send(can.Message(arbitration_id=0x181, data=b"\x02", is_extended_id=False))
        got = _recv(lean)
        assert got is not None and got.arbitration_id == 0x181 and got.data == b"\x02"
        assert lean.recv(0.05) is None


def test_ready_tells_a_waiting_frame_without_taking_it():
    """`ready` (the cheap look a polling loop takes between pieces of other work) is
    False on an empty socket, True while a datagram waits, and leaves it for `recv`."""
    from servohil.protocol.bus import spin_recv, waiting_check

    spec = multicast_spec()
    with open_bus(spec) as lean, _python_can_bus(spec) as plain:
        ready = waiting_check(lean)
        assert ready is not None and not ready()
        plain.send(can.Message(arbitration_id=0x181, data=b"\x05", is_extended_id=False))
        end = time.monotonic() + 2.0
        while not ready() and time.monotonic() < end:
            time.sleep(0.001)
        assert ready()
        got = spin_recv(lean, 0.5)
        assert got is not None and got.arbitration_id == 0x181 and got.data == b"\x05"
        assert not ready()
    with can.Bus(interface="virtual", channel="ready-test") as virtual:
        assert waiting_check(virtual) is None  # no cheap look: a receive tells


def test_lean_bus_sends_on_a_connected_socket_with_the_bus_sockets_hop_limit():
    """The sender is bound to the bus's port and connected to its group on the interface
    the bus socket joined it on, with its hop limit (0: never off this host), and hears
    nothing; a send with a timeout leaves the receive socket blocking as it was (the lean
    receive stays lean)."""
    spec = multicast_spec()
    with open_bus(spec) as lean, _python_can_bus(spec) as plain:
        sender, sock = lean._sender, lean._socket
        assert sender is not None
        group, port = resolve(spec)["channel"], resolve(spec)["port"]
        peer = sender.getpeername()
        assert peer[:2] == (group, port)
        assert sender.getsockname()[1] == sock.getsockname()[1] == port  # no other port held
        assert udp_wire.joined_interfaces(socket.inet_pton(socket.AF_INET6, group)) == {peer[3]}
        hops = (socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_HOPS)
        assert sender.getsockopt(*hops) == sock.getsockopt(*hops) == 0
        for i, timeout in enumerate((None, 0.5, None)):
            lean.send(can.Message(arbitration_id=0x181, data=bytes([i]), is_extended_id=False),
                      timeout)
            got = _recv(plain)
            assert got is not None and got.data == bytes([i])
        assert sock.gettimeout() is None
        plain.send(can.Message(arbitration_id=0x182, data=b"\x01", is_extended_id=False))
        assert _recv(lean) is not None
        with pytest.raises(BlockingIOError):  # connected to the group: it receives nothing
            sender.recv(udp_wire.MAX_DATAGRAM, socket.MSG_DONTWAIT)


def test_joined_interfaces_reads_the_kernels_table(tmp_path):
    group = socket.inet_pton(socket.AF_INET6, "ff11::1234")
    table = tmp_path / "igmp6"
    rows = ["1    lo              ff010000000000000000000000000001     1 00000008 0",
            f"4    eth0            {group.hex()}     1 00000004 0"]
    table.write_text("\n".join(rows) + "\n")
    assert udp_wire.joined_interfaces(group, str(table)) == {4}
    table.write_text("\n".join([*rows, f"2    eth1            {group.hex()}     1 4 0"]))
    assert udp_wire.joined_interfaces(group, str(table)) == {2, 4}
    assert udp_wire.joined_interfaces(group, str(tmp_path / "absent")) == set()


def test_a_sender_that_cannot_be_made_is_none(monkeypatch):
    """A socket the system refuses (no descriptor left) leaves the bus on ``sendto``."""
    spec = multicast_spec()
    with open_bus(spec) as lean:
        def refuse(*args, **kwargs):
            raise OSError(24, "Too many open files")

        monkeypatch.setattr(udp_wire.socket, "socket", refuse)
        assert udp_wire.connected_sender(lean._socket, resolve(spec)["channel"],
                                         resolve(spec)["port"]) is None
        monkeypatch.undo()


def test_a_group_joined_on_no_one_interface_is_sent_with_sendto(tmp_path, monkeypatch):
    """Where the interface of a scoped group is not known (no table, or several rows),
    there is no connected sender and the bus sends with python-can's ``sendto``."""
    spec = multicast_spec()
    monkeypatch.setattr(udp_wire, "IGMP6", str(tmp_path / "absent"))
    with open_bus(spec) as lean, _python_can_bus(spec) as plain:
        assert lean._sender is None
        lean.send(can.Message(arbitration_id=0x182, data=b"\x09", is_extended_id=False))
        got = _recv(plain)
        assert got is not None and got.arbitration_id == 0x182 and got.data == b"\x09"
