"""SDO abort codes (CiA 301 table 22) and the exception that carries one."""

from __future__ import annotations

from enum import IntEnum


class AbortCode(IntEnum):
    """The SDO abort codes the drive's server uses or a master may meet."""

    TOGGLE_BIT_NOT_ALTERNATED = 0x05030000
    SDO_PROTOCOL_TIMED_OUT = 0x05040000
    COMMAND_SPECIFIER_INVALID = 0x05040001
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


class SdoAbort(Exception):
    """An SDO transfer was (or must be) aborted with `code`."""

    def __init__(self, code: int, index: int = 0, subindex: int = 0) -> None:
        self.code = int(code)
        self.index = index
        self.subindex = subindex
        try:
            reason = AbortCode(self.code).name.lower().replace("_", " ")
        except ValueError:
            reason = "unknown abort code"
        super().__init__(f"SDO abort 0x{self.code:08X} at 0x{index:04X}:{subindex}: {reason}")
