"""PDO codecs driven by the mapping in the object dictionary, and the CiA 301 rules for
changing a PDO's parameters.

A `PdoLayout` is read from the current values of a PDO's communication and mapping
parameters, so when a master remaps over SDO, the next layout read follows.
`pdo_write_refusal` holds the rules an SDO server applies before it stores a PDO
parameter; where CiA 301 leaves the abort code open, it answers as CANopenNode (v4)
does, the most widely deployed open stack:

- mapping (0x1600.., 0x1A00..): only while the PDO is invalid (COB-ID bit 31 set), the
  entries only while the count (sub 0) is 0, else 0x06010000 (unsupported access); an
  entry naming no object 0x06020000 (no sub-index 0x06090011), one that cannot be
  mapped (not PDO-mappable, wrong access for the direction, a length other than the
  object's) 0x06040041, a count whose entries exceed 64 bits or the sub-indices
  present 0x06040042.  Never while NMT operational: 0x08000022 (this drive supports
  remapping in pre-operational only, as CiA 301 allows).
- communication (0x1400.., 0x1800..): sub 1 (COB-ID) with bits 11-29 set, a new CAN-ID
  while the PDO is valid, a restricted CAN-ID or a mapping count of 0 on enabling;
  sub 2 (transmission type) other than 0-240, 254, 255 (this drive does no RTR: 252,
  253); sub 3 (inhibit time) and sub 6 (SYNC start value) while valid, sub 6 above 240:
  all 0x06090030 (invalid value).
"""

from __future__ import annotations

import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from dataclasses import fields as dataclass_fields
from enum import Enum
from typing import Any

import can

from servohil.protocol.emcy import EmcyCode
from servohil.protocol.frames import FrameError, frame_payload, message
from servohil.protocol.od import (
    DataType,
    Key,
    ObjectDictionary,
    OdValues,
    decode_value,
    encode_value,
)
from servohil.protocol.sdo_abort import AbortCode

COB_ID_NOT_VALID = 1 << 31
COB_ID_NO_RTR = 1 << 30
COB_ID_EXTENDED = 1 << 29
MAX_PDO_BITS = 64
MAX_MAPPED_OBJECTS = 0x40

# Transmission types (CiA 301, sub 2 of the communication parameter).
SYNCHRONOUS_ACYCLIC = 0
"""TPDO: sent at the SYNC after an event (here: the data changed); RPDO: acts at the next SYNC."""
MAX_SYNCHRONOUS_TRANSMISSION_TYPE = 240
"""1..240: TPDO every n-th SYNC; RPDO: acts at the next SYNC."""
RTR_SYNCHRONOUS, RTR_EVENT_DRIVEN = 252, 253
EVENT_DRIVEN_MANUFACTURER, EVENT_DRIVEN_PROFILE = 254, 255
"""254/255: TPDO on change of its data (inhibit time, event timer); RPDO acts on arrival."""


def is_event_driven(transmission_type: int) -> bool:
    return transmission_type >= EVENT_DRIVEN_MANUFACTURER


def is_restricted_can_id(can_id: int) -> bool:
    """CiA 301's restricted CAN-IDs (NMT, SYNC/EMCY, TIME, SDO, heartbeat, LSS...), which
    no PDO may use."""
    return (can_id <= 0x7F or 0x101 <= can_id <= 0x180 or 0x581 <= can_id <= 0x5FF
            or 0x601 <= can_id <= 0x67F or 0x6E0 <= can_id <= 0x6FF or can_id >= 0x701)


class Direction(Enum):
    RECEIVE = "RPDO"  # master -> drive: mapped objects must be writable
    TRANSMIT = "TPDO"  # drive -> master: mapped objects must be readable


_BASES = {Direction.RECEIVE: 0x1400, Direction.TRANSMIT: 0x1800}
MAX_PDOS = 0x200
"""Per direction: 0x1400-0x15FF and 0x1800-0x19FF."""


