"""Message schemas of the recordings: ROS 1 message definitions (MCAP ``ros1msg``).

Why ROS 1 encoding: its wire format is plain little-endian packing, so a fixed-layout
message is one ``struct.pack`` to write (the cost of raw struct, about half of JSON's)
and one numpy structured dtype to read (a 10-minute log loads in seconds, where JSON
would be parsed message by message), while Foxglove decodes it from the schema text.

Each schema here is a `MsgSchema`: its name, definition, encoder, and (for layouts
without strings) the numpy dtype.  `parse` turns any definition found in a file back
into a `MsgSchema`, so the reader needs no registry.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np

SCHEMA_ENCODING = "ros1msg"
MESSAGE_ENCODING = "ros1"

# ROS 1 primitive -> (struct code, numpy type)
_PRIMITIVES = {
    "bool": ("?", "?"), "uint8": ("B", "u1"), "int8": ("b", "i1"),
    "uint16": ("H", "<u2"), "int16": ("h", "<i2"), "uint32": ("I", "<u4"),
    "int32": ("i", "<i4"), "uint64": ("Q", "<u8"), "int64": ("q", "<i8"),
    "float32": ("f", "<f4"), "float64": ("d", "<f8"),
}


@dataclass(frozen=True)
class Field:
    type: str  # a primitive or "string"
    name: str
    length: int | None = None  # fixed array length; -1 for a variable-length array


@dataclass(frozen=True)
class MsgSchema:
    name: str
    fields: tuple[Field, ...]
    doc: dict[str, str] = field(default_factory=dict, compare=False, hash=False)

    @property
    def definition(self) -> str:
        """The ros1msg text (with field comments, which ROS tools ignore)."""
        lines = []
        for f in self.fields:
            suffix = "" if f.length is None else ("[]" if f.length < 0 else f"[{f.length}]")
            note = self.doc.get(f.name)
            lines.append(f"{f.type}{suffix} {f.name}" + (f"  # {note}" if note else ""))
        return "\n".join(lines) + "\n"

    @property
    def fixed(self) -> bool:
        return all(f.type in _PRIMITIVES and (f.length is None or f.length >= 0)
                   for f in self.fields)

    @cached_property
    def struct(self) -> struct.Struct:
        """Packs a fixed layout; a uint8[N] field takes one bytes value (zero-padded)."""
        if not self.fixed:
            raise TypeError(f"{self.name} has variable-length fields")
        fmt = "<"
        for f in self.fields:
            code = _PRIMITIVES[f.type][0]
            if f.length is None:
                fmt += code
            elif f.type == "uint8":
                fmt += f"{f.length}s"
            else:
                fmt += f"{f.length}{code}"
        return struct.Struct(fmt)

    @cached_property
    def dtype(self) -> np.dtype | None:
        """The numpy structured dtype of one message (None for variable layouts)."""
        if not self.fixed:
            return None
        return np.dtype([(f.name, _PRIMITIVES[f.type][1]) if f.length is None
                         else (f.name, _PRIMITIVES[f.type][1], (f.length,))
                         for f in self.fields])

    def encode(self, *values: Any) -> bytes:
        if self.fixed:
            return self.struct.pack(*values)
        out = bytearray()
        for f, v in zip(self.fields, values, strict=True):
            out += _encode_field(f, v)
        return bytes(out)

    def decode(self, data: bytes) -> dict:
        """One message as a dict (any layout; slow, for the few variable-layout messages)."""
        out, pos = {}, 0
        for f in self.fields:
            out[f.name], pos = _decode_field(f, data, pos)
        return out


def _encode_field(f: Field, v: Any) -> bytes:
    if f.type == "string":
        if f.length is not None:
            raise TypeError("arrays of strings are not supported")
        b = str(v).encode()
        return struct.pack("<I", len(b)) + b
    code = _PRIMITIVES[f.type][0]
    if f.length is None:
        return struct.pack("<" + code, v)
    items = list(v)
    head = struct.pack("<I", len(items)) if f.length < 0 else b""
    return head + struct.pack(f"<{len(items)}{code}", *items)


def _decode_field(f: Field, data: bytes, pos: int) -> tuple[Any, int]:
    if f.type == "string":
        (n,) = struct.unpack_from("<I", data, pos)
        return data[pos + 4:pos + 4 + n].decode(errors="replace"), pos + 4 + n
    code = _PRIMITIVES[f.type][0]
    if f.length is None:
        (v,) = struct.unpack_from("<" + code, data, pos)
        return v, pos + struct.calcsize(code)
    n = f.length
    if n < 0:
        (n,) = struct.unpack_from("<I", data, pos)
        pos += 4
    fmt = f"<{n}{code}"
    return list(struct.unpack_from(fmt, data, pos)), pos + struct.calcsize(fmt)


def parse(name: str, definition: str) -> MsgSchema:
    """A `MsgSchema` from ros1msg text (primitives, string, fixed and variable arrays).

    Raises ValueError for what it does not know (nested messages, time, constants are
    skipped).
    """
    fields = []
    for raw in definition.splitlines():
        line = raw.split("#", 1)[0].strip()
        if line.startswith("==="):
            break  # dependent message definitions follow; ours have none
        if not line or "=" in line:
            continue
        typ, fname = line.split()[:2]
        length = None
        if "[" in typ:
            typ, size = typ[:-1].split("[")
            length = int(size) if size else -1
        if typ not in _PRIMITIVES and typ != "string":
            raise ValueError(f"{name}: field {fname}: type {typ} is not supported")
        fields.append(Field(typ, fname, length))
    return MsgSchema(name, tuple(fields))


def _schema(name: str, spec: str) -> MsgSchema:
    """A schema from lines of ``type name  # meaning``."""
    parsed = parse(name, spec)
    doc = {}
    for raw in spec.splitlines():
        if "#" in raw and raw.split("#", 1)[0].strip():
            doc[raw.split("#", 1)[0].split()[1]] = raw.split("#", 1)[1].strip()
    return MsgSchema(name, parsed.fields, doc)


