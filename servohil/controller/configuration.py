"""The CiA 402 master's configuration of a drive, by SDO, before anything is enabled.

`plan` turns what `inspection` found into the writes, in CiA 301's order for each PDO
(disable by COB-ID bit 31, mapping count 0, the entries, the count, the transmission
type, a TPDO's inhibit time and event timer 0, enable), then the other TPDOs that would
load the bus disabled, 0x60C2 = 1 ms, 0x6060 = 10 (checked in 0x6061), 0x6071 = 0,
0x6072/0x60E0/0x60E1 = our torque limit, 0x607E = 0, 0x607D, 0x6007; the watchdogs
(0x1006, 0x1016) are armed only when the run starts.  Only what differs from what was
found is written (a PDO is remapped whole).
`apply` writes, reads each entry back and takes the PDO layouts the drive then holds; an
abort is one line naming node, object and the abort's text, and nothing is enabled.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from servohil.controller.busio import MASTER_NODE_ID, MasterPort, SdoError
from servohil.controller.inspection import (
    RPDO_ENTRIES,
    TPDO_ENTRIES,
    TPDO_TIMERS,
    Drive,
    found_layout,
    read_entry,
    refusal,
)
from servohil.errors import ServohilError
from servohil.plant.machine import Safety
from servohil.protocol import frames, scaling
from servohil.protocol import objects as obj
from servohil.protocol.od import DataType, Value
from servohil.protocol.pdo import (
    COB_ID_NO_RTR,
    COB_ID_NOT_VALID,
    RPDO1,
    TPDO1,
    Direction,
    MappedObject,
    PdoChannel,
)
from servohil.protocol.sdo_abort import AbortCode, abort_text

HARD_LIMIT_WIDENING = 0.1
"""The drive's 0x607D window is the model's safety window with its half-width widened by
this fraction about its centre: the controller's soft limit stops a run first, the
drive's hard one catches what the controller does not (a hung or lost master)."""
_I32_MIN, _I32_MAX = -(1 << 31), (1 << 31) - 1
SYNCHRONOUS = 1
"""Transmission type of both PDOs: TPDO1 on every SYNC, RPDO1 applied at the next SYNC."""
TPDO_OPTIONAL = frozenset({obj.TORQUE_ACTUAL})
"""Mapped where the drive can map it; the loop does not need it."""
MODE_SETTLE_S = 1.0  # how long 0x6061 may take to show the mode written to 0x6060
MAPPING_REFUSED = frozenset({AbortCode.OBJECT_CANNOT_BE_MAPPED,
                             AbortCode.MAPPING_LENGTH_EXCEEDED,
                             AbortCode.GENERAL_PARAMETER_INCOMPATIBILITY})


@dataclass
class Step:
    """One SDO write of the configuration: what was found, what is written, what reads back."""

    index: int
    subindex: int
    value: int
    found: Value | None
    why: str
    at_start: bool = False
    """A watchdog: armed only when the run starts (not by --configure-only)."""
    optional: bool = False
    """A mapping entry the drive may refuse (0x06040041/42): then left out, not fatal."""
    count: bool = False
    """The mapping count that ends a PDO's entries (less any optional entry left out)."""
    done: bool = False
    read_back: Value | None = None
    note: str = ""

    @property
    def key(self) -> tuple[int, int]:
        return self.index, self.subindex

    @property
    def data_type(self) -> DataType:
        t = obj.standard_type(self.index, self.subindex)
        assert t is not None, f"no standard type for {obj.describe(*self.key)}"
        return t

    def row(self) -> dict:
        hexa = self.index < 0x2000 and self.data_type is DataType.UNSIGNED32
        return {"object": f"0x{self.index:04X}:{self.subindex}",
                "name": obj.object_name(self.index), "why": self.why,
                "found": _shown(self.found, hexa), "write": _shown(self.value, hexa),
                "read_back": _shown(self.read_back, hexa) if self.done else None,
                "at_start": self.at_start, "note": self.note}


def _shown(v: Value | None, hexa: bool = False) -> str | None:
    """COB-IDs, mapping entries and other communication words in hex, the rest decimal."""
    if v is None or isinstance(v, str):
        return v
    if isinstance(v, bytes):  # an octet string where a number was expected: as it reads
        return repr(v)
    return f"0x{v:08X}" if hexa else str(v)



