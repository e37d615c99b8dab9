"""The drive's object dictionary, read from drive.eds (CiA 306), and a value store over it.

drive.eds is the single source of the dictionary: the emulator's SDO server, the PDO codecs
and the master all take object types, access rights, limits and defaults from here.
"""

from __future__ import annotations

import configparser
import re
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from enum import IntEnum, StrEnum
from pathlib import Path

EDS_PATH = Path(__file__).with_name("drive.eds")

Key = tuple[int, int]
"""(index, subindex) of one object dictionary entry."""

Value = int | str


class DataType(IntEnum):
    """CiA 301 static data types used by the drive (the EDS DataType codes)."""

    BOOLEAN = 0x0001
    INTEGER8 = 0x0002
    INTEGER16 = 0x0003
    INTEGER32 = 0x0004
    UNSIGNED8 = 0x0005
    UNSIGNED16 = 0x0006
    UNSIGNED32 = 0x0007
    VISIBLE_STRING = 0x0009

    @property
    def size(self) -> int | None:
        """Encoded size in bytes; None for strings, whose size is their length."""
        return _SIZES.get(self)

    @property
    def is_signed(self) -> bool:
        return self in (DataType.INTEGER8, DataType.INTEGER16, DataType.INTEGER32)

    @property
    def bounds(self) -> tuple[int, int]:
        """The representable integer range (min, max); (0, 0) for strings."""
        size = self.size
        if size is None:
            return 0, 0
        if self is DataType.BOOLEAN:
            return 0, 1
        bits = 8 * size
        if self.is_signed:
            return -(1 << (bits - 1)), (1 << (bits - 1)) - 1
        return 0, (1 << bits) - 1


_SIZES = {
    DataType.BOOLEAN: 1,
    DataType.INTEGER8: 1,
    DataType.INTEGER16: 2,
    DataType.INTEGER32: 4,
    DataType.UNSIGNED8: 1,
    DataType.UNSIGNED16: 2,
    DataType.UNSIGNED32: 4,
}


class Access(StrEnum):
    """EDS AccessType; rwr/rww (read-write, PDO direction hints) load as rw."""

    RW = "rw"
    RO = "ro"
    WO = "wo"
    CONST = "const"

    @property
    def readable(self) -> bool:
        return self is not Access.WO

    @property
    def writable(self) -> bool:
        return self in (Access.RW, Access.WO)


@dataclass(frozen=True)
class OdEntry:
    """One sub-object: what the EDS says about (index, subindex)."""

    index: int
    subindex: int
    name: str
    data_type: DataType
    access: Access
    default: Value
    node_relative: bool = False
    """The default is `$NODEID+default` (COB-IDs), resolved by `default_for`."""
    low: int | None = None
    high: int | None = None
    pdo_mappable: bool = False

    @property
    def key(self) -> Key:
        return self.index, self.subindex

    def default_for(self, node_id: int) -> Value:
        """The default value with $NODEID resolved for this node."""
        if self.node_relative and isinstance(self.default, int):
            return self.default + node_id
        return self.default

    def limits(self) -> tuple[int, int]:
        """The allowed integer range: the EDS limits, else the data type's own."""
        lo, hi = self.data_type.bounds
        return (lo if self.low is None else self.low, hi if self.high is None else self.high)


class ObjectDictionary(Mapping[Key, OdEntry]):
    """Immutable map (index, subindex) -> OdEntry, with object names per index."""

    def __init__(self, entries: Mapping[Key, OdEntry], object_names: Mapping[int, str]) -> None:
        self._entries = dict(sorted(entries.items()))
        self.object_names = dict(object_names)

    def __getitem__(self, key: Key) -> OdEntry:
        return self._entries[key]

    def __iter__(self) -> Iterator[Key]:
        return iter(self._entries)

    def __len__(self) -> int:
        return len(self._entries)

    def has_index(self, index: int) -> bool:
        """Whether the object exists at all (to tell 0x06020000 from 0x06090011)."""
        return index in self.object_names

    def initial_values(self, node_id: int) -> dict[Key, Value]:
        """Every entry's default, $NODEID resolved: the state after reset."""
        return {key: entry.default_for(node_id) for key, entry in self._entries.items()}


class EdsError(ValueError):
    """drive.eds (or another EDS given to `parse_eds`) is malformed."""


def parse_eds(text: str) -> ObjectDictionary:
    """Parse CiA 306 EDS text into an ObjectDictionary (VAR, ARRAY and RECORD objects)."""
    parser = configparser.RawConfigParser(inline_comment_prefixes=(";",))
    parser.optionxform = str  # type: ignore[assignment,method-assign]
    try:
        parser.read_string(text)
    except configparser.Error as exc:
        raise EdsError(f"EDS is not a valid INI file: {exc}") from None
    entries: dict[Key, OdEntry] = {}
    names: dict[int, str] = {}
    for section in parser.sections():
        if re.fullmatch(r"[0-9A-Fa-f]{4}", section):
            index = int(section, 16)
            names[index] = parser.get(section, "ParameterName")
            if int(parser.get(section, "ObjectType", fallback="0x7"), 0) == 0x7:
                entries[(index, 0)] = _entry(parser[section], index, 0)
        elif m := re.fullmatch(r"([0-9A-Fa-f]{4})[Ss]ub([0-9A-Fa-f]+)", section):
            key = (int(m.group(1), 16), int(m.group(2), 16))
            entries[key] = _entry(parser[section], *key)
    orphans = sorted({i for i, _ in entries} - set(names))
    if orphans:
        raise EdsError(f"sub-objects without an object section: {[hex(i) for i in orphans]}")
    return ObjectDictionary(entries, names)


