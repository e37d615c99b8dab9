"""Names for CiA 301/402 object dictionary entries as (index, subindex) keys, and their types.

The master knows the standard objects' data types from CiA 301 and CiA 402 themselves
(`standard_type`), not from any one drive's EDS: it must work with drives it has no EDS of.
"""

from servohil.protocol.od import DataType

DEVICE_TYPE = (0x1000, 0)
ERROR_REGISTER = (0x1001, 0)
PRE_DEFINED_ERROR_FIELD = 0x1003
"""sub 0: number of errors recorded, subs 1..: the errors, newest first (CiA 301 7.5.2.5)."""
COB_ID_SYNC = (0x1005, 0)
SYNC_PRODUCER = 1 << 30
"""0x1005 bit 30: the device produces the SYNC (bits 0-29 change only while it is clear)."""
COMMUNICATION_CYCLE_PERIOD = (0x1006, 0)
DEVICE_NAME = (0x1008, 0)
COB_ID_EMCY = (0x1014, 0)
CONSUMER_HEARTBEAT_TIME = (0x1016, 1)
PRODUCER_HEARTBEAT_TIME = (0x1017, 0)
SYNC_COUNTER_OVERFLOW = (0x1019, 0)
"""Nonzero: the SYNC carries a counter byte (writable only while 0x1006 is 0)."""
IDENTITY = 0x1018
"""subs 1-4: vendor-ID, product code, revision number, serial number."""
RPDO1_COMMUNICATION = 0x1400
RPDO1_MAPPING = 0x1600
TPDO1_COMMUNICATION = 0x1800
TPDO1_MAPPING = 0x1A00
ABORT_CONNECTION_OPTION = (0x6007, 0)
ERROR_CODE = (0x603F, 0)
CONTROLWORD = (0x6040, 0)
STATUSWORD = (0x6041, 0)
QUICK_STOP_OPTION = (0x605A, 0)
MODES_OF_OPERATION = (0x6060, 0)
MODES_OF_OPERATION_DISPLAY = (0x6061, 0)
POSITION_ACTUAL = (0x6064, 0)
VELOCITY_ACTUAL = (0x606C, 0)
TARGET_TORQUE = (0x6071, 0)
MAX_TORQUE = (0x6072, 0)
RATED_TORQUE = (0x6076, 0)
TORQUE_ACTUAL = (0x6077, 0)
TORQUE_SLOPE = (0x6087, 0)
SOFTWARE_POSITION_LIMIT_MIN = (0x607D, 1)
SOFTWARE_POSITION_LIMIT_MAX = (0x607D, 2)
ENCODER_INCREMENTS = (0x608F, 1)
MOTOR_REVOLUTIONS = (0x608F, 2)
POLARITY = (0x607E, 0)
GEAR_MOTOR_REVOLUTIONS = (0x6091, 1)
GEAR_SHAFT_REVOLUTIONS = (0x6091, 2)
FEED = (0x6092, 1)
FEED_SHAFT_REVOLUTIONS = (0x6092, 2)
POSITION_FACTOR_NUMERATOR = (0x6093, 1)
POSITION_FACTOR_DIVISOR = (0x6093, 2)
INTERPOLATION_PERIOD_VALUE = (0x60C2, 1)
INTERPOLATION_PERIOD_INDEX = (0x60C2, 2)
"""0x60C2: the period is value × 10^index seconds (1 ms: 1, −3)."""
POSITIVE_TORQUE_LIMIT = (0x60E0, 0)
NEGATIVE_TORQUE_LIMIT = (0x60E1, 0)
SUPPORTED_DRIVE_MODES = (0x6502, 0)

MODE_CYCLIC_SYNCHRONOUS_TORQUE = 10
"""0x6060 value for cst; 0x6502 bit 9 says the drive supports it."""
CST_SUPPORTED_BIT = 1 << 9

HEARTBEAT_CONSUMER_NODE_SHIFT = 16
"""0x1016 sub-entries are node id << 16 | heartbeat time in ms."""


def consumer_heartbeat_entry(node_id: int, time_ms: int) -> int:
    """The 0x1016 value that watches `node_id`'s heartbeat with a `time_ms` timeout."""
    return (node_id & 0x7F) << HEARTBEAT_CONSUMER_NODE_SHIFT | (time_ms & 0xFFFF)


def split_consumer_heartbeat_entry(value: int) -> tuple[int, int]:
    """(node id, time in ms) of a 0x1016 value; time 0 or node 0 means unused."""
    return (value >> HEARTBEAT_CONSUMER_NODE_SHIFT) & 0x7F, value & 0xFFFF

COMMUNICATION_TIMEOUT_PERIODS = (0x2100, 0)
"""Manufacturer object: SYNC/RPDO watchdog in periods of 0x1006 (0 = off; default 20)."""


_U8, _U16, _U32 = DataType.UNSIGNED8, DataType.UNSIGNED16, DataType.UNSIGNED32
_I8, _I16, _I32 = DataType.INTEGER8, DataType.INTEGER16, DataType.INTEGER32
_VS = DataType.VISIBLE_STRING