@dataclass(frozen=True)
class PdoChannel:
    """Where one PDO's parameters live: communication record and mapping record."""

    communication_index: int
    mapping_index: int
    direction: Direction

    @property
    def number(self) -> int:
        """1 for RPDO1/TPDO1."""
        return self.communication_index - _BASES[self.direction] + 1

    @property
    def name(self) -> str:
        return f"{self.direction.value}{self.number}"

    @classmethod
    def of(cls, direction: Direction, number: int) -> PdoChannel:
        """RPDO or TPDO `number` (1..512)."""
        if not 1 <= number <= MAX_PDOS:
            raise ValueError(f"PDO number {number} is not 1..{MAX_PDOS}")
        comm = _BASES[direction] + number - 1
        return cls(comm, comm + 0x200, direction)


RPDO1 = PdoChannel(0x1400, 0x1600, Direction.RECEIVE)
TPDO1 = PdoChannel(0x1800, 0x1A00, Direction.TRANSMIT)


def channel_of(index: int) -> PdoChannel | None:
    """The PDO whose communication or mapping parameter `index` is, else None."""
    for direction, base in _BASES.items():
        offset = index - base
        if 0 <= offset < 0x400:
            return PdoChannel.of(direction, offset % MAX_PDOS + 1)
    return None


def channels(od: ObjectDictionary) -> list[PdoChannel]:
    """The PDOs a dictionary defines (communication sub 1 and mapping sub 0 both present),
    RPDOs first, each in number order."""
    out = []
    for direction in Direction:
        for number in range(1, MAX_PDOS + 1):
            channel = PdoChannel.of(direction, number)
            if (channel.communication_index, 1) in od and (channel.mapping_index, 0) in od:
                out.append(channel)
    return out


@dataclass(frozen=True)
class MappedObject:
    """One mapping entry: index << 16 | subindex << 8 | bit length."""

    index: int
    subindex: int
    bits: int

    @classmethod
    def from_u32(cls, raw: int) -> MappedObject:
        return cls((raw >> 16) & 0xFFFF, (raw >> 8) & 0xFF, raw & 0xFF)

    def to_u32(self) -> int:
        return self.index << 16 | self.subindex << 8 | self.bits

    @property
    def key(self) -> Key:
        return self.index, self.subindex

    @property
    def is_dummy(self) -> bool:
        """A data type index (CiA 301 dummy mapping): bits in the frame that carry nothing."""
        return 0x0001 <= self.index <= 0x001F and self.subindex == 0


class PdoLengthError(FrameError):
    """A PDO whose length differs from its mapping; `emcy_code` is what the drive reports."""

    def __init__(self, reason: str, emcy_code: EmcyCode) -> None:
        super().__init__(reason)
        self.emcy_code = emcy_code


_STRUCT_CODES = {  # struct's own range checks are the types' bounds (BOOLEAN's are not)
    DataType.INTEGER8: "b", DataType.UNSIGNED8: "B", DataType.INTEGER16: "h",
    DataType.UNSIGNED16: "H", DataType.INTEGER32: "i", DataType.UNSIGNED32: "I",
    DataType.INTEGER64: "q", DataType.UNSIGNED64: "Q", DataType.REAL32: "f",
    DataType.REAL64: "d",
}


