"""EMCY (emergency) frames, 0x080 + node id, with CiA 301/402 error codes and register bits."""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum, IntFlag

import can

from servohil.protocol.frames import (
    EMCY_BASE,
    check_node_id,
    frame_payload,
    message,
    node_of,
)


class EmcyCode(IntEnum):
    """Emergency error codes (CiA 301 table 21 and CiA 402 for drives)."""

    NO_ERROR = 0x0000  # error reset: all errors gone
    GENERIC = 0x1000
    CURRENT = 0x2000
    CURRENT_DEVICE_INPUT_SIDE = 0x2100
    CURRENT_INSIDE_THE_DEVICE = 0x2200
    CURRENT_DEVICE_OUTPUT_SIDE = 0x2300
    CONTINUOUS_OVER_CURRENT = 0x2310
    SHORT_CIRCUIT = 0x2320
    VOLTAGE = 0x3000
    MAINS_VOLTAGE = 0x3100
    VOLTAGE_INSIDE_THE_DEVICE = 0x3200
    DC_LINK_OVER_VOLTAGE = 0x3210
    DC_LINK_UNDER_VOLTAGE = 0x3220
    OUTPUT_VOLTAGE = 0x3300
    TEMPERATURE = 0x4000
    AMBIENT_TEMPERATURE = 0x4100
    DEVICE_TEMPERATURE = 0x4200
    DEVICE_OVER_TEMPERATURE = 0x4210
    MOTOR_OVER_TEMPERATURE = 0x4310
    DEVICE_HARDWARE = 0x5000
    DEVICE_SOFTWARE = 0x6000
    INTERNAL_SOFTWARE = 0x6100
    USER_SOFTWARE = 0x6200
    DATA_SET = 0x6300
    PARAMETER_ERROR = 0x6320
    ADDITIONAL_MODULES = 0x7000
    MOTOR_BLOCKED = 0x7121
    SENSOR = 0x7300
    POSITION_SENSOR = 0x7305
    MONITORING = 0x8000
    COMMUNICATION = 0x8100
    CAN_OVERRUN = 0x8110
    CAN_ERROR_PASSIVE = 0x8120
    HEARTBEAT_OR_LIFE_GUARD = 0x8130
    RECOVERED_FROM_BUS_OFF = 0x8140
    COB_ID_COLLISION = 0x8150
    PROTOCOL_ERROR = 0x8200
    PDO_LENGTH_ERROR = 0x8210  # PDO not processed due to length error
    PDO_LENGTH_EXCEEDED = 0x8220
    DAM_MPDO_NOT_PROCESSED = 0x8230
    SYNC_LENGTH_ERROR = 0x8240
    RPDO_TIMEOUT = 0x8250
    VELOCITY_CONTROLLER = 0x8400
    POSITION_CONTROLLER = 0x8600
    FOLLOWING_ERROR = 0x8611
    REFERENCE_LIMIT = 0x8612
    EXTERNAL_ERROR = 0x9000
    ADDITIONAL_FUNCTIONS = 0xF000
    DEVICE_SPECIFIC = 0xFF00


class ErrorRegister(IntFlag):
    """Bits of the error register 0x1001, copied into every EMCY."""

    GENERIC = 1 << 0
    CURRENT = 1 << 1
    VOLTAGE = 1 << 2
    TEMPERATURE = 1 << 3
    COMMUNICATION = 1 << 4
    DEVICE_PROFILE = 1 << 5
    MANUFACTURER = 1 << 7


@dataclass(frozen=True)
class Emcy:
    node_id: int
    error_code: int
    error_register: int
    manufacturer: bytes = b"\x00" * 5

    @property
    def code(self) -> EmcyCode | int:
        """The error code as an EmcyCode where it is a known one."""
        try:
            return EmcyCode(self.error_code)
        except ValueError:
            return self.error_code


def error_text(code: int) -> str:
    """An error code (EMCY, 0x603F) as hex, with its CiA 301/402 name where it has one, or
    else the class its high byte or nibble names (0x23A0: current device output side,
    class 0x2300)."""
    try:
        return f"0x{code:04X} ({_name(EmcyCode(code))})"
    except ValueError:
        pass
    for mask in (0xFF00, 0xF000):
        if code & mask == 0:  # 0x0000 is no error, not a class
            continue
        try:
            return f"0x{code:04X} ({_name(EmcyCode(code & mask))}, class 0x{code & mask:04X})"
        except ValueError:
            continue
    return f"0x{code:04X}"


def _name(code: EmcyCode) -> str:
    return code.name.lower().replace("_", " ")


def encode_emcy(
    node_id: int, error_code: int, error_register: int, manufacturer: bytes = b""
) -> can.Message:
    """EMCY frame: error code u16, error register u8, 5 manufacturer bytes (zero padded)."""
    if len(manufacturer) > 5:
        raise ValueError(f"EMCY manufacturer field is 5 bytes, got {len(manufacturer)}")
    data = (
        int(error_code).to_bytes(2, "little")
        + bytes((int(error_register),))
        + bytes(manufacturer).ljust(5, b"\x00")
    )
    return message(EMCY_BASE + check_node_id(node_id), data)


def decode_emcy(msg: object) -> Emcy:
    cob_id, data = frame_payload(msg, dlc=8)
    node_id = node_of(cob_id, EMCY_BASE)
    return Emcy(node_id, int.from_bytes(data[0:2], "little"), data[2], data[3:8])
