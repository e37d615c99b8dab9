"""python-can's `udp_multicast` frames without python-can's per-frame overhead.

python-can sends each CAN frame as one UDP datagram holding a msgpack map of the
message's eleven fields in a fixed order (`can.interfaces.udp_multicast.utils.
pack_message`), and receives one with ``select``, ``recvmsg`` (the kernel's receive
timestamp), ``msgpack.unpackb``, a checked ``can.Message`` and the bus's filters.  For a
1 kHz loop that handles five frames a cycle, that path is a large share of the cycle.

`pack` writes the same bytes for a classic frame from precomputed pieces, and `unpack`
reads a datagram of exactly that layout back into the `can.Message` python-can would
build; anything else (another layout, a channel, CAN FD, a value outside the checks of
``can.Message(check=True)``) goes to python-can's own `pack_message`/`unpack_message`, so
the result is python-can's in every case (tests/test_udp_wire.py compares both ways).

`LeanUdpMulticastBus` is python-can's `UdpMulticastBus` (its socket, options, filters,
shutdown) with `send` and `recv` through these: every process on the bus, lean or not,
reads what the others write.  It receives on python-can's socket and sends on a second
one connected to the group (`connected_sender`, on the same port): the same datagrams
reach the same sockets, without the kernel's route lookup and Python's address parsing
per datagram.  `open_bus` opens it for ``udp_multicast``.
"""

from __future__ import annotations

import logging
import select
import socket
import struct
import time
from typing import Any

import can
from can import CanProtocol
from can.interfaces.udp_multicast import UdpMulticastBus
from can.interfaces.udp_multicast.bus import SO_TIMESTAMPNS
from can.interfaces.udp_multicast.utils import pack_message, unpack_message

KEYS = ("timestamp", "arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame",
        "channel", "dlc", "data", "is_fd", "bitrate_switch", "error_state_indicator")
"""The map's keys in the order python-can writes them."""
MAX_DATAGRAM = 4096  # python-can's receive buffer


def key(name: str) -> bytes:
    """A key as msgpack writes it: a fixstr (python-can's keys are all under 32 bytes)."""
    return bytes([0xA0 | len(name)]) + name.encode()


_NIL, _FALSE, _TRUE, _F64, _BIN8 = b"\xc0", b"\xc2", b"\xc3", b"\xcb", b"\xc4"
HEAD = b"\x8b" + key("timestamp") + _F64
"""A map of 11 entries, then the timestamp's key and a float64 marker."""
ARBITRATION_ID = key("arbitration_id")
ID_AT = len(HEAD) + 8 + len(ARBITRATION_ID)
"""Where the arbitration id's msgpack integer starts."""
_EXT, _RTR, _ERR = key("is_extended_id"), key("is_remote_frame"), key("is_error_frame")
_FLAGS = _RTR + _FALSE + _ERR + _FALSE + key("channel") + _NIL + key("dlc")
"""After is_extended_id's value, for a data frame on no channel: up to dlc's value."""
_STANDARD, _EXTENDED = _EXT + _FALSE + _FLAGS, _EXT + _TRUE + _FLAGS
_DATA_BIN8 = key("data") + _BIN8
_TAIL = key("is_fd") + _FALSE + key("bitrate_switch") + _FALSE \
    + key("error_state_indicator") + _FALSE
"""A classic frame's last three entries."""
_MIDDLE = [bytes((n,)) + _DATA_BIN8 + bytes((n,)) for n in range(9)]
"""dlc's value, data's key and the bin8 length of n data bytes."""
_SHORTEST = ID_AT + 1 + len(_STANDARD) + len(_MIDDLE[0]) + len(_TAIL)  # 1-byte id, no data
_DOUBLE = struct.Struct(">d")
_U16, _U32 = struct.Struct(">H"), struct.Struct(">I")
_TIMESPEC = struct.Struct("@ll")  # python-can's received_timestamp_struct


def _uint(value: int) -> bytes:
    """A non-negative int below 2**32 as msgpack packs it (smallest encoding)."""
    if value < 0x80:
        return bytes((value,))
    if value < 0x100:
        return b"\xcc" + bytes((value,))
    if value < 0x10000:
        return b"\xcd" + _U16.pack(value)
    return b"\xce" + _U32.pack(value)


_ID_STANDARD = [ARBITRATION_ID + _uint(i) + _STANDARD for i in range(0x800)]
"""From arbitration_id's key to dlc's key, for each standard id of a classic data frame."""


