"""PDO codecs driven by the mapping in the object dictionary, and CiA 301 mapping rules.

A `PdoLayout` is read from the current values of a PDO's communication and mapping
parameters, so when a master remaps over SDO, the next layout read follows. `check_pdo_write`
holds the CiA 301 rules an SDO server applies before it stores a PDO parameter.
"""

from __future__ import annotations

import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from dataclasses import fields as dataclass_fields
from enum import Enum

import can

from servohil.protocol.emcy import EmcyCode
from servohil.protocol.frames import FrameError, frame_payload, message
from servohil.protocol.od import DataType, Key, ObjectDictionary, OdValues
from servohil.protocol.sdo_abort import AbortCode, SdoAbort

COB_ID_NOT_VALID = 1 << 31
COB_ID_NO_RTR = 1 << 30
COB_ID_EXTENDED = 1 << 29
MAX_PDO_BITS = 64
MAX_SYNCHRONOUS_TRANSMISSION_TYPE = 240


class Direction(Enum):
    RECEIVE = "RPDO"  # master -> drive: mapped objects must be writable
    TRANSMIT = "TPDO"  # drive -> master: mapped objects must be readable


@dataclass(frozen=True)
class PdoChannel:
    """Where one PDO's parameters live: communication record and mapping record."""

    communication_index: int
    mapping_index: int
    direction: Direction

    @property
    def name(self) -> str:
        base = 0x1400 if self.direction is Direction.RECEIVE else 0x1800
        return f"{self.direction.value}{self.communication_index - base + 1}"


RPDO1 = PdoChannel(0x1400, 0x1600, Direction.RECEIVE)
TPDO1 = PdoChannel(0x1800, 0x1A00, Direction.TRANSMIT)


def channel_of(index: int) -> PdoChannel | None:
    """The PDO whose communication or mapping parameter `index` is, else None."""
    for base, direction in ((0x1400, Direction.RECEIVE), (0x1800, Direction.TRANSMIT)):
        offset = index - base
        if 0 <= offset < 0x400:
            comm = index if offset < 0x200 else index - 0x200
            return PdoChannel(comm, comm + 0x200, direction)
    return None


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


class PdoLengthError(FrameError):
    """A PDO whose length differs from its mapping; `emcy_code` is what the drive reports."""

    def __init__(self, reason: str, emcy_code: EmcyCode) -> None:
        super().__init__(reason)
        self.emcy_code = emcy_code


_STRUCT_CODES = {  # struct's own range checks are the types' bounds (BOOLEAN's are not)
    DataType.INTEGER8: "b", DataType.UNSIGNED8: "B", DataType.INTEGER16: "h",
    DataType.UNSIGNED16: "H", DataType.INTEGER32: "i", DataType.UNSIGNED32: "I",
}