def position_limits(d: Drive, safety: Safety) -> tuple[int, int]:
    """0x607D (min, max) [units of 0x6064] for the safety window [rad], widened by
    HARD_LIMIT_WIDENING and clamped to INTEGER32; min < max, so never (0, 0) ("off")."""
    centre = 0.5 * (safety.position_min + safety.position_max)
    half = 0.5 * (safety.position_max - safety.position_min) * (1.0 + HARD_LIMIT_WIDENING)
    ends = sorted(d.scale.counts(centre + s * half) for s in (-1.0, 1.0))
    low = round(min(max(ends[0], _I32_MIN), _I32_MAX - 1))
    high = round(min(max(ends[1], _I32_MIN + 1), _I32_MAX))
    return low, max(high, low + 1)


def _bits(index: int, subindex: int) -> int:
    """The size of a standard entry of fixed size (the ones our PDOs map) [bit]."""
    t = obj.standard_type(index, subindex)
    assert t is not None and t.size is not None, (index, subindex)
    return 8 * t.size


def _pdo_steps(d: Drive, channel: PdoChannel, base: int,
               entries: tuple[tuple[int, int], ...]) -> list[Step]:
    """CiA 301 7.5.2.36: disable, count 0, entries, count, transmission type (a TPDO's
    inhibit time and event timer 0 where set), enable."""
    comm, mapping = channel.communication_index, channel.mapping_index
    cob = d.found[(comm, 1)]
    want = [MappedObject(i, s, _bits(i, s)) for i, s in entries]
    count = d.found[(mapping, 0)]
    found = [d.found.get((mapping, s)) for s in range(1, count + 1)]
    enabled = (cob & COB_ID_NO_RTR) | (base + d.node_id)
    timers = [(sub, what) for sub, what in TPDO_TIMERS.items()
              if channel.direction is Direction.TRANSMIT and d.found.get((comm, sub))]
    if (found == [m.to_u32() for m in want] and cob == enabled
            and d.found.get((comm, 2)) == SYNCHRONOUS and not timers):
        return []  # already what we need
    name = channel.name
    steps = []
    if not cob & COB_ID_NOT_VALID:
        steps.append(Step(comm, 1, cob | COB_ID_NOT_VALID, cob, f"{name}: disable"))
    steps.append(Step(mapping, 0, 0, count, f"{name}: mapping count 0"))
    for sub, m in enumerate(want, 1):
        steps.append(Step(mapping, sub, m.to_u32(), d.found.get((mapping, sub)),
                          f"{name}: map {obj.describe(m.index, m.subindex)}",
                          optional=m.key in TPDO_OPTIONAL))
    steps.append(Step(mapping, 0, len(want), count, f"{name}: mapping count", count=True))
    steps.append(Step(comm, 2, SYNCHRONOUS, d.found.get((comm, 2)),
                      f"{name}: transmission type (synchronous)"))
    for sub, what in timers:  # the inhibit time is written only while the TPDO is invalid
        steps.append(Step(comm, sub, 0, d.found[(comm, sub)],
                          f"{name}: {what} 0 (on every SYNC, nothing between)"))
    steps.append(Step(comm, 1, enabled, cob, f"{name}: enable"))
    return steps


def _sync_steps(d: Drive) -> list[Step]:
    """The drive a consumer of our SYNC (CiA 301 7.5.2.6, 7.5.2.22): 0x1005 bit 30 cleared
    first where it produces one itself (its COB-ID may change only then), the COB-ID
    0x080; no SYNC counter (0x1019 = 0: ours carries no data), with 0x1006 at 0 while it
    changes (the SYNC watchdog is armed at the start)."""
    steps = []
    cob = d.found.get(obj.COB_ID_SYNC)
    if isinstance(cob, int):
        if cob & obj.SYNC_PRODUCER:
            steps.append(Step(*obj.COB_ID_SYNC, cob & ~obj.SYNC_PRODUCER, cob,
                              "SYNC: the drive does not produce it (bit 30 clear)"))
        if cob & 0x3FFF_FFFF != frames.SYNC_COB_ID:  # bits 0-29: the COB-ID, 29-bit frame
            steps.append(Step(*obj.COB_ID_SYNC, frames.SYNC_COB_ID, cob,
                              f"SYNC: consumed at 0x{frames.SYNC_COB_ID:03X}, ours"))
    counter = d.found.get(obj.SYNC_COUNTER_OVERFLOW)
    if counter:
        period = d.found.get(obj.COMMUNICATION_CYCLE_PERIOD)
        if period:
            steps.append(Step(*obj.COMMUNICATION_CYCLE_PERIOD, 0, period,
                              "SYNC watchdog off while the SYNC counter changes"))
        steps.append(Step(*obj.SYNC_COUNTER_OVERFLOW, 0, counter,
                          "SYNC without a counter (ours carries no data)"))
    return steps