def pack(msg: can.Message) -> bytes:
    """The datagram python-can's `pack_message` makes of ``msg``."""
    aid, data, ts = msg.arbitration_id, msg.data, msg.timestamp
    n = len(data)
    if (msg.is_extended_id is False and msg.is_remote_frame is False
            and msg.is_error_frame is False and msg.is_fd is False
            and msg.bitrate_switch is False and msg.error_state_indicator is False
            and msg.channel is None and type(aid) is int and 0 <= aid < 0x800
            and n <= 8 and msg.dlc == n and type(msg.dlc) is int and type(ts) is float
            and type(data) in (bytearray, bytes)):
        return b"".join((HEAD, _DOUBLE.pack(ts), _ID_STANDARD[aid], _MIDDLE[n], data, _TAIL))
    return pack_message(msg)


def _plain(datagram: bytes, timestamp: float) -> can.Message | None:
    """The message of a classic data frame on no channel in python-can's layout, checked
    as ``can.Message(check=True)`` would; None for anything else."""
    if (len(datagram) < _SHORTEST or not datagram.startswith(HEAD)
            or datagram[len(HEAD) + 8:ID_AT] != ARBITRATION_ID):
        return None
    tag = datagram[ID_AT]
    if tag < 0x80:
        aid, at = tag, ID_AT + 1
    elif tag == 0xCD:
        aid, at = _U16.unpack_from(datagram, ID_AT + 1)[0], ID_AT + 3
    elif tag == 0xCC:
        aid, at = datagram[ID_AT + 1], ID_AT + 2
    elif tag == 0xCE:
        aid, at = _U32.unpack_from(datagram, ID_AT + 1)[0], ID_AT + 5
    else:
        return None
    end = at + len(_STANDARD)
    flags = datagram[at:end]
    if flags == _STANDARD:
        extended = False
    elif flags == _EXTENDED:
        extended = True
    else:
        return None
    n = datagram[end + 7] if len(datagram) > end + 7 else 9
    start = end + 8
    if (n > 8 or datagram[end:start] != _MIDDLE[n] or datagram[start + n:] != _TAIL
            or aid >= (0x20000000 if extended else 0x800)):
        return None
    msg = can.Message.__new__(can.Message)
    msg.timestamp = timestamp
    msg.arbitration_id = aid
    msg.is_extended_id = extended
    msg.is_remote_frame = msg.is_error_frame = msg.is_fd = False
    msg.bitrate_switch = msg.error_state_indicator = False
    msg.is_rx = True
    msg.channel = None
    msg.dlc = n
    msg.data = bytearray(datagram[start:start + n])
    return msg


def unpack(datagram: bytes, timestamp: float) -> can.Message:
    """The message python-can's bus returns for ``datagram`` received at ``timestamp``
    (`unpack_message` with the receive time, checked); its exceptions for a bad one."""
    msg = _plain(datagram, timestamp)
    if msg is None:
        msg = unpack_message(datagram, replace={"timestamp": timestamp}, check=True)
    return msg


def receive_timestamp(ancillary: list[tuple[int, int, bytes]]) -> float:
    """The kernel's receive time (SO_TIMESTAMPNS) of a datagram, as python-can computes it."""
    if len(ancillary) != 1:
        raise can.CanOperationError("Only requested a single extra field but got a "
                                    "different amount")
    level, kind, data = ancillary[0]
    if level != socket.SOL_SOCKET or kind != SO_TIMESTAMPNS:
        raise can.CanOperationError("received control message type that was not requested")
    seconds, nanoseconds = _TIMESPEC.unpack(data)
    if nanoseconds >= 1e9:
        raise can.CanOperationError(f"Timestamp nanoseconds field was out of range: "
                                    f"{nanoseconds} not less than 1e9")
    return float(seconds + nanoseconds * 1.0e-9)


_LOG = logging.getLogger("can.bus")  # where BusABC.recv logs what it received
IGMP6 = "/proc/net/igmp6"
"""Linux's table of the IPv6 groups joined on each interface (index, name, group, …)."""


def joined_interfaces(group: bytes, table: str | None = None) -> set[int]:
    """The indexes of the interfaces on which this host has joined the IPv6 ``group``
    (16 bytes), from ``table`` (default `IGMP6`); empty where it cannot be read."""
    try:
        with open(IGMP6 if table is None else table) as f:
            rows = [line.split() for line in f]
    except OSError:
        return set()
    wanted = group.hex()
    return {int(row[0]) for row in rows if len(row) >= 3 and row[2] == wanted
            and row[0].isdigit()}