def load_od(path: Path | str = EDS_PATH) -> ObjectDictionary:
    """Load an EDS file; by default the drive's own drive.eds."""
    return parse_eds(Path(path).read_text(encoding="utf-8"))


def _entry(section: configparser.SectionProxy, index: int, subindex: int) -> OdEntry:
    where = f"[{section.name}]"
    try:
        data_type = DataType(int(section["DataType"], 0))
        access_text = section["AccessType"].lower()
        access = Access("rw" if access_text in ("rwr", "rww") else access_text)
    except (KeyError, ValueError) as exc:
        raise EdsError(f"{where}: bad or missing DataType/AccessType ({exc})") from None
    raw_default = section.get("DefaultValue", "")
    node_relative = "$NODEID" in raw_default.upper()
    try:
        if data_type is DataType.VISIBLE_STRING:
            default: Value = raw_default
        else:
            expr = re.sub(r"\+?\$NODEID\+?", "", raw_default.replace(" ", ""), flags=re.I)
            default = _eds_int(expr or "0", data_type)
        low = _eds_int(section["LowLimit"], data_type) if "LowLimit" in section else None
        high = _eds_int(section["HighLimit"], data_type) if "HighLimit" in section else None
    except ValueError as exc:
        raise EdsError(f"{where}: bad number ({exc})") from None
    return OdEntry(
        index=index,
        subindex=subindex,
        name=section["ParameterName"],
        data_type=data_type,
        access=access,
        default=default,
        node_relative=node_relative,
        low=low,
        high=high,
        pdo_mappable=bool(int(section.get("PDOMapping", "0"), 0)),
    )


def _eds_int(text: str, data_type: DataType) -> int:
    """EDS numbers are decimal or 0x-hex; hex above a signed type's max is two's complement."""
    value = int(text, 0)
    if data_type.is_signed and value > data_type.bounds[1]:
        value -= 1 << (8 * (data_type.size or 0))
    return value


def encode_value(data_type: DataType, value: Value) -> bytes:
    """Little-endian CANopen encoding; ValueError if the value does not fit the type."""
    if data_type is DataType.VISIBLE_STRING:
        if not isinstance(value, str):
            raise ValueError(f"{data_type.name} needs a str, not {type(value).__name__}")
        return value.encode("latin-1")
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(f"{data_type.name} needs an int, not {type(value).__name__}")
    lo, hi = data_type.bounds
    if not lo <= value <= hi:
        raise ValueError(f"{value} is out of range for {data_type.name}")
    size = data_type.size or 0
    return value.to_bytes(size, "little", signed=data_type.is_signed)


def decode_value(data_type: DataType, raw: bytes) -> Value:
    """Inverse of `encode_value`; ValueError if `raw` has the wrong length."""
    if data_type is DataType.VISIBLE_STRING:
        return bytes(raw).decode("latin-1")
    size = data_type.size or 0
    if len(raw) != size:
        raise ValueError(f"{data_type.name} takes {size} bytes, got {len(raw)}")
    return int.from_bytes(raw, "little", signed=data_type.is_signed)


class OdValues:
    """Current values of one node's object dictionary, keyed (index, subindex).

    The owner (emulator or master) reads and writes here directly; `set` checks only the
    data type's range, not access rights: those are the SDO server's business.
    """

    def __init__(self, od: ObjectDictionary, node_id: int) -> None:
        self.od = od
        self.node_id = node_id
        self._values = od.initial_values(node_id)

    def __getitem__(self, key: Key) -> Value:
        return self._values[key]

    def __setitem__(self, key: Key, value: Value) -> None:
        self.set(key[0], key[1], value)

    def __contains__(self, key: object) -> bool:
        return key in self._values

    def get(self, index: int, subindex: int = 0) -> Value:
        return self._values[(index, subindex)]

    def get_int(self, index: int, subindex: int = 0) -> int:
        """The value of an integer entry (TypeError for a string entry)."""
        value = self._values[(index, subindex)]
        if not isinstance(value, int):
            raise TypeError(f"0x{index:04X}:{subindex} is not an integer entry")
        return value

    def set(self, index: int, subindex: int, value: Value) -> None:
        """Store a value; KeyError for an unknown entry, ValueError if it does not fit."""
        entry = self.od[(index, subindex)]
        encode_value(entry.data_type, value)
        self._values[(index, subindex)] = value

    def reset(self) -> None:
        """Back to the EDS defaults (NMT reset node)."""
        self._values = self.od.initial_values(self.node_id)