def plan(d: Drive, cycle_us: int, heartbeat_ms: int, torque_limit_nm: float | None,
         safety: Safety | None = None) -> list[Step]:
    """The configuration writes in order (see the module docstring); only what differs
    from what was found is written, except a PDO, which is remapped whole.  Without
    ``torque_limit_nm`` the drive's torque limits are left as they are."""
    steps = _sync_steps(d)
    steps += _pdo_steps(d, RPDO1, frames.RPDO1_BASE, RPDO_ENTRIES)
    steps += _pdo_steps(d, TPDO1, frames.TPDO1_BASE, TPDO_ENTRIES)
    for index, cob in sorted(d.tpdos.items()):
        if not cob & COB_ID_NOT_VALID:
            name = PdoChannel(index, index + 0x200, Direction.TRANSMIT).name
            steps.append(Step(index, 1, cob | COB_ID_NOT_VALID, cob,
                              f"{name}: disable (it would load the bus)"))
    single: list[tuple[tuple[int, int], int, str]] = [
        ((0x60C2, 1), 1, "interpolation period 1 ms: value"),
        ((0x60C2, 2), -3, "interpolation period 1 ms: index (10^-3 s)"),
        (obj.MODES_OF_OPERATION, obj.MODE_CYCLIC_SYNCHRONOUS_TORQUE,
         "cyclic synchronous torque"),
        (obj.TARGET_TORQUE, 0, "zero torque"),
    ]
    if torque_limit_nm is not None:
        limit = scaling.permille_within(torque_limit_nm, scaling.rated_torque_nm(d.rated_mnm))
        for key in (obj.MAX_TORQUE, obj.POSITIVE_TORQUE_LIMIT, obj.NEGATIVE_TORQUE_LIMIT):
            single.append((key, limit, f"our torque limit {torque_limit_nm:g} N m in per mille"))
    single.append((obj.POLARITY, 0, "natural polarity (the axis' sign is applied by us)"))
    if safety is not None:
        low, high = position_limits(d, safety)
        single += [(obj.SOFTWARE_POSITION_LIMIT_MIN, low, "hard limit: the safety window widened"),
                   (obj.SOFTWARE_POSITION_LIMIT_MAX, high, "hard limit: the safety window widened")]
    single.append((obj.ABORT_CONNECTION_OPTION, 1, "a lost master is a fault"))
    for key, value, why in single:
        found = d.found.get(key, "?")
        if found is None:  # the drive has no such entry: optional
            continue
        if found != value:
            steps.append(Step(*key, value, found, why))
    if d.found.get(obj.COMMUNICATION_CYCLE_PERIOD) is not None and (
            cycle_us or d.found[obj.COMMUNICATION_CYCLE_PERIOD]):
        steps.append(Step(*obj.COMMUNICATION_CYCLE_PERIOD, cycle_us,
                          d.found.get(obj.COMMUNICATION_CYCLE_PERIOD),
                          "SYNC watchdog: the cycle [µs]", at_start=True))
    if d.heartbeat_sub is not None:
        steps.append(Step(0x1016, d.heartbeat_sub,
                          obj.consumer_heartbeat_entry(MASTER_NODE_ID, heartbeat_ms),
                          d.found.get((0x1016, d.heartbeat_sub)),
                          f"heartbeat watchdog: node 0x{MASTER_NODE_ID:02X}, {heartbeat_ms} ms",
                          at_start=True))
    d.steps = steps
    return steps


# --- writing -------------------------------------------------------------------------------