@dataclass(frozen=True)
class PdoLayout:
    """The current frame layout of one PDO: COB-ID, validity and mapped objects in order."""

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
        objects = tuple(
            MappedObject.from_u32(values.get_int(channel.mapping_index, sub))
            for sub in range(1, count + 1)
        )
        for obj in objects:
            reason = _mapping_problem(values.od, channel, obj)
            if reason is not None:
                raise ValueError(f"{channel.name} mapping 0x{obj.to_u32():08X}: {reason[1]}")
        return cls(
            channel=channel,
            cob_id=raw_cob & 0x7FF,
            valid=not raw_cob & COB_ID_NOT_VALID,
            objects=objects,
            data_types=tuple(values.od[obj.key].data_type for obj in objects),
        )

    def __post_init__(self) -> None:
        codes = [_STRUCT_CODES.get(t) for t in self.data_types]
        fast = None if None in codes else struct.Struct("<" + "".join(codes))  # type: ignore[arg-type]
        if fast is not None and fast.size > 8:
            fast = None  # no CAN frame carries it: the checked way says so
        object.__setattr__(self, "_struct", fast)
        object.__setattr__(self, "_keys", tuple(obj.key for obj in self.objects))

    def __getstate__(self) -> dict:  # the compiled struct does not pickle: it is rebuilt
        return {f.name: getattr(self, f.name) for f in dataclass_fields(self)}

    def __setstate__(self, state: dict) -> None:
        for name, value in state.items():
            object.__setattr__(self, name, value)
        self.__post_init__()

    @property
    def length(self) -> int:
        """Frame length in bytes."""
        return sum(obj.bits for obj in self.objects) // 8

    @property
    def keys(self) -> tuple[Key, ...]:
        return self._keys

    def encode(self, fields: Mapping[Key, int]) -> can.Message:
        """The PDO frame carrying `fields` (one value per mapped key; ValueError if missing).

        The 1 kHz paths take one compiled `struct` call; anything it refuses (a missing key,
        a value out of its type's range, a float) goes the checked way, which names it.
        """
        try:
            values = [fields[k] for k in self._keys]
        except KeyError:
            return self._encode_checked(fields)
        return self.encode_values(values)

    def encode_values(self, values: Sequence[int]) -> can.Message:
        """`encode` of the values in mapping order."""
        fast = self._struct
        if fast is not None:
            try:
                return message(self.cob_id, fast.pack(*values))
            except struct.error:
                pass
        return self._encode_checked(dict(zip(self._keys, values, strict=True)))

    def _encode_checked(self, fields: Mapping[Key, int]) -> can.Message:
        data = bytearray()
        for obj, data_type in zip(self.objects, self.data_types, strict=True):
            if obj.key not in fields:
                raise ValueError(f"{self.channel.name}: no value for 0x{obj.index:04X}")
            value = int(fields[obj.key])
            lo, hi = data_type.bounds
            if not lo <= value <= hi:
                raise ValueError(f"{self.channel.name}: {value} out of range for {obj.key}")
            data += value.to_bytes(obj.bits // 8, "little", signed=data_type.is_signed)
        return message(self.cob_id, bytes(data))

    def decode(self, msg: object) -> dict[Key, int]:
        """The mapped values in a PDO frame, else FrameError (PdoLengthError for length).

        A well-formed frame of this PDO is one `struct` call; any other goes the checked
        way, which raises the error that names what is wrong."""
        fast = self._struct
        if (fast is not None and type(msg) is can.Message and self.valid
                and type(msg.arbitration_id) is int and msg.arbitration_id == self.cob_id
                and type(msg.data) is bytearray and msg.dlc == len(msg.data) == fast.size
                and not (msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame)):
            return dict(zip(self._keys, fast.unpack(msg.data), strict=True))
        return self._decode_checked(msg)

    def _decode_checked(self, msg: object) -> dict[Key, int]:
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
        out: dict[Key, int] = {}
        offset = 0
        for obj, data_type in zip(self.objects, self.data_types, strict=True):
            size = obj.bits // 8
            chunk = data[offset : offset + size]
            out[obj.key] = int.from_bytes(chunk, "little", signed=data_type.is_signed)
            offset += size
        return out


def _mapping_problem(
    od: ObjectDictionary, channel: PdoChannel, obj: MappedObject
) -> tuple[AbortCode, str] | None:
    """Why `obj` cannot be mapped into `channel`, or None if it can."""
    if obj.key not in od:
        return AbortCode.OBJECT_DOES_NOT_EXIST, "object does not exist"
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


def check_pdo_write(
    values: OdValues, index: int, subindex: int, value: int, *, operational: bool
) -> None:
    """Raise SdoAbort if CiA 301 forbids storing `value` in a PDO parameter now.

    Mapping changes need the PDO invalid first (COB-ID bit 31 set), then mapping count sub0
    written 0, then the entries, then the count; never while NMT operational. A valid PDO's
    COB-ID cannot change; only 11-bit COB-IDs and synchronous transmission types are
    supported. Indices that are no PDO parameter pass.
    """
    channel = channel_of(index)
    if channel is None:
        return

    def abort(code: AbortCode) -> SdoAbort:
        return SdoAbort(code, index, subindex)

    raw_cob = values.get_int(channel.communication_index, 1)
    pdo_valid = not raw_cob & COB_ID_NOT_VALID
    if index == channel.communication_index:
        if subindex == 1:
            new_valid = not value & COB_ID_NOT_VALID
            if value & COB_ID_EXTENDED or value & 0x1FFFF800:
                raise abort(AbortCode.VALUE_RANGE_EXCEEDED)
            if pdo_valid and new_valid and (value & 0x7FF) != (raw_cob & 0x7FF):
                raise abort(AbortCode.VALUE_RANGE_EXCEEDED)
        elif subindex == 2 and value > MAX_SYNCHRONOUS_TRANSMISSION_TYPE:
            raise abort(AbortCode.VALUE_RANGE_EXCEEDED)
        return
    if operational or pdo_valid:
        raise abort(AbortCode.CANNOT_STORE_DEVICE_STATE)
    if subindex == 0:
        bits = 0
        for sub in range(1, value + 1):
            obj = MappedObject.from_u32(values.get_int(channel.mapping_index, sub))
            problem = _mapping_problem(values.od, channel, obj)
            if problem is not None:
                raise abort(problem[0])
            bits += obj.bits
        if bits > MAX_PDO_BITS:
            raise abort(AbortCode.MAPPING_LENGTH_EXCEEDED)
        return
    if values.get_int(channel.mapping_index, 0) != 0:
        raise abort(AbortCode.CANNOT_STORE_DEVICE_STATE)
    if value != 0:
        problem = _mapping_problem(values.od, channel, MappedObject.from_u32(value))
        if problem is not None:
            raise abort(problem[0])