def connected_sender(sock: socket.socket, group: str, port: int) -> socket.socket | None:
    """A UDP socket connected to ``(group, port)`` whose datagrams go where those of the
    bus socket ``sock``'s ``sendto`` go: from the bus's port (bound beside ``sock``, as
    python-can binds it, so a bus holds no other port), with the same hop limit (0 on
    servohil's own groups: never off this host), on the same interface.  A group that
    needs a scope (interface- or link-local IPv6, as servohil's are) is sent on the one
    interface the bus socket joined it on (the route the kernel took for the join is the
    one ``sendto`` takes).  Being connected to the group, it receives nothing.  None where
    the interface is not one, or the socket cannot be made: send with ``sendto`` then."""
    family = sock.family
    if family not in (socket.AF_INET, socket.AF_INET6):
        return None
    try:
        out = socket.socket(family, socket.SOCK_DGRAM)
    except OSError:
        return None
    try:
        out.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        if hasattr(socket, "SO_REUSEPORT"):
            out.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
        peer: tuple[str, int] | tuple[str, int, int, int] = (group, port)
        if family == socket.AF_INET6:
            hops = sock.getsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_HOPS)
            out.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_HOPS, hops)
            packed = socket.inet_pton(family, group)
            if packed[1] & 0x0F in (1, 2):  # interface- or link-local: needs an interface
                where = joined_interfaces(packed)
                if len(where) != 1:
                    out.close()
                    return None
                peer = (group, port, 0, where.pop())
        else:
            ttl = sock.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL)
            out.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, ttl)
        out.bind(("", port))
        out.connect(peer)
    except OSError:
        out.close()
        return None
    return out


class LeanUdpMulticastBus(UdpMulticastBus):
    """python-can's `UdpMulticastBus` whose `send` and `recv` use `pack` and `unpack`
    (sending on a `connected_sender` where one can be made): the same frames, the same
    timestamps, filters and errors.  Where the socket has no nanosecond timestamps (not
    Linux) it is python-can's bus unchanged."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        multicast = self._multicast
        self._socket: socket.socket = multicast._socket
        self._ancillary = multicast.received_ancillary_buffer_size
        self._lean = multicast.timestamp_nanosecond
        self._waiting = select.poll()
        self._waiting.register(self._socket, select.POLLIN)
        self._sender = (connected_sender(self._socket, multicast.group, multicast.port)
                        if self._lean else None)
        self._send_timeout: float | None = None

    def ready(self) -> bool:
        """Whether a datagram waits on the socket: one ``poll``, cheaper than a `recv(0)`
        that finds none (the exception of a non-blocking ``recvmsg``), for a loop that has
        other work while it waits.  A datagram the filters drop counts too."""
        return bool(self._waiting.poll(0))

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self._can_protocol is not CanProtocol.CAN_FD and msg.is_fd:
            raise can.CanOperationError("cannot send FD message over bus with CAN FD disabled")
        sender = self._sender
        if sender is None:
            self._multicast.send(pack(msg), timeout)
            return
        data = pack(msg)
        if timeout != self._send_timeout:  # as python-can's send: the timeout is the socket's
            self._send_timeout = timeout
            sender.settimeout(timeout)
        try:
            if sender.send(data) < len(data):
                raise TimeoutError()
        except TimeoutError:
            raise can.CanTimeoutError() from None
        except OSError as error:
            raise can.CanOperationError("failed to send via socket") from error

    def shutdown(self) -> None:
        """python-can's (periodic tasks stopped, its socket closed), then the sender's."""
        super().shutdown()
        sender = getattr(self, "_sender", None)  # None too where __init__ did not finish
        if sender is not None:
            try:
                sender.close()
            except OSError as exc:
                _LOG.error("could not close IP socket: %s", exc)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """The next frame that passes the filters, or None after ``timeout`` seconds (None:
        wait for ever), as `BusABC.recv`; a frame already waiting costs no ``select``."""
        sock = self._socket
        if not self._lean or sock.gettimeout() is not None:
            return super().recv(timeout)
        deadline = None if timeout is None else time.perf_counter() + timeout
        while True:
            try:
                datagram, ancillary, _flags, _sender = sock.recvmsg(
                    MAX_DATAGRAM, self._ancillary, socket.MSG_DONTWAIT)
            except BlockingIOError:
                left = None if deadline is None else deadline - time.perf_counter()
                if left is not None and left <= 0.0:
                    return None
                try:
                    ready, _, _ = select.select([sock], [], [], left)
                except OSError as exc:
                    raise can.CanOperationError(
                        f"Failed to wait for IP/UDP socket: {exc}") from exc
                if not ready:
                    return None
                continue
            except OSError as exc:
                raise can.CanOperationError(f"failed to receive from IP/UDP socket: {exc}") \
                    from exc
            timestamp = receive_timestamp(ancillary)
            try:
                msg = unpack(datagram, timestamp)
            except Exception as exc:
                raise can.CanOperationError("could not unpack received message") from exc
            if ((self._can_protocol is CanProtocol.CAN_FD or not msg.is_fd)
                    and (self._filters is None or self._matches_filters(msg))):
                if _LOG.isEnabledFor(self.RECV_LOGGING_LEVEL):
                    _LOG.log(self.RECV_LOGGING_LEVEL, "Received: %s", msg)
                return msg
            if deadline is not None and time.perf_counter() >= deadline:
                return None
