"""Names for the drive's object dictionary entries, as (index, subindex) keys of drive.eds."""

ERROR_REGISTER = (0x1001, 0)
COB_ID_SYNC = (0x1005, 0)
COMMUNICATION_CYCLE_PERIOD = (0x1006, 0)
DEVICE_NAME = (0x1008, 0)
COB_ID_EMCY = (0x1014, 0)
CONSUMER_HEARTBEAT_TIME = (0x1016, 1)
PRODUCER_HEARTBEAT_TIME = (0x1017, 0)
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
SOFTWARE_POSITION_LIMIT_MIN = (0x607D, 1)
SOFTWARE_POSITION_LIMIT_MAX = (0x607D, 2)
ENCODER_INCREMENTS = (0x608F, 1)
MOTOR_REVOLUTIONS = (0x608F, 2)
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
