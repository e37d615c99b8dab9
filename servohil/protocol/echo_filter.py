"""A kernel acceptance filter for python-can's `udp_multicast` bus: drop our own COB-IDs.

Multicast loops every frame back to its sender, and python-can cannot turn that off, so
each loop used to wake for, receive, unpack and throw away its own frames: per 1 kHz
cycle three for the master (SYNC, two RPDOs) and two for the drives (their TPDOs), each
~20 µs of Python and a wake-up.  A CAN controller has acceptance filters for this; on
Linux a socket has one too: a classic BPF program (SO_ATTACH_FILTER) that the kernel runs
on every datagram before queueing it.  `drop_own` attaches one that drops the standard
(11-bit) data frames whose COB-ID is in a given set, the way `can.BusABC.set_filters`
reaches into the kernel on socketcan.

The program reads python-can's wire format (`udp_wire`; python-can's
`pack_message`: a msgpack map whose first keys are ``timestamp`` (float64),
``arbitration_id``, ``is_extended_id``, ``is_remote_frame``, ``is_error_frame``).  It
drops a datagram only when that whole layout is where it expects it and the id is one
of ours; anything else (another python-can version's layout, a foreign sender's odd
encoding) passes, and the process's own software filtering still applies, so the filter
can only save work, never hide a frame the process consumes.  The kernel shows a UDP
socket's filter the datagram from its UDP header on: the payload starts at offset 8.
"""

from __future__ import annotations

import contextlib
import ctypes
import socket
import struct
from collections.abc import Iterable

import can

from servohil.protocol import udp_wire

SO_ATTACH_FILTER = getattr(socket, "SO_ATTACH_FILTER", 26)
UDP_HEADER = 8
ACCEPT, DROP = 0xFFFF_FFFF, 0

# classic BPF opcodes (linux/filter.h)
_LDW, _LDH, _LDB = 0x20, 0x28, 0x30  # A <- packet[k] (word, half, byte; network order)
_LD_LEN = 0x80  # A <- the datagram's length
_LDB_X = 0x50  # A <- packet[X + k]
_LDX_IMM = 0x01  # X <- k
_ST, _LD_MEM = 0x02, 0x60  # M[k] <- A, A <- M[k]
_JA, _JEQ, _JGE = 0x05, 0x15, 0x35
_RET = 0x06

# where python-can's layout (udp_wire) puts what the program reads
_MAP11, _FLOAT64 = udp_wire.HEAD[0], udp_wire.HEAD[-1]  # map of 11; timestamp's float64
_ARB_AT = len(udp_wire.HEAD) + 8
_ARB_KEY = int.from_bytes(udp_wire.ARBITRATION_ID[:4], "big")  # 0xAE then "arb"
_ID = udp_wire.ID_AT  # the id's msgpack integer: fixint, 0xCC u8 or 0xCD u16
_FLAG_KEYS = [udp_wire.key(k) for k in ("is_extended_id", "is_remote_frame", "is_error_frame")]
_FALSE = 0xC2
_BLOCK = 200  # id comparisons between two drop returns
MIN_LENGTH = UDP_HEADER + _ID + 3 + sum(len(k) + 1 for k in _FLAG_KEYS)
"""Up to the last byte read: is_error_frame's value after a three-byte id."""


def program(cob_ids: Iterable[int]) -> list[tuple[int, int, int, int]]:
    """The filter as (code, jt, jf, k) instructions."""
    p = UDP_HEADER
    ins: list[tuple[int, str | None, str | None, int | str] | str] = []  # and labels

    def op(code: int, k: int | str = 0, jt: str | None = None, jf: str | None = None) -> None:
        ins.append((code, jt, jf, k))

    op(_LD_LEN)
    op(_JGE, MIN_LENGTH, None, "accept")  # a read past the end would drop it
    op(_LDB, p)
    op(_JEQ, _MAP11, None, "accept")
    op(_LDB, p + len(udp_wire.HEAD) - 1)
    op(_JEQ, _FLOAT64, None, "accept")
    op(_LDW, p + _ARB_AT)
    op(_JEQ, _ARB_KEY, None, "accept")
    op(_LDB, p + _ID)
    op(_JGE, 0x80, "wider", None)
    op(_ST, 0)  # fixint: the id is the byte
    op(_LDX_IMM, 1)
    op(_JA, "flags")
    ins.append("wider")
    op(_JEQ, 0xCC, None, "u16")
    op(_LDB, p + _ID + 1)
    op(_ST, 0)
    op(_LDX_IMM, 2)
    op(_JA, "flags")
    ins.append("u16")
    op(_JEQ, 0xCD, None, "accept")
    op(_LDH, p + _ID + 1)
    op(_ST, 0)
    op(_LDX_IMM, 3)
    ins.append("flags")  # X: the id's length; then three keys, each followed by False
    at = p + _ID
    for key in _FLAG_KEYS:
        op(_LDB_X, at)
        op(_JEQ, key[0], None, "accept")
        at += len(key)
        op(_LDB_X, at)
        op(_JEQ, _FALSE, None, "accept")
        at += 1
    op(_LD_MEM, 0)
    op(_JA, "ids")
    ins.append("accept")
    op(_RET, ACCEPT)
    ins.append("ids")  # in blocks, so that every conditional jump stays within 255
    ids = sorted(set(cob_ids))
    for b in range(0, len(ids), _BLOCK):
        for cob_id in ids[b:b + _BLOCK]:
            op(_JEQ, cob_id, f"drop{b}", None)
        op(_JA, f"next{b}")
        ins.append(f"drop{b}")
        op(_RET, DROP)
        ins.append(f"next{b}")
    op(_RET, ACCEPT)

    labels: dict[str, int] = {}  # label -> index of the instruction after it
    count = 0
    for x in ins:
        if isinstance(x, str):
            labels[x] = count
        else:
            count += 1
    out: list[tuple[int, int, int, int]] = []
    for x in ins:
        if isinstance(x, str):
            continue
        code, jt, jf, k = x
        here = len(out)
        if isinstance(k, str):  # _JA to a label
            out.append((code, 0, 0, labels[k] - here - 1))
            continue
        out.append((code, 0 if jt is None else labels[jt] - here - 1,
                    0 if jf is None else labels[jf] - here - 1, k))
    return out


def attach(sock: socket.socket, instructions: list[tuple[int, int, int, int]]) -> None:
    """Replace the socket's filter (atomically: no datagram sees neither)."""
    code = b"".join(struct.pack("HBBI", *i) for i in instructions)
    buf = ctypes.create_string_buffer(code, len(code))
    sock.setsockopt(socket.SOL_SOCKET, SO_ATTACH_FILTER,
                    struct.pack("HL", len(instructions), ctypes.addressof(buf)))


def drop_own(bus: can.BusABC, cob_ids: Iterable[int]) -> bool:
    """On a `udp_multicast` bus, have the kernel drop frames with these COB-IDs (the ones
    this process sends); whether a filter is now attached.  Other buses: nothing to do
    (socketcan and real hardware do not return a process its own frames)."""
    try:
        from can.interfaces.udp_multicast import UdpMulticastBus
    except ImportError:
        return False
    sock = getattr(getattr(bus, "_multicast", None), "_socket", None)
    if not isinstance(bus, UdpMulticastBus) or sock is None:
        return False
    with contextlib.suppress(OSError):
        attach(sock, program(cob_ids))
        return True
    return False