CAN_FRAME = _schema("servohil/CanFrame", """
uint32 id  # the fields of ROS can_msgs/Frame, in its order and types
bool is_rtr
bool is_extended
bool is_error
uint8 dlc
uint8[8] data  # dlc bytes are valid, the rest zero
""")

AXIS_CYCLE = _schema("servohil/AxisCycle", """
uint32 cycle  # control cycle k; the reference time is k * Ts
uint32 sync_index  # SYNCs sent before this cycle's, the enable phase included
float64 reference_rad
float64 reference_counts
int32 position_counts  # 0x6064 from TPDO1, latched at this cycle's SYNC
float64 position_rad
bool measured  # false: TPDO missing, position bridged with the observer's prediction
float64 velocity_hat_rad_s  # observer's velocity estimate
float64 theta_hat_rad  # observer's angle, predicted to when the new command acts
float64 command_nm  # control law output before rounding to the bus's steps
int32 command_permille  # target torque 0x6071 sent in RPDO1 (applied at the next SYNC)
float64 command_torque_nm  # command_permille in N m (what the drive applies)
float64 friction_hat_n  # DOB friction estimate F-hat
float64 bristle_hat_m  # DOB bristle estimate z-hat
float64 error_counts  # tracking error reference - position (NaN when not measured)
uint16 statusword
""")

CONTOUR = _schema("servohil/ContourCycle", """
uint32 cycle
float64 contour_um  # distance of the measured XY point to the reference path
float64 contour_counts  # the same in encoder counts of X
""")

LOOP_TIMING = _schema("servohil/LoopTiming", """
uint32 cycle
uint32 sync_index
float64 period_error_us  # SYNC sent - its 1 kHz slot (realtime); NaN in lockstep
float64 period_us  # since the previous cycle's SYNC
float64 compute_us  # per axis TPDO in -> its RPDO out, summed over the axes
bool bridged  # some axis had no TPDO this cycle
""")

EVENT = _schema("servohil/Event", """
uint8 node  # 0 for the process itself
string name  # start, stop, nmt, cia402, emcy, fault, timeout, drive, ...
string detail
""")

AXIS_TRUTH = _schema("servohil/AxisTruth", """
uint32 sync  # SYNCs this node took (the plant advanced once per SYNC after the first)
float64 plant_time_s
float64 theta_rad  # true motor angle at this SYNC
float64 omega_rad_s
float64 z_m  # LuGre bristle deflection
float64 friction_n  # LuGre force F(z, R omega)
int32 position_counts  # what the encoder latched into TPDO1
float64 torque_applied_nm  # torque acting from this SYNC to the next
int32 torque_permille
""")


def effect_torques(axis: str, names: list[str]) -> MsgSchema:
    """Per-axis schema with one float64 per extra effect that acts as a torque [N m]."""
    return MsgSchema(f"servohil/EffectTorques_{axis}",
                     tuple(Field("float64", n) for n in names),
                     {n: "torque of this effect on the motor shaft [N m]" for n in names})
