"""Object dictionaries read from EDS and DCF files (CiA 306), and a value store over one.

`drive.eds` beside this module is our own drive's dictionary; `load_od(path)` reads any
other device's EDS or DCF the same way: VAR, ARRAY and RECORD objects (and compact
arrays, ``CompactSubObj``), every CiA 301 data type (the integers and reals are served as
numbers, strings as text, OCTET_STRING and DOMAIN as bytes), ``$NODEID`` arithmetic,
numbers in decimal, hexadecimal (``0x``) or octal (a leading ``0``), a DCF's
``ParameterValue`` over ``DefaultValue``, and the ``[DummyUsage]`` a PDO mapping may
use.  A file that cannot be used raises `EdsError` with one line naming file, section
and reason.
"""

from __future__ import annotations

import builtins
import configparser
import math
import re
import struct
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from enum import IntEnum, StrEnum
from pathlib import Path

from servohil.errors import ServohilError

EDS_PATH = Path(__file__).with_name("drive.eds")

Key = tuple[int, int]
"""(index, subindex) of one object dictionary entry."""

Value = int | float | str | bytes


class DataType(IntEnum):
    """CiA 301 static data types (the EDS DataType codes)."""

    BOOLEAN = 0x0001
    INTEGER8 = 0x0002
    INTEGER16 = 0x0003
    INTEGER32 = 0x0004
    UNSIGNED8 = 0x0005
    UNSIGNED16 = 0x0006
    UNSIGNED32 = 0x0007
    REAL32 = 0x0008
    VISIBLE_STRING = 0x0009
    OCTET_STRING = 0x000A
    UNICODE_STRING = 0x000B
    TIME_OF_DAY = 0x000C
    TIME_DIFFERENCE = 0x000D
    DOMAIN = 0x000F
    INTEGER24 = 0x0010
    REAL64 = 0x0011
    INTEGER40 = 0x0012
    INTEGER48 = 0x0013
    INTEGER56 = 0x0014
    INTEGER64 = 0x0015
    UNSIGNED24 = 0x0016
    UNSIGNED40 = 0x0018
    UNSIGNED48 = 0x0019
    UNSIGNED56 = 0x001A
    UNSIGNED64 = 0x001B

    @property
    def size(self) -> int | None:
        """Encoded size in bytes; None for strings and domains, whose size is their length."""
        return _SIZES.get(self)

    @property
    def is_integer(self) -> bool:
        return self in _INTEGER_TYPES

    @property
    def is_signed(self) -> bool:
        return self in _SIGNED_TYPES

    @property
    def is_real(self) -> bool:
        return self in (DataType.REAL32, DataType.REAL64)

    @property
    def is_text(self) -> bool:
        return self in (DataType.VISIBLE_STRING, DataType.UNICODE_STRING)

    @property
    def bounds(self) -> tuple[int, int]:
        """The representable integer range (min, max); (0, 0) for the other types."""
        if not self.is_integer:
            return 0, 0
        if self is DataType.BOOLEAN:
            return 0, 1
        bits = 8 * (self.size or 0)
        if self.is_signed:
            return -(1 << (bits - 1)), (1 << (bits - 1)) - 1
        return 0, (1 << bits) - 1


