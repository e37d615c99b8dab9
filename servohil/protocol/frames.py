"""CiA 301 frame codecs between `can.Message` and typed values: NMT, heartbeat, SYNC, SDO.

Every decoder accepts any `can.Message` (or anything else) and either returns a value or
raises `FrameError` with a one-line reason; nothing else escapes. EMCY and PDO frames have
their own modules (emcy.py, pdo.py) built on the checks here.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import can

# Function codes of the CiA 301 predefined connection set (COB-ID = function code + node id).
NMT_COB_ID = 0x000
SYNC_COB_ID = 0x080
EMCY_BASE = 0x080
TPDO1_BASE = 0x180
RPDO1_BASE = 0x200
SDO_RESPONSE_BASE = 0x580  # server -> client
SDO_REQUEST_BASE = 0x600  # client -> server
HEARTBEAT_BASE = 0x700

MAX_NODE_ID = 127


class FrameError(ValueError):
    """A CAN frame is not the CANopen message the decoder expected (one-line reason)."""


def frame_payload(msg: object, *, dlc: int | tuple[int, ...] | None = None) -> tuple[int, bytes]:
    """(arbitration id, data) of a classic 11-bit data frame, else FrameError.

    `dlc` is the required data length (or the allowed lengths); the DLC field and the data
    must agree, which python-can does not enforce for messages built with check=False.
    """
    if not isinstance(msg, can.Message):
        raise FrameError(f"not a can.Message but {type(msg).__name__}")
    arbitration_id = msg.arbitration_id
    if isinstance(arbitration_id, bool) or not isinstance(arbitration_id, int):
        raise FrameError(f"arbitration id is {type(arbitration_id).__name__}, not int")
    if msg.is_error_frame or msg.is_remote_frame:
        raise FrameError(f"0x{arbitration_id:X}: error or remote frame, not a data frame")
    if msg.is_extended_id or not 0 <= arbitration_id <= 0x7FF:
        raise FrameError(f"arbitration id 0x{arbitration_id:X} is not an 11-bit CANopen COB-ID")
    try:
        data = bytes(msg.data if msg.data is not None else b"")
    except (TypeError, ValueError):
        raise FrameError(f"0x{arbitration_id:03X}: data is not bytes") from None
    if msg.dlc != len(data):
        raise FrameError(f"0x{arbitration_id:03X}: DLC {msg.dlc!r} but {len(data)} data bytes")
    if len(data) > 8:
        raise FrameError(f"0x{arbitration_id:03X}: {len(data)} data bytes, CAN carries 8")
    allowed = (dlc,) if isinstance(dlc, int) else dlc
    if allowed is not None and len(data) not in allowed:
        want = " or ".join(str(n) for n in allowed)
        raise FrameError(f"0x{arbitration_id:03X}: DLC {len(data)}, expected {want}")
    return arbitration_id, data


def node_of(cob_id: int, base: int) -> int:
    """The node id in `cob_id` = base + node id (1..127), else FrameError."""
    node_id = cob_id - base
    if not 1 <= node_id <= MAX_NODE_ID:
        raise FrameError(f"COB-ID 0x{cob_id:03X} is not 0x{base:03X} + a node id 1..127")
    return node_id


def check_node_id(node_id: int, *, allow_broadcast: bool = False) -> int:
    """Validate a node id for encoding (ValueError: a programming error, not a bad frame)."""
    low = 0 if allow_broadcast else 1
    if not low <= node_id <= MAX_NODE_ID:
        raise ValueError(f"node id {node_id} not in {low}..{MAX_NODE_ID}")
    return node_id


def message(cob_id: int, data: bytes) -> can.Message:
    """A classic 11-bit data frame."""
    return can.Message(arbitration_id=cob_id, data=data, is_extended_id=False)


# --- NMT ---------------------------------------------------------------------------------


class NmtCommand(IntEnum):
    """NMT module control command specifiers (byte 0 of COB-ID 0x000)."""

    START = 0x01
    STOP = 0x02
    ENTER_PRE_OPERATIONAL = 0x80
    RESET_NODE = 0x81
    RESET_COMMUNICATION = 0x82


@dataclass(frozen=True)
class NmtRequest:
    command: NmtCommand
    node_id: int
    """0 addresses all nodes."""

    def addresses(self, node_id: int) -> bool:
        return self.node_id in (0, node_id)


def encode_nmt(command: NmtCommand, node_id: int = 0) -> can.Message:
    check_node_id(node_id, allow_broadcast=True)
    return message(NMT_COB_ID, bytes((NmtCommand(command), node_id)))


def decode_nmt(msg: object) -> NmtRequest:
    cob_id, data = frame_payload(msg, dlc=2)
    if cob_id != NMT_COB_ID:
        raise FrameError(f"COB-ID 0x{cob_id:03X} is not NMT (0x000)")
    try:
        command = NmtCommand(data[0])
    except ValueError:
        raise FrameError(f"NMT: bad command byte 0x{data[0]:02X}") from None
    if data[1] > MAX_NODE_ID:
        raise FrameError(f"NMT: node id {data[1]} > {MAX_NODE_ID}")
    return NmtRequest(command, data[1])


# --- Heartbeat / boot-up -----------------------------------------------------------------


class NmtState(IntEnum):
    """NMT state byte of heartbeat frames (0x00 is the boot-up message)."""

    BOOT_UP = 0x00
    STOPPED = 0x04
    OPERATIONAL = 0x05
    PRE_OPERATIONAL = 0x7F

    @property
    def label(self) -> str:
        """The state's name as CiA 301 writes it: "pre-operational", "boot-up", …"""
        return self.name.lower().replace("_", "-")


