"""SDO abort codes (CiA 301 table 22), their standard texts, and the exception carrying one."""

from __future__ import annotations

from enum import IntEnum


class AbortCode(IntEnum):
    """The SDO abort codes of CiA 301."""

    TOGGLE_BIT_NOT_ALTERNATED = 0x05030000
    SDO_PROTOCOL_TIMED_OUT = 0x05040000
    COMMAND_SPECIFIER_INVALID = 0x05040001
    INVALID_BLOCK_SIZE = 0x05040002
    INVALID_SEQUENCE_NUMBER = 0x05040003
    CRC_ERROR = 0x05040004
    OUT_OF_MEMORY = 0x05040005
    UNSUPPORTED_ACCESS = 0x06010000
    READ_OF_WRITE_ONLY = 0x06010001
    WRITE_TO_READ_ONLY = 0x06010002
    OBJECT_DOES_NOT_EXIST = 0x06020000
    OBJECT_CANNOT_BE_MAPPED = 0x06040041
    MAPPING_LENGTH_EXCEEDED = 0x06040042
    GENERAL_PARAMETER_INCOMPATIBILITY = 0x06040043
    GENERAL_INTERNAL_INCOMPATIBILITY = 0x06040047
    HARDWARE_ERROR = 0x06060000
    DATA_TYPE_LENGTH_MISMATCH = 0x06070010
    DATA_TYPE_LENGTH_TOO_HIGH = 0x06070012
    DATA_TYPE_LENGTH_TOO_LOW = 0x06070013
    SUBINDEX_DOES_NOT_EXIST = 0x06090011
    VALUE_RANGE_EXCEEDED = 0x06090030
    VALUE_TOO_HIGH = 0x06090031
    VALUE_TOO_LOW = 0x06090032
    MAX_LESS_THAN_MIN = 0x06090036
    RESOURCE_NOT_AVAILABLE = 0x060A0023
    GENERAL_ERROR = 0x08000000
    CANNOT_STORE = 0x08000020
    CANNOT_STORE_LOCAL_CONTROL = 0x08000021
    CANNOT_STORE_DEVICE_STATE = 0x08000022
    NO_OBJECT_DICTIONARY = 0x08000023
    NO_DATA_AVAILABLE = 0x08000024


ABORT_TEXT: dict[int, str] = {
    AbortCode.TOGGLE_BIT_NOT_ALTERNATED: "toggle bit not alternated",
    AbortCode.SDO_PROTOCOL_TIMED_OUT: "SDO protocol timed out",
    AbortCode.COMMAND_SPECIFIER_INVALID: "client/server command specifier not valid or unknown",
    AbortCode.INVALID_BLOCK_SIZE: "invalid block size",
    AbortCode.INVALID_SEQUENCE_NUMBER: "invalid sequence number",
    AbortCode.CRC_ERROR: "CRC error",
    AbortCode.OUT_OF_MEMORY: "out of memory",
    AbortCode.UNSUPPORTED_ACCESS: "unsupported access to an object",
    AbortCode.READ_OF_WRITE_ONLY: "attempt to read a write only object",
    AbortCode.WRITE_TO_READ_ONLY: "attempt to write a read only object",
    AbortCode.OBJECT_DOES_NOT_EXIST: "object does not exist in the object dictionary",
    AbortCode.OBJECT_CANNOT_BE_MAPPED: "object cannot be mapped to the PDO",
    AbortCode.MAPPING_LENGTH_EXCEEDED: "the number and length of the objects to be mapped "
                                       "would exceed the PDO length",
    AbortCode.GENERAL_PARAMETER_INCOMPATIBILITY: "general parameter incompatibility",
    AbortCode.GENERAL_INTERNAL_INCOMPATIBILITY: "general internal incompatibility in the device",
    AbortCode.HARDWARE_ERROR: "access failed due to a hardware error",
    AbortCode.DATA_TYPE_LENGTH_MISMATCH: "data type does not match, length of service "
                                         "parameter does not match",
    AbortCode.DATA_TYPE_LENGTH_TOO_HIGH: "data type does not match, length of service "
                                         "parameter too high",
    AbortCode.DATA_TYPE_LENGTH_TOO_LOW: "data type does not match, length of service "
                                        "parameter too low",
    AbortCode.SUBINDEX_DOES_NOT_EXIST: "sub-index does not exist",
    AbortCode.VALUE_RANGE_EXCEEDED: "invalid value for parameter",
    AbortCode.VALUE_TOO_HIGH: "value of parameter written too high",
    AbortCode.VALUE_TOO_LOW: "value of parameter written too low",
    AbortCode.MAX_LESS_THAN_MIN: "maximum value is less than minimum value",
    AbortCode.RESOURCE_NOT_AVAILABLE: "resource not available: SDO connection",
    AbortCode.GENERAL_ERROR: "general error",
    AbortCode.CANNOT_STORE: "data cannot be transferred or stored to the application",
    AbortCode.CANNOT_STORE_LOCAL_CONTROL: "data cannot be transferred or stored to the "
                                          "application because of local control",
    AbortCode.CANNOT_STORE_DEVICE_STATE: "data cannot be transferred or stored to the "
                                         "application because of the present device state",
    AbortCode.NO_OBJECT_DICTIONARY: "object dictionary dynamic generation failed or no "
                                    "object dictionary is present",
    AbortCode.NO_DATA_AVAILABLE: "no data available",
}


def abort_text(code: int) -> str:
    """CiA 301's text for an abort code; manufacturer codes are named as such."""
    text = ABORT_TEXT.get(code)
    if text is not None:
        return text
    return "manufacturer-specific or unknown abort code"


class SdoAbort(Exception):
    """An SDO transfer was (or must be) aborted with `code`."""

    def __init__(self, code: int, index: int = 0, subindex: int = 0) -> None:
        self.code = int(code)
        self.index = index
        self.subindex = subindex
        super().__init__(f"SDO abort 0x{self.code:08X} at 0x{index:04X}:{subindex}: "
                         f"{abort_text(self.code)}")