@dataclass(frozen=True)
class PdoLayout:
    """The current frame layout of one PDO: COB-ID, validity and mapped objects in order
    (dummy entries occupy their bytes and carry no value)."""

    channel: PdoChannel
    cob_id: int
    valid: bool
    objects: tuple[MappedObject, ...]
    data_types: tuple[DataType, ...]

    @classmethod
    def from_values(cls, values: OdValues, channel: PdoChannel) -> PdoLayout:
        """Read the layout from the current parameter values (ValueError if inconsistent)."""
        raw_cob = values.get_int(channel.communication_index, 1)
        count = values.get_int(channel.mapping_index, 0)
        objects = []
        for sub in range(1, count + 1):
            if (channel.mapping_index, sub) not in values:
                raise ValueError(f"{channel.name} maps {count} objects, 0x"
                                 f"{channel.mapping_index:04X} has no sub-index {sub}")
            objects.append(MappedObject.from_u32(values.get_int(channel.mapping_index, sub)))
        data_types = []
        for obj in objects:
            problem = mapping_problem(values.od, channel, obj)
            if problem is not None:
                raise ValueError(f"{channel.name} mapping 0x{obj.to_u32():08X}: {problem[1]}")
            data_types.append(DataType(obj.index) if obj.is_dummy else values.od[obj.key].data_type)
        bits = sum(obj.bits for obj in objects)
        if bits > MAX_PDO_BITS:
            raise ValueError(f"{channel.name} maps {bits} bits, a CAN frame holds 64")
        return cls(channel=channel, cob_id=raw_cob & 0x7FF, valid=not raw_cob & COB_ID_NOT_VALID,
                   objects=tuple(objects), data_types=tuple(data_types))

    def __post_init__(self) -> None:
        codes: list[str | None] = []
        for obj, data_type in zip(self.objects, self.data_types, strict=True):
            codes.append(f"{obj.bits // 8}x" if obj.is_dummy else _STRUCT_CODES.get(data_type))
        fast = None if None in codes else struct.Struct("<" + "".join(codes))  # type: ignore[arg-type]
        if fast is not None and fast.size > 8:
            fast = None  # no CAN frame carries it: the checked way says so
        object.__setattr__(self, "_struct", fast)
        object.__setattr__(self, "_keys", tuple(o.key for o in self.objects if not o.is_dummy))

    def __getstate__(self) -> dict[str, Any]:  # the compiled struct does not pickle: it is rebuilt
        return {f.name: getattr(self, f.name) for f in dataclass_fields(self)}

    def __setstate__(self, state: dict[str, Any]) -> None:
        for name, value in state.items():
            object.__setattr__(self, name, value)
        self.__post_init__()

    @property
    def length(self) -> int:
        """Frame length in bytes."""
        return sum(obj.bits for obj in self.objects) // 8

    def span(self, key: Key) -> slice | None:
        """The bytes of the frame that carry ``key`` (None: not mapped)."""
        start = 0
        for o in self.objects:
            if o.key == key and not o.is_dummy:
                return slice(start, start + o.bits // 8)
            start += o.bits // 8
        return None

    @property
    def keys(self) -> tuple[Key, ...]:
        """The mapped objects' keys in frame order (dummies left out)."""
        return self._keys  # type: ignore[attr-defined,no-any-return]

    def encode(self, fields: Mapping[Key, int | float]) -> can.Message:
        """The PDO frame carrying `fields` (one value per mapped key; ValueError if missing).

        The 1 kHz paths take one compiled `struct` call; anything it refuses (a missing key,
        a value out of its type's range, a float for an integer) goes the checked way,
        which names it.
        """
        try:
            values = [fields[k] for k in self.keys]
        except KeyError:
            return self._encode_checked(fields)
        return self.encode_values(values)

    def encode_values(self, values: Sequence[int | float]) -> can.Message:
        """`encode` of the values in mapping order."""
        fast = self._struct  # type: ignore[attr-defined]
        if fast is not None:
            try:
                return message(self.cob_id, fast.pack(*values))
            except struct.error:
                pass
        return self._encode_checked(dict(zip(self.keys, values, strict=True)))

    def _encode_checked(self, fields: Mapping[Key, int | float]) -> can.Message:
        data = bytearray()
        for obj, data_type in zip(self.objects, self.data_types, strict=True):
            if obj.is_dummy:
                data += bytes(obj.bits // 8)
                continue
            if obj.key not in fields:
                raise ValueError(f"{self.channel.name}: no value for 0x{obj.index:04X}")
            value = fields[obj.key]
            if data_type.is_integer and isinstance(value, float):
                raise ValueError(f"{self.channel.name}: {value} is no integer for {obj.key}")
            try:
                data += encode_value(data_type, value)
            except ValueError as exc:
                raise ValueError(f"{self.channel.name}: {exc} ({obj.key})") from None
        return message(self.cob_id, bytes(data))

    def decode(self, msg: object) -> dict[Key, int | float]:
        """The mapped values in a PDO frame, else FrameError (PdoLengthError for length).

        A well-formed frame of this PDO is one `struct` call; any other goes the checked
        way, which raises the error that names what is wrong."""
        fast = self._struct  # type: ignore[attr-defined]
        if (fast is not None and type(msg) is can.Message and self.valid
                and type(msg.arbitration_id) is int and msg.arbitration_id == self.cob_id
                and type(msg.data) is bytearray and msg.dlc == len(msg.data) == fast.size
                and not (msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame)):
            return dict(zip(self.keys, fast.unpack(msg.data), strict=True))
        return self._decode_checked(msg)

    def _decode_checked(self, msg: object) -> dict[Key, int | float]:
        cob_id, data = frame_payload(msg)
        if cob_id != self.cob_id:
            raise FrameError(
                f"COB-ID 0x{cob_id:03X} is not {self.channel.name} 0x{self.cob_id:03X}"
            )
        if not self.valid:
            raise FrameError(f"{self.channel.name} 0x{cob_id:03X} is not valid (COB-ID bit 31)")
        if len(data) < self.length:
            raise PdoLengthError(
                f"{self.channel.name}: {len(data)} bytes, mapping needs {self.length}",
                EmcyCode.PDO_LENGTH_ERROR,
            )
        if len(data) > self.length:
            raise PdoLengthError(
                f"{self.channel.name}: {len(data)} bytes, mapping has {self.length}",
                EmcyCode.PDO_LENGTH_EXCEEDED,
            )
        out: dict[Key, int | float] = {}
        offset = 0
        for obj, data_type in zip(self.objects, self.data_types, strict=True):
            size = obj.bits // 8
            chunk = bytes(data[offset : offset + size])
            offset += size
            if not obj.is_dummy:
                value = decode_value(data_type, chunk)
                assert isinstance(value, int | float)
                out[obj.key] = value
        return out


def mapping_problem(
    od: ObjectDictionary, channel: PdoChannel, obj: MappedObject
) -> tuple[AbortCode, str] | None:
    """Why `obj` cannot be mapped into `channel` (abort code, reason), or None if it can."""
    if obj.is_dummy:
        try:
            size = DataType(obj.index).size
        except ValueError:
            size = None
        dummy = f"dummy 0x{obj.index:04X}"
        if obj.index not in od.dummies or size is None:
            return AbortCode.OBJECT_CANNOT_BE_MAPPED, f"{dummy} is not supported"
        if obj.bits != 8 * size:
            return AbortCode.OBJECT_CANNOT_BE_MAPPED, f"{obj.bits} bits is no {dummy}"
        return None
    if not od.has_index(obj.index):
        return AbortCode.OBJECT_DOES_NOT_EXIST, f"object 0x{obj.index:04X} does not exist"
    if obj.key not in od:
        return (AbortCode.SUBINDEX_DOES_NOT_EXIST,
                f"0x{obj.index:04X} has no sub-index {obj.subindex}")
    entry = od[obj.key]
    if not entry.pdo_mappable:
        return AbortCode.OBJECT_CANNOT_BE_MAPPED, f"{entry.name} is not PDO-mappable"
    needs = (
        entry.access.writable if channel.direction is Direction.RECEIVE else entry.access.readable
    )
    if not needs:
        return AbortCode.OBJECT_CANNOT_BE_MAPPED, f"{entry.name} has the wrong access"
    if entry.data_type.size is None or obj.bits != 8 * entry.data_type.size:
        return AbortCode.OBJECT_CANNOT_BE_MAPPED, f"{obj.bits} bits does not match {entry.name}"
    return None


def pdo_write_refusal(
    values: OdValues, index: int, subindex: int, value: int, *, operational: bool
) -> AbortCode | None:
    """The abort code for storing `value` in a PDO parameter now (see the module's rules),
    or None when it may be stored.  Indices that are no PDO parameter pass."""
    channel = channel_of(index)
    if channel is None or (channel.communication_index, 1) not in values:
        return None
    raw_cob = values.get_int(channel.communication_index, 1)
    pdo_valid = not raw_cob & COB_ID_NOT_VALID
    if index == channel.communication_index:
        return _communication_refusal(values, channel, subindex, value, raw_cob)
    if operational:
        return AbortCode.CANNOT_STORE_DEVICE_STATE
    if pdo_valid or (subindex != 0 and values.get_int(channel.mapping_index, 0) != 0):
        return AbortCode.UNSUPPORTED_ACCESS
    if values.od.info.granularity == 0:
        return AbortCode.UNSUPPORTED_ACCESS  # the EDS says: mapping cannot be changed
    if subindex != 0:
        return None if value == 0 else _entry_refusal(values.od, channel, value)
    if value > MAX_MAPPED_OBJECTS:
        return AbortCode.MAPPING_LENGTH_EXCEEDED
    subs = range(1, value + 1)
    if any((channel.mapping_index, sub) not in values for sub in subs):
        return AbortCode.MAPPING_LENGTH_EXCEEDED
    bits = 0
    for sub in subs:
        raw = values.get_int(channel.mapping_index, sub)
        refusal = _entry_refusal(values.od, channel, raw)
        if refusal is not None:
            return refusal
        bits += raw & 0xFF
    return AbortCode.MAPPING_LENGTH_EXCEEDED if bits > MAX_PDO_BITS else None


def _entry_refusal(od: ObjectDictionary, channel: PdoChannel, raw: int) -> AbortCode | None:
    problem = mapping_problem(od, channel, MappedObject.from_u32(raw))
    return None if problem is None else problem[0]


def _communication_refusal(values: OdValues, channel: PdoChannel, subindex: int, value: int,
                           raw_cob: int) -> AbortCode | None:
    pdo_valid = not raw_cob & COB_ID_NOT_VALID
    invalid = AbortCode.VALUE_RANGE_EXCEEDED
    if subindex == 1:
        can_id = value & 0x7FF
        enabling = not value & COB_ID_NOT_VALID
        if value & 0x3FFFF800:
            return invalid  # 29-bit identifiers (bit 29) are not supported either
        if enabling and pdo_valid and can_id != raw_cob & 0x7FF:
            return invalid
        if enabling and (is_restricted_can_id(can_id)
                         or values.get_int(channel.mapping_index, 0) == 0):
            return invalid
    elif subindex == 2:
        if MAX_SYNCHRONOUS_TRANSMISSION_TYPE < value < EVENT_DRIVEN_MANUFACTURER:
            return invalid  # reserved, or RTR-only: this drive does no RTR
    elif subindex == 3 and channel.direction is Direction.TRANSMIT:
        if pdo_valid:
            return invalid
    elif subindex == 6 and (pdo_valid or value > MAX_SYNCHRONOUS_TRANSMISSION_TYPE):
        return invalid
    return None


@dataclass(frozen=True)
class PdoTiming:
    """When a PDO goes or acts: its communication parameter's subs 2, 3, 5, 6 (those the
    dictionary lacks read as 0)."""

    transmission_type: int
    inhibit_s: float
    """TPDO: the shortest time between two transmissions (sub 3, in 100 µs)."""
    event_timer_s: float
    """TPDO: an event-driven PDO is sent at least this often (sub 5, in ms; 0 = off)."""
    sync_start: int
    """TPDO: the SYNC counter value of the first transmission (sub 6; 0 = any)."""

    @classmethod
    def from_values(cls, values: OdValues, channel: PdoChannel) -> PdoTiming:
        def sub(n: int) -> int:
            key = (channel.communication_index, n)
            return values.get_int(*key) if key in values else 0

        return cls(transmission_type=sub(2), inhibit_s=sub(3) * 1e-4,
                   event_timer_s=sub(5) * 1e-3, sync_start=sub(6))

    @property
    def event_driven(self) -> bool:
        return is_event_driven(self.transmission_type)