@dataclass(frozen=True)
class Heartbeat:
    node_id: int
    state: NmtState
    toggle: bool = False
    """Bit 7: only node guarding responses toggle; heartbeats send 0."""


def encode_heartbeat(node_id: int, state: NmtState) -> can.Message:
    return message(HEARTBEAT_BASE + check_node_id(node_id), bytes((NmtState(state),)))


def decode_heartbeat(msg: object) -> Heartbeat:
    cob_id, data = frame_payload(msg, dlc=1)
    node_id = node_of(cob_id, HEARTBEAT_BASE)
    try:
        state = NmtState(data[0] & 0x7F)
    except ValueError:
        raise FrameError(f"heartbeat: bad NMT state byte 0x{data[0]:02X}") from None
    return Heartbeat(node_id, state, bool(data[0] & 0x80))


# --- SYNC --------------------------------------------------------------------------------


def encode_sync(counter: int | None = None) -> can.Message:
    """SYNC, with the optional counter byte (1..240, CiA 301) when given."""
    if counter is None:
        return message(SYNC_COB_ID, b"")
    if not 1 <= counter <= 240:
        raise ValueError(f"SYNC counter {counter} not in 1..240")
    return message(SYNC_COB_ID, bytes((counter,)))


def decode_sync(msg: object) -> int | None:
    """The SYNC counter, or None for a SYNC without one."""
    cob_id, data = frame_payload(msg, dlc=(0, 1))
    if cob_id != SYNC_COB_ID:
        raise FrameError(f"COB-ID 0x{cob_id:03X} is not SYNC (0x080)")
    if not data:
        return None
    if not 1 <= data[0] <= 240:
        raise FrameError(f"SYNC: counter {data[0]} not in 1..240")
    return data[0]


# --- SDO transport -----------------------------------------------------------------------


def encode_sdo_request(node_id: int, payload: bytes) -> can.Message:
    """Client -> server SDO frame (0x600 + node id) carrying an 8-byte payload."""
    return message(SDO_REQUEST_BASE + check_node_id(node_id), _sdo_bytes(payload))


def encode_sdo_response(node_id: int, payload: bytes) -> can.Message:
    """Server -> client SDO frame (0x580 + node id) carrying an 8-byte payload."""
    return message(SDO_RESPONSE_BASE + check_node_id(node_id), _sdo_bytes(payload))


def decode_sdo_request(msg: object) -> tuple[int, bytes]:
    """(server node id, payload) of a client -> server SDO frame."""
    cob_id, data = frame_payload(msg, dlc=8)
    return node_of(cob_id, SDO_REQUEST_BASE), data


def decode_sdo_response(msg: object) -> tuple[int, bytes]:
    """(server node id, payload) of a server -> client SDO frame."""
    cob_id, data = frame_payload(msg, dlc=8)
    return node_of(cob_id, SDO_RESPONSE_BASE), data


def _sdo_bytes(payload: bytes) -> bytes:
    if len(payload) != 8:
        raise ValueError(f"SDO payload must be 8 bytes, got {len(payload)}")
    return bytes(payload)
