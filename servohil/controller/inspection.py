"""What the CiA 402 master learns about a drive before it writes anything: SDO reads only.

`inspect` reads identity (0x1000 must be CiA 402, 0x6502 must offer cyclic synchronous
torque and 0x6071 must exist), state and faults (0x6041, 0x603F, 0x1001, 0x1003), units
(0x608F, 0x6091, 0x6092, 0x6093, 0x607E, 0x6076), the PDO configuration and the optional
objects the configuration would write.  Optional objects are read where present and never
required; the data types are CiA 301/402's own (`objects.standard_type`), not any one
EDS's.  `check` refuses, with one line, a drive the master must not take over as it is.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from servohil.controller.busio import MASTER_NODE_ID, MasterPort, SdoError
from servohil.errors import ServohilError
from servohil.protocol import cia402, scaling
from servohil.protocol import objects as obj
from servohil.protocol.emcy import error_text
from servohil.protocol.od import DataType, Value
from servohil.protocol.pdo import (
    COB_ID_NOT_VALID,
    RPDO1,
    TPDO1,
    MappedObject,
    PdoChannel,
    PdoLayout,
)
from servohil.protocol.sdo_abort import AbortCode, abort_text

CIA402_PROFILE = 0x0192  # device type low word: device profile 402
RPDO_ENTRIES = (obj.CONTROLWORD, obj.TARGET_TORQUE)
TPDO_ENTRIES = (obj.STATUSWORD, obj.POSITION_ACTUAL, obj.TORQUE_ACTUAL)
"""What the cyclic loop exchanges with a drive (0x6077 only where the drive can map it)."""
MAX_TPDOS_PROBED = 512
ERROR_HISTORY_READ = 16  # at most this many 0x1003 entries are read
UNAVAILABLE = frozenset({AbortCode.OBJECT_DOES_NOT_EXIST, AbortCode.SUBINDEX_DOES_NOT_EXIST,
                         AbortCode.RESOURCE_NOT_AVAILABLE, AbortCode.NO_DATA_AVAILABLE,
                         AbortCode.READ_OF_WRITE_ONLY, AbortCode.UNSUPPORTED_ACCESS})
"""Aborts after which an optional entry counts as not there (noted, never fatal)."""
TPDO_TIMERS = {3: "inhibit time", 5: "event timer"}
"""The TPDO communication sub-indices that would send or hold back a TPDO between SYNCs."""


@dataclass
class Drive:
    """What the master learned about one drive before enabling it, and its plan."""

    node_id: int
    axis: str
    device_type: int = 0
    supported_modes: int = 0
    identity: tuple[int | None, ...] = (None, None, None, None)
    name: str = ""
    counts_per_rev: float = 0
    rated_mnm: int = 0
    max_permille: int | None = 0
    polarity: int = 1
    """The axis' sign (model file); the drive's own 0x607E is set to 0."""
    tpdo: PdoLayout | None = None
    rpdo: PdoLayout | None = None
    state: str = ""  # CiA 402 state read back
    statusword: int = 0
    error_code: int | None = None  # 0x603F
    error_register: int | None = None  # 0x1001
    error_history: list[int] | None = None  # 0x1003, newest first; None: no such object
    quick_stop_option: int | None = None  # 0x605A
    heartbeat_sub: int | None = None  # the 0x1016 entry that watches the master
    units: dict = field(default_factory=dict)  # "0x608F" etc. -> (a, b) found; "0x607E" -> int
    found: dict = field(default_factory=dict)  # (index, sub) -> value or None (absent)
    notes: dict = field(default_factory=dict)  # (index, sub) -> why an optional read failed
    tpdos: dict = field(default_factory=dict)  # TPDO communication index -> found COB-ID
    steps: list = field(default_factory=list)  # configuration.Step, in order
    armed: bool = False  # a watchdog write was attempted: the drive gets the stop

    @property
    def scale(self) -> scaling.AxisScale:
        return scaling.AxisScale(float(self.counts_per_rev), scaling.rated_torque_nm(
            self.rated_mnm), self.polarity)

    @property
    def torque_quantum(self) -> float:
        """One per-mille step of 0x6076 in N m."""
        return scaling.quantum_nm(scaling.rated_torque_nm(self.rated_mnm))

    @property
    def faulted(self) -> bool:
        return self.state in (cia402.State.FAULT.value, cia402.State.FAULT_REACTION_ACTIVE.value)

    def faults(self) -> str:
        """0x603F, 0x1001 and 0x1003 as one clause."""
        parts = []
        if self.error_code is not None:
            parts.append(f"error code 0x603F = {error_text(self.error_code)}")
        if self.error_register is not None:
            parts.append(f"error register 0x1001 = 0x{self.error_register:02X}")
        if self.error_history is not None:
            history = ", ".join(f"0x{e:08X}" for e in self.error_history) or "empty"
            parts.append(f"error history 0x1003: {history}")
        return "; ".join(parts) or "no error objects"

    def as_dict(self) -> dict:
        cpr = self.counts_per_rev
        return {"node_id": self.node_id, "axis": self.axis,
                "device_type": f"0x{self.device_type:08X}",
                "supported_modes": f"0x{self.supported_modes:08X}",
                "identity": [None if v is None else f"0x{v:08X}" for v in self.identity],
                "name": self.name,
                "counts_per_rev": int(cpr) if float(cpr).is_integer() else float(cpr),
                "rated_torque_mNm": self.rated_mnm, "max_torque_permille": self.max_permille,
                "polarity": self.polarity, "cia402": self.state,
                "statusword": f"0x{self.statusword:04X}",
                "error_code": None if self.error_code is None else f"0x{self.error_code:04X}",
                "error_register": (None if self.error_register is None
                                   else f"0x{self.error_register:02X}"),
                "error_history": (None if self.error_history is None
                                  else [f"0x{e:08X}" for e in self.error_history]),
                "quick_stop_option": self.quick_stop_option,
                "units": self.units}



def read_entry(port: MasterPort, d: Drive, key: tuple[int, int]) -> int:
    t = obj.standard_type(*key)
    assert t is not None
    value = port.read(d.node_id, *key, t)
    d.found[key] = value
    assert isinstance(value, int)
    return value


def _optional(port: MasterPort, d: Drive, key: tuple[int, int],
              data_type: DataType | None = None) -> Value | None:
    """The entry, or None where the drive does not have it (the abort is noted)."""
    t = data_type or obj.standard_type(*key)
    assert t is not None
    try:
        value = port.read(d.node_id, *key, t)
    except SdoError as exc:
        if exc.code not in UNAVAILABLE:
            raise
        d.found[key] = None
        d.notes[key] = f"0x{exc.code:08X} {abort_text(exc.code)}"
        return None
    d.found[key] = value
    return value


def _optional_int(port: MasterPort, d: Drive, key: tuple[int, int]) -> int | None:
    value = _optional(port, d, key)
    assert value is None or isinstance(value, int)
    return value


def refusal(d: Drive, reason: str) -> ServohilError:
    return ServohilError(f"node {d.node_id} ({d.axis}): {reason}")


def inspect(port: MasterPort, node: int, axis: str, polarity: int = 1) -> Drive:
    """Everything the plan needs, by SDO reads only; refuses a drive that cannot run CST."""
    d = Drive(node_id=node, axis=axis, polarity=polarity)
    d.device_type = read_entry(port, d, obj.DEVICE_TYPE)
    if d.device_type & 0xFFFF != CIA402_PROFILE:
        raise refusal(d, f"device type 0x1000 = 0x{d.device_type:08X} is not a CiA 402 "
                         "drive (low word 0x0192)")
    d.supported_modes = read_entry(port, d, obj.SUPPORTED_DRIVE_MODES)
    if not d.supported_modes & obj.CST_SUPPORTED_BIT:
        raise refusal(d, f"supported drive modes 0x6502 = 0x{d.supported_modes:08X}: no cyclic "
                         "synchronous torque (bit 9)")
    if _optional(port, d, obj.TARGET_TORQUE) is None:
        raise refusal(d, f"no target torque 0x6071 ({d.notes[obj.TARGET_TORQUE]}): cannot run "
                         "cyclic synchronous torque")
    count = _optional_int(port, d, (obj.IDENTITY, 0))
    d.identity = tuple(_optional_int(port, d, (obj.IDENTITY, s))
                       if count is not None and s <= count else None for s in range(1, 5))
    name = _optional(port, d, obj.DEVICE_NAME)
    d.name = name if isinstance(name, str) else ""
    _read_state(port, d)
    _read_units(port, d)
    _read_pdos(port, d)
    for key in (obj.MODES_OF_OPERATION, obj.MODES_OF_OPERATION_DISPLAY):
        read_entry(port, d, key)
    for key in ((0x60C2, 1), (0x60C2, 2), obj.ABORT_CONNECTION_OPTION, obj.POLARITY,
                obj.POSITIVE_TORQUE_LIMIT, obj.NEGATIVE_TORQUE_LIMIT,
                obj.SOFTWARE_POSITION_LIMIT_MIN, obj.SOFTWARE_POSITION_LIMIT_MAX,
                obj.COMMUNICATION_CYCLE_PERIOD, obj.PRODUCER_HEARTBEAT_TIME,
                obj.COB_ID_SYNC, obj.SYNC_COUNTER_OVERFLOW):
        if key not in d.found:
            _optional(port, d, key)
    d.quick_stop_option = _optional_int(port, d, obj.QUICK_STOP_OPTION)
    d.heartbeat_sub = _heartbeat_entry(port, d)
    return d


def _read_state(port: MasterPort, d: Drive) -> None:
    d.statusword = read_entry(port, d, obj.STATUSWORD)
    d.state = cia402.state_from_statusword(d.statusword).value
    d.error_code = _optional_int(port, d, obj.ERROR_CODE)
    d.error_register = _optional_int(port, d, obj.ERROR_REGISTER)
    count = _optional_int(port, d, (obj.PRE_DEFINED_ERROR_FIELD, 0))
    if count is not None:
        d.error_history = []
        for sub in range(1, min(count, ERROR_HISTORY_READ) + 1):
            entry = _optional_int(port, d, (obj.PRE_DEFINED_ERROR_FIELD, sub))
            if entry is not None:
                d.error_history.append(entry)


def _read_units(port: MasterPort, d: Drive) -> None:
    """0x6076 and the units of 0x6064 per motor revolution; refuses what cannot be known."""
    d.rated_mnm = read_entry(port, d, obj.RATED_TORQUE)
    if d.rated_mnm <= 0:
        raise refusal(d, f"motor rated torque 0x6076 = {d.rated_mnm} mN m")
    d.max_permille = _optional_int(port, d, obj.MAX_TORQUE)

    def pair(a: tuple[int, int], b: tuple[int, int]) -> tuple[int, int] | None:
        first = _optional_int(port, d, a)
        if first is None:
            return None
        second = _optional_int(port, d, b)
        return None if second is None else (first, second)

    encoder = pair(obj.ENCODER_INCREMENTS, obj.MOTOR_REVOLUTIONS)
    gear = pair(obj.GEAR_MOTOR_REVOLUTIONS, obj.GEAR_SHAFT_REVOLUTIONS)
    feed = pair(obj.FEED, obj.FEED_SHAFT_REVOLUTIONS)
    factor = pair(obj.POSITION_FACTOR_NUMERATOR, obj.POSITION_FACTOR_DIVISOR)
    polarity = _optional_int(port, d, obj.POLARITY)
    d.units = {k: v for k, v in (("0x608F", encoder), ("0x6091", gear), ("0x6092", feed),
                                 ("0x6093", factor), ("0x607E", polarity)) if v is not None}
    try:
        cpr = scaling.counts_per_revolution(encoder, gear, feed, factor)
    except ValueError as exc:
        raise refusal(d, f"position units: {exc}") from None
    d.counts_per_rev = int(cpr) if cpr.denominator == 1 else float(cpr)


def _entries(port: MasterPort, d: Drive, mapping_index: int, want: int) -> list[int | None]:
    """Mapping sub 0 and subs 1..max(count, want), None where a sub does not exist."""
    count = read_entry(port, d, (mapping_index, 0))
    subs = [_optional_int(port, d, (mapping_index, s)) for s in range(1, max(count, want) + 1)]
    return [count, *subs]


def _read_pdos(port: MasterPort, d: Drive) -> None:
    """RPDO1, TPDO1 (communication and mapping) and which other TPDOs are valid."""
    for channel, want in ((RPDO1, len(RPDO_ENTRIES)), (TPDO1, len(TPDO_ENTRIES))):
        read_entry(port, d, (channel.communication_index, 1))
        _optional(port, d, (channel.communication_index, 2))
        if channel is TPDO1:  # inhibit time, event timer: a synchronous TPDO needs neither
            for sub in TPDO_TIMERS:
                _optional(port, d, (channel.communication_index, sub))
        _entries(port, d, channel.mapping_index, want)
    d.rpdo = found_layout(d, RPDO1)
    d.tpdo = found_layout(d, TPDO1)
    for n in range(1, MAX_TPDOS_PROBED):  # CiA 402's TPDO2-4, then on up to the first gap
        index = TPDO1.communication_index + n
        cob = _optional_int(port, d, (index, 1))
        if cob is not None:
            d.tpdos[index] = cob
        elif n >= 3:
            break


def found_layout(d: Drive, channel: PdoChannel) -> PdoLayout | None:
    """The PDO as found, where its objects have standard types (else None)."""
    cob = d.found[(channel.communication_index, 1)]
    count = d.found[(channel.mapping_index, 0)]
    raw = [d.found.get((channel.mapping_index, s)) for s in range(1, count + 1)]
    words = [w for w in raw if w is not None]
    if len(words) != len(raw):
        return None
    objects = tuple(MappedObject.from_u32(w) for w in words)
    types = tuple(obj.standard_type(o.index, o.subindex) for o in objects)
    if None in types or any(t.size is None or 8 * t.size != o.bits  # type: ignore[union-attr]
                            for o, t in zip(objects, types, strict=True)):
        return None
    return PdoLayout(channel, cob & 0x7FF, not cob & COB_ID_NOT_VALID, objects,
                     types)  # type: ignore[arg-type]


def _heartbeat_entry(port: MasterPort, d: Drive) -> int | None:
    """The 0x1016 sub-index to watch the master with: one already watching it, else the
    first unused one; None when the drive has no 0x1016 or no free entry."""
    count = _optional_int(port, d, (0x1016, 0))
    if count is None:
        return None
    free = None
    for sub in range(1, count + 1):
        entry = _optional_int(port, d, (0x1016, sub))
        if entry is None:
            continue
        producer, ms = obj.split_consumer_heartbeat_entry(entry)
        if producer == MASTER_NODE_ID:
            return sub
        if free is None and (producer == 0 or ms == 0):
            free = sub
    return free


def check(d: Drive, reset_faults: bool) -> None:
    """Refuse, with one line, a drive the master must not take over as it is."""
    state = cia402.state_from_statusword(d.statusword)
    if d.faulted and not reset_faults:
        raise refusal(d, f"in {d.state} (statusword 0x{d.statusword:04X}; {d.faults()}); "
                         "not reset without --reset-faults")
    if state in (cia402.State.OPERATION_ENABLED, cia402.State.QUICK_STOP_ACTIVE):
        raise refusal(d, f"already in {d.state} (statusword 0x{d.statusword:04X}): another "
                         "master may be driving it; disable it first")
    if d.heartbeat_sub is None:
        what = ("no consumer heartbeat time 0x1016" if d.found.get((0x1016, 0)) is None
                else "no free entry in consumer heartbeat time 0x1016")
        raise refusal(d, f"{what}: the drive could not notice a lost master")