_SIGNED_TYPES = frozenset({
    DataType.INTEGER8, DataType.INTEGER16, DataType.INTEGER24, DataType.INTEGER32,
    DataType.INTEGER40, DataType.INTEGER48, DataType.INTEGER56, DataType.INTEGER64,
})
_INTEGER_TYPES = _SIGNED_TYPES | {
    DataType.BOOLEAN, DataType.UNSIGNED8, DataType.UNSIGNED16, DataType.UNSIGNED24,
    DataType.UNSIGNED32, DataType.UNSIGNED40, DataType.UNSIGNED48, DataType.UNSIGNED56,
    DataType.UNSIGNED64,
}
_SIZES = {
    DataType.BOOLEAN: 1, DataType.INTEGER8: 1, DataType.UNSIGNED8: 1,
    DataType.INTEGER16: 2, DataType.UNSIGNED16: 2, DataType.INTEGER24: 3,
    DataType.UNSIGNED24: 3, DataType.INTEGER32: 4, DataType.UNSIGNED32: 4,
    DataType.REAL32: 4, DataType.INTEGER40: 5, DataType.UNSIGNED40: 5,
    DataType.INTEGER48: 6, DataType.UNSIGNED48: 6, DataType.TIME_OF_DAY: 6,
    DataType.TIME_DIFFERENCE: 6, DataType.INTEGER56: 7, DataType.UNSIGNED56: 7,
    DataType.INTEGER64: 8, DataType.UNSIGNED64: 8, DataType.REAL64: 8,
}
_REAL_FORMATS = {DataType.REAL32: "<f", DataType.REAL64: "<d"}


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
    low: int | float | None = None
    high: int | float | None = None
    pdo_mappable: bool = False
    has_value: bool = True
    """False where the EDS gives no DefaultValue (nor a DCF ParameterValue): the device
    has nothing to answer until it, or a master, stores one."""

    @property
    def key(self) -> Key:
        return self.index, self.subindex

    def default_for(self, node_id: int) -> Value:
        """The default value with $NODEID resolved for this node."""
        if self.node_relative and isinstance(self.default, int):
            return self.default + node_id
        return self.default

    def limits(self) -> tuple[int | float, int | float]:
        """The allowed numeric range: the EDS limits, else the data type's own."""
        if self.data_type.is_real:
            lo: int | float = -math.inf
            hi: int | float = math.inf
        else:
            lo, hi = self.data_type.bounds
        return (lo if self.low is None else self.low, hi if self.high is None else self.high)


@dataclass(frozen=True)
class DeviceInfo:
    """What `[DeviceInfo]` and `[DeviceComissioning]` say that a node's behaviour needs."""

    product_name: str = ""
    granularity: int = 8
    """PDO mapping granularity in bits (0: the mapping cannot be changed)."""
    commissioned_node_id: int | None = None
    """A DCF's node id (`[DeviceComissioning] NodeID`)."""


class ObjectDictionary(Mapping[Key, OdEntry]):
    """Immutable map (index, subindex) -> OdEntry, with object names per index."""

    def __init__(self, entries: Mapping[Key, OdEntry], object_names: Mapping[int, str],
                 source: str = "<memory>", dummies: frozenset[int] = frozenset(),
                 info: DeviceInfo | None = None) -> None:
        self._entries = dict(sorted(entries.items()))
        self.object_names = dict(object_names)
        self.source = source
        self.dummies = dummies
        """Data type indices a PDO mapping may name as a dummy entry (`[DummyUsage]`)."""
        self.info = info or DeviceInfo()

    def __getitem__(self, key: Key) -> OdEntry:
        return self._entries[key]

    def __iter__(self) -> Iterator[Key]:
        return iter(self._entries)

    def __len__(self) -> int:
        return len(self._entries)

    def has_index(self, index: int) -> bool:
        """Whether the object exists at all (to tell 0x06020000 from 0x06090011)."""
        return index in self.object_names

    def subindices(self, index: int) -> list[int]:
        """The sub-indices of `index` present, in order."""
        return [s for (i, s) in self._entries if i == index]

    def initial_values(self, node_id: int) -> dict[Key, Value]:
        """Every entry's default, $NODEID resolved: the state after reset."""
        return {key: entry.default_for(node_id) for key, entry in self._entries.items()}


class EdsError(ServohilError, ValueError):
    """An EDS or DCF that cannot be used (the message names file, section and reason)."""