_VARIABLES: dict[int, DataType] = {
    # CiA 301
    0x1000: _U32, 0x1001: _U8, 0x1002: _U32, 0x1005: _U32, 0x1006: _U32, 0x1007: _U32,
    0x1008: _VS, 0x1009: _VS, 0x100A: _VS, 0x100C: _U16, 0x100D: _U8, 0x1012: _U32,
    0x1014: _U32, 0x1015: _U16, 0x1017: _U16, 0x1019: _U8,
    # CiA 402
    0x6007: _I16, 0x603F: _U16, 0x6040: _U16, 0x6041: _U16, 0x605A: _I16, 0x605B: _I16,
    0x605C: _I16, 0x605D: _I16, 0x605E: _I16, 0x6060: _I8, 0x6061: _I8, 0x6062: _I32,
    0x6063: _I32, 0x6064: _I32, 0x6065: _U32, 0x6066: _U16, 0x6067: _U32, 0x6068: _U16,
    0x6069: _I32, 0x606B: _I32, 0x606C: _I32, 0x6071: _I16, 0x6072: _U16, 0x6073: _U16,
    0x6074: _I16, 0x6075: _U32, 0x6076: _U32, 0x6077: _I16, 0x6078: _I16, 0x6079: _U32,
    0x607A: _I32, 0x607C: _I32, 0x607E: _U8, 0x607F: _U32, 0x6080: _U32, 0x6081: _U32,
    0x6083: _U32, 0x6084: _U32, 0x6085: _U32, 0x6086: _I16, 0x6087: _U32, 0x6088: _I16,
    0x60B1: _I32, 0x60B2: _I16, 0x60E0: _U16, 0x60E1: _U16, 0x60F4: _I32, 0x60FF: _I32,
    0x6402: _U16, 0x6502: _U32,
}
"""Objects of one entry (sub-index 0)."""

_RECORDS: dict[int, dict[int, DataType]] = {
    0x1018: {1: _U32, 2: _U32, 3: _U32, 4: _U32},
    0x607B: {1: _I32, 2: _I32}, 0x607D: {1: _I32, 2: _I32},
    0x608F: {1: _U32, 2: _U32}, 0x6090: {1: _U32, 2: _U32}, 0x6091: {1: _U32, 2: _U32},
    0x6092: {1: _U32, 2: _U32}, 0x6093: {1: _U32, 2: _U32}, 0x6094: {1: _U32, 2: _U32},
    0x60C2: {1: _U8, 2: _I8},
}
"""Records and arrays of a fixed layout: sub-index -> type (sub-index 0 is UNSIGNED8)."""

_RPDO_COMMUNICATION = {1: _U32, 2: _U8, 3: _U16, 5: _U16}
_TPDO_COMMUNICATION = {1: _U32, 2: _U8, 3: _U16, 4: _U8, 5: _U16, 6: _U8}


def standard_type(index: int, subindex: int) -> DataType | None:
    """The CiA 301/402 data type of a standard entry, None for one these standards do not
    define (manufacturer objects 0x2000-0x5FFF, unknown sub-indices)."""
    if index in _VARIABLES:
        return _VARIABLES[index] if subindex == 0 else None
    if subindex == 0:  # highest sub-index supported / number of entries
        known = (index in _RECORDS or index in (0x1003, 0x1016)
                 or 0x1400 <= index <= 0x1BFF)
        return _U8 if known else None
    if index in _RECORDS:
        return _RECORDS[index].get(subindex)
    if index in (0x1003, 0x1016) or 0x1600 <= index <= 0x17FF or 0x1A00 <= index <= 0x1BFF:
        return _U32  # error entries, consumer heartbeat entries, mapping entries
    if 0x1400 <= index <= 0x15FF:
        return _RPDO_COMMUNICATION.get(subindex)
    if 0x1800 <= index <= 0x19FF:
        return _TPDO_COMMUNICATION.get(subindex)
    return None


_NAMES: dict[int, str] = {
    0x1000: "device type", 0x1001: "error register", 0x1003: "pre-defined error field",
    0x1005: "COB-ID SYNC", 0x1006: "communication cycle period", 0x1008: "device name",
    0x1014: "COB-ID EMCY", 0x1016: "consumer heartbeat time", 0x1017: "producer heartbeat time",
    0x1019: "synchronous counter overflow value",
    0x1018: "identity", 0x6007: "abort connection option code", 0x603F: "error code",
    0x6040: "controlword", 0x6041: "statusword", 0x605A: "quick stop option code",
    0x6060: "modes of operation", 0x6061: "modes of operation display",
    0x6064: "position actual value", 0x6071: "target torque", 0x6072: "max torque",
    0x6076: "motor rated torque", 0x6077: "torque actual value",
    0x607D: "software position limit", 0x607E: "polarity", 0x6087: "torque slope",
    0x608F: "position encoder resolution", 0x6091: "gear ratio", 0x6092: "feed constant",
    0x6093: "position factor", 0x60C2: "interpolation time period",
    0x60E0: "positive torque limit", 0x60E1: "negative torque limit",
    0x6502: "supported drive modes",
}


def object_name(index: int) -> str:
    """A short name of a standard object ("TPDO2 mapping", "max torque"), else ""."""
    for base, kind in ((0x1400, "RPDO{} communication"), (0x1600, "RPDO{} mapping"),
                       (0x1800, "TPDO{} communication"), (0x1A00, "TPDO{} mapping")):
        if base <= index < base + 0x200:
            return kind.format(index - base + 1)
    return _NAMES.get(index, "")


def describe(index: int, subindex: int) -> str:
    """``0x1600:1 (RPDO1 mapping)``: an entry as a message names it."""
    name = object_name(index)
    return f"0x{index:04X}:{subindex}" + (f" ({name})" if name else "")