def apply(port: MasterPort, d: Drive, at_start: bool = False) -> None:
    """Write the plan's steps (the watchdogs with ``at_start``), read each back, and take
    the PDO layouts from what the drive then holds.  An abort is one line, naming node,
    object and the abort's text; the steps after it are not written."""
    steps = [s for s in d.steps if s.at_start == at_start]
    dropped: dict[int, int] = {}  # mapping index -> entries left out
    for s in steps:
        value = s.value
        if s.count and s.index in dropped:
            value -= dropped[s.index]
            s.note = f"{dropped[s.index]} optional entry(ies) left out"
        if at_start:
            d.armed = True
        try:
            try:
                port.write(d.node_id, s.index, s.subindex, s.data_type, value)
            except SdoError as exc:
                optional = [o for o in steps if o.optional and o.done and o.index == s.index]
                if not (exc.code in MAPPING_REFUSED and s.count and optional):
                    raise
                # the drive checks the mapping at the count: leave the optional ones out
                value -= len(optional)
                s.note = f"{len(optional)} optional entries left out: 0x{exc.code:08X}"
                port.write(d.node_id, s.index, s.subindex, s.data_type, value)
        except SdoError as exc:
            if s.optional and exc.code in MAPPING_REFUSED:
                dropped[s.index] = dropped.get(s.index, 0) + 1
                s.note = f"left out: 0x{exc.code:08X} {abort_text(exc.code)}"
                continue
            raise ServohilError(f"{exc}; nothing was enabled" if not at_start else str(exc)) \
                from None
        s.value = value
        s.done = True
        s.read_back = port.read(d.node_id, s.index, s.subindex, s.data_type)
    if not at_start:
        _check_mode(port, d)
        _check_written(d, steps)
        _take_layouts(port, d)


def _check_mode(port: MasterPort, d: Drive) -> None:
    end = time.monotonic() + MODE_SETTLE_S
    while True:
        mode = port.read(d.node_id, *obj.MODES_OF_OPERATION_DISPLAY, DataType.INTEGER8)
        if mode == obj.MODE_CYCLIC_SYNCHRONOUS_TORQUE:
            return
        if time.monotonic() >= end:
            raise refusal(d, f"modes of operation display 0x6061 = {mode!r} after writing 10 to "
                             "0x6060; nothing was enabled")
        time.sleep(0.01)


def _check_written(d: Drive, steps: list[Step]) -> None:
    last: dict[tuple[int, int], Step] = {}
    for s in steps:
        if s.done:
            last[s.key] = s
    for s in last.values():
        if s.read_back != s.value:
            raise refusal(d, f"{obj.describe(*s.key)} reads back {_shown(s.read_back)} after "
                             f"writing {_shown(s.value)}; nothing was enabled")


def _take_layouts(port: MasterPort, d: Drive) -> None:
    for channel in (RPDO1, TPDO1):
        read_entry(port, d, (channel.communication_index, 1))
        count = read_entry(port, d, (channel.mapping_index, 0))
        for sub in range(1, count + 1):
            read_entry(port, d, (channel.mapping_index, sub))
    d.rpdo, d.tpdo = found_layout(d, RPDO1), found_layout(d, TPDO1)
    for layout, need in ((d.rpdo, RPDO_ENTRIES), (d.tpdo, TPDO_ENTRIES[:2])):
        if layout is None or not layout.valid or any(k not in layout.keys for k in need):
            channel = RPDO1 if layout is d.rpdo else TPDO1
            raise refusal(d, f"{channel.name} does not map {[obj.describe(*k) for k in need]} "
                             "or is not valid after configuration; nothing was enabled")
    if d.rpdo.keys != RPDO_ENTRIES:  # type: ignore[union-attr]
        raise refusal(d, f"RPDO1 maps {d.rpdo.keys} after configuration, not exactly "  # type: ignore[union-attr]
                         "controlword and target torque; nothing was enabled")


def configure(port: MasterPort, d: Drive, cycle_us: int, heartbeat_ms: int,
              safety: Safety | None = None, torque_limit_nm: float | None = None) -> None:
    """Plan, write and arm in one call (a run does the three apart)."""
    plan(d, cycle_us, heartbeat_ms, torque_limit_nm, safety)
    apply(port, d)
    apply(port, d, at_start=True)