def parse_eds(text: str, source: str = "<string>") -> ObjectDictionary:
    """Parse CiA 306 EDS or DCF text into an ObjectDictionary."""
    parser = configparser.RawConfigParser(inline_comment_prefixes=(";",), strict=False,
                                          interpolation=None)
    try:
        parser.read_string(text)
    except configparser.Error as exc:
        reason = str(exc).splitlines()[0]
        raise EdsError(f"{source}: not a valid EDS (INI) file: {reason}") from None
    return _Reader(parser, source).dictionary()


def load_od(path: Path | str = EDS_PATH) -> ObjectDictionary:
    """Load an EDS or DCF file; by default the drive's own drive.eds."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise EdsError(f"{path}: cannot read: {exc.strerror or exc}") from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        text = raw.decode("cp1252", errors="replace")  # vendors' tools write Windows text
    return parse_eds(text, source=str(path))


_OBJECT_SECTION = re.compile(r"[0-9A-Fa-f]{4}")
_SUB_SECTION = re.compile(r"([0-9A-Fa-f]{4})sub([0-9A-Fa-f]{1,2})", re.I)
_VAR, _ARRAY, _RECORD, _DOMAIN, _DEFTYPE, _DEFSTRUCT = 0x7, 0x8, 0x9, 0x2, 0x5, 0x6
_NUMBER = re.compile(r"0x[0-9a-f]+|[0-9]+", re.I)


class _Reader:
    """One pass over the parsed sections of an EDS or DCF."""

    def __init__(self, parser: configparser.RawConfigParser, source: str) -> None:
        self.p = parser
        self.source = source
        self.entries: dict[Key, OdEntry] = {}
        self.names: dict[int, str] = {}
        self.kinds: dict[int, int] = {}

    def fail(self, section: str, reason: str) -> EdsError:
        return EdsError(f"{self.source}: [{section}]: {reason}")

    def dictionary(self) -> ObjectDictionary:
        subs: list[tuple[str, int, int]] = []
        for section in self.p.sections():
            if _OBJECT_SECTION.fullmatch(section):
                self._object(section, int(section, 16))
            elif m := _SUB_SECTION.fullmatch(section):
                subs.append((section, int(m.group(1), 16), int(m.group(2), 16)))
        for section, index, subindex in subs:
            if index not in self.kinds:
                raise self.fail(section, f"sub-object of 0x{index:04X}, which has no "
                                         f"[{index:04X}] section")
            if self.kinds[index] in (_ARRAY, _RECORD):
                self.entries[(index, subindex)] = self._entry(section, index, subindex)
        return ObjectDictionary(self.entries, self.names, self.source, self._dummies(),
                                self._info())

    def _object(self, section: str, index: int) -> None:
        kind = self._int(section, "objecttype", "0x7")  # CiA 306: absent means VAR
        self.kinds[index] = kind
        if kind in (_DEFTYPE, _DEFSTRUCT) or (index < 0x1000 and kind != _VAR):
            return  # data type definitions: not objects a node serves
        self.names[index] = self._get(section, "parametername", f"object 0x{index:04X}")
        if kind in (_VAR, _DOMAIN):
            if index < 0x1000 and not self.p.has_option(section, "datatype"):
                return
            self.entries[(index, 0)] = self._entry(section, index, 0)
        elif kind == _ARRAY and self.p.has_option(section, "compactsubobj"):
            self._compact_array(section, index)
        elif kind not in (_ARRAY, _RECORD):
            raise self.fail(section, f"ObjectType 0x{kind:X} is none of VAR (0x7), "
                                     "ARRAY (0x8), RECORD (0x9), DOMAIN (0x2)")

    def _compact_array(self, section: str, index: int) -> None:
        """CiA 306 compact storage: subs 1..n alike, names and values in side sections."""
        count = self._int(section, "compactsubobj", "0")
        if not 0 <= count <= 254:
            raise self.fail(section, f"CompactSubObj={count} is not 0..254")
        self.entries[(index, 0)] = OdEntry(index, 0, "Highest sub-index supported",
                                           DataType.UNSIGNED8, Access.RO, count)
        template = self._entry(section, index, 1)
        names = f"{index:04X}Name"
        values = f"{index:04X}Value"
        for sub in range(1, count + 1):
            name = self._get(names, str(sub), f"{template.name}{sub}") \
                if self.p.has_section(names) else f"{template.name}{sub}"
            default, relative = template.default, template.node_relative
            if self.p.has_section(values) and self.p.has_option(values, str(sub)):
                default, relative = self._value(values, self.p.get(values, str(sub)),
                                                template.data_type)
            self.entries[(index, sub)] = OdEntry(
                index, sub, name, template.data_type, template.access, default, relative,
                template.low, template.high, template.pdo_mappable)

    def _entry(self, section: str, index: int, subindex: int) -> OdEntry:
        if not self.p.has_option(section, "datatype"):
            raise self.fail(section, "no DataType")
        code = self._int(section, "datatype", "0")
        try:
            data_type = DataType(code)
        except ValueError:
            data_type = DataType.DOMAIN  # a manufacturer type: served as raw bytes
        access_text = self._get(section, "accesstype", "").strip().lower()
        if access_text in ("rwr", "rww"):
            access_text = "rw"
        try:
            access = Access(access_text)
        except ValueError:
            raise self.fail(section, f"AccessType {access_text!r} is none of ro, wo, rw, "
                                     "rwr, rww, const") from None
        raw = self._get(section, "defaultvalue", "")
        has_value = self.p.has_option(section, "defaultvalue")
        if self.p.has_option(section, "parametervalue"):  # a DCF: the configured value
            raw = self._get(section, "parametervalue", "")
            has_value = True
        default, relative = self._value(section, raw, data_type)
        low = self._limit(section, "lowlimit", data_type)
        high = self._limit(section, "highlimit", data_type)
        if data_type.is_integer and isinstance(default, int) and not relative:
            lo, hi = data_type.bounds
            if not lo <= default <= hi:
                raise self.fail(section, f"value {raw.strip()!r} does not fit "
                                         f"{data_type.name}")
        return OdEntry(
            index=index,
            subindex=subindex,
            name=self._get(section, "parametername", f"0x{index:04X} sub {subindex}"),
            data_type=data_type,
            access=access,
            default=default,
            node_relative=relative,
            low=low,
            high=high,
            pdo_mappable=bool(self._int(section, "pdomapping", "0")),
            has_value=has_value,
        )

    def _value(self, section: str, raw: str, data_type: DataType) -> tuple[Value, bool]:
        """(value, node relative) of a DefaultValue/ParameterValue text."""
        text = raw.strip()
        if data_type.is_text:
            return text, False
        if data_type.size is None or data_type in (DataType.TIME_OF_DAY,
                                                   DataType.TIME_DIFFERENCE):
            try:
                return bytes.fromhex(text.removeprefix("0x").removeprefix("0X")), False
            except ValueError:
                raise self.fail(section, f"value {text!r} is not hexadecimal bytes") from None
        if data_type.is_real:
            if not text:
                return 0.0, False
            try:
                if text.lower().startswith("0x"):
                    bits = int(text, 16).to_bytes(data_type.size, "little")
                    return decode_value(data_type, bits), False
                return float(text), False
            except (ValueError, OverflowError):
                raise self.fail(section, f"value {text!r} is not a number") from None
        if data_type is DataType.BOOLEAN and text.lower() in ("true", "false"):
            return int(text.lower() == "true"), False
        try:
            value, relative = eds_integer(text)
        except ValueError as exc:
            raise self.fail(section, str(exc)) from None
        return _twos_complement(value, data_type), relative

    def _limit(self, section: str, option: str, data_type: DataType) -> int | float | None:
        if not self.p.has_option(section, option):
            return None
        text = self._get(section, option, "").strip()
        if not text:
            return None
        value, relative = self._value(section, text, data_type)
        if relative:
            return None  # a $NODEID limit (COB-IDs): the type's range holds
        if isinstance(value, int | float):
            return value
        return None

    def _get(self, section: str, option: str, fallback: str) -> str:
        return self.p.get(section, option, fallback=fallback)

    def _int(self, section: str, option: str, fallback: str) -> int:
        text = self.p.get(section, option, fallback=fallback)
        try:
            value, relative = eds_integer(text.strip() or "0")
        except ValueError as exc:
            raise self.fail(section, f"{option}: {exc}") from None
        if relative:
            raise self.fail(section, f"{option}: $NODEID is not allowed here")
        return value

    def _dummies(self) -> frozenset[int]:
        if not self.p.has_section("DummyUsage"):
            return frozenset()
        out = set()
        for option, value in self.p.items("DummyUsage"):
            m = re.fullmatch(r"dummy([0-9a-f]{4})", option, re.I)
            if m and value.strip() not in ("", "0"):
                out.add(int(m.group(1), 16))
        return frozenset(out)

    def _info(self) -> DeviceInfo:
        node_id = None
        if self.p.has_option("DeviceComissioning", "nodeid"):
            node_id = self._int("DeviceComissioning", "nodeid", "0") or None
        granularity = 8
        if self.p.has_option("DeviceInfo", "granularity"):
            granularity = self._int("DeviceInfo", "granularity", "8")
        return DeviceInfo(product_name=self._get("DeviceInfo", "productname", "")
                          if self.p.has_section("DeviceInfo") else "",
                          granularity=granularity, commissioned_node_id=node_id)


def eds_integer(text: str) -> tuple[int, bool]:
    """(value, node relative) of a CiA 306 integer: decimal, 0x-hex or 0-octal terms
    summed, where one term may be $NODEID (e.g. ``$NODEID+0x180``, ``0x600 + $NODEID``)."""
    compact = text.replace(" ", "").replace("\t", "")
    if not compact:
        return 0, False
    relative = False
    total = 0
    for sign, term in re.findall(r"([+-]?)([^+-]+)", compact):
        if term.upper() == "$NODEID":
            if relative or sign == "-":
                raise ValueError(f"value {text!r}: $NODEID may be added once")
            relative = True
            continue
        if not _NUMBER.fullmatch(term):
            raise ValueError(f"value {text!r} is not a number")
        if term.lower().startswith("0x"):
            n = int(term, 16)
        elif len(term) > 1 and term.startswith("0") and term.isdigit() and "8" not in term \
                and "9" not in term:
            n = int(term, 8)  # CiA 306: a leading 0 is octal
        else:
            n = int(term)
        total += -n if sign == "-" else n
    if not re.fullmatch(r"([+-]?[^+-]+)+", compact):
        raise ValueError(f"value {text!r} is not a number")
    return total, relative


def _twos_complement(value: int, data_type: DataType) -> int:
    """EDS hex above a signed type's max is its two's complement (0xFC18 is -1000)."""
    span = 1 << (8 * (data_type.size or 0))
    if data_type.is_signed and data_type.bounds[1] < value < span:
        value -= span
    return value


def encode_value(data_type: DataType, value: Value) -> bytes:
    """Little-endian CANopen encoding; ValueError if the value does not fit the type."""
    if data_type.is_text:
        if not isinstance(value, str):
            raise ValueError(f"{data_type.name} needs a str, not {type(value).__name__}")
        return value.encode("utf-16-le" if data_type is DataType.UNICODE_STRING else "latin-1",
                            errors="replace")
    size = data_type.size
    if not data_type.is_integer and not data_type.is_real:
        if not isinstance(value, bytes | bytearray):
            raise ValueError(f"{data_type.name} needs bytes, not {type(value).__name__}")
        if size is not None and len(value) != size:
            raise ValueError(f"{data_type.name} takes {size} bytes, got {len(value)}")
        return bytes(value)
    if data_type.is_real:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError(f"{data_type.name} needs a number, not {type(value).__name__}")
        try:
            return struct.pack(_REAL_FORMATS[data_type], value)
        except (OverflowError, struct.error):
            raise ValueError(f"{value} is out of range for {data_type.name}") from None
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(f"{data_type.name} needs an int, not {type(value).__name__}")
    lo, hi = data_type.bounds
    if not lo <= value <= hi:
        raise ValueError(f"{value} is out of range for {data_type.name}")
    return value.to_bytes(size or 0, "little", signed=data_type.is_signed)


def decode_value(data_type: DataType, raw: bytes) -> Value:
    """Inverse of `encode_value`; ValueError if `raw` has the wrong length."""
    if data_type.is_text:
        codec = "utf-16-le" if data_type is DataType.UNICODE_STRING else "latin-1"
        return bytes(raw).decode(codec, errors="replace")
    size = data_type.size
    if size is None:
        return bytes(raw)
    if len(raw) != size:
        raise ValueError(f"{data_type.name} takes {size} bytes, got {len(raw)}")
    if data_type.is_real:
        return float(struct.unpack(_REAL_FORMATS[data_type], raw)[0])
    if not data_type.is_integer:
        return bytes(raw)
    return int.from_bytes(raw, "little", signed=data_type.is_signed)


@dataclass(eq=False)
class OdValues:
    """Current values of one node's object dictionary, keyed (index, subindex).

    The owner (emulator or master) reads and writes here directly; `set` checks only the
    data type's range, not access rights: those are the SDO server's business.
    `defaults` override the dictionary's own defaults (what a DCF or a commissioning tool
    stored in the device): `reset` returns to them.  `unset` holds the entries the EDS
    gives no value and nothing has stored one in since (they read as 0 or empty here;
    an SDO server refuses to upload them); the owner names those it computes itself in
    `provided`.
    """

    od: ObjectDictionary
    node_id: int
    defaults: dict[Key, Value] = field(default_factory=dict)
    provided: set[Key] = field(default_factory=set)
    _values: dict[Key, Value] = field(init=False, repr=False)
    unset: set[Key] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        for key, value in self.defaults.items():
            encode_value(self.od[key].data_type, value)
        self.reset()

    def __getitem__(self, key: Key) -> Value:
        return self._values[key]

    def __setitem__(self, key: Key, value: Value) -> None:
        self.set(key[0], key[1], value)

    def __contains__(self, key: object) -> bool:
        return key in self._values

    def get(self, index: int, subindex: int = 0) -> Value:
        return self._values[(index, subindex)]

    def get_int(self, index: int, subindex: int = 0) -> int:
        """The value of an integer entry (TypeError for any other entry)."""
        value = self._values[(index, subindex)]
        if not isinstance(value, int):
            raise TypeError(f"0x{index:04X}:{subindex} is not an integer entry")
        return value

    def set(self, index: int, subindex: int, value: Value) -> None:
        """Store a value; KeyError for an unknown entry, ValueError if it does not fit."""
        entry = self.od[(index, subindex)]
        encode_value(entry.data_type, value)
        self._values[(index, subindex)] = value
        self.unset.discard((index, subindex))

    def provide(self, keys: builtins.set[Key]) -> None:  # `set` is a method here
        """The owner computes these entries: they always have a value."""
        self.provided |= keys
        self.unset -= keys

    def put(self, key: Key, value: int) -> None:
        """Store a value already in range by type (computed by the owner, or unpacked from
        a PDO): the cyclic path's store, without the range check."""
        self._values[key] = value

    def reset(self) -> None:
        """Back to the defaults (NMT reset node)."""
        self._values = self.od.initial_values(self.node_id)
        self._values.update(self.defaults)
        self.unset = {k for k, e in self.od.items() if not e.has_value} \
            - self.defaults.keys() - self.provided
