"""`servohil import`: a CiA 402 torque-mode run recorded elsewhere, as a controller log.

Input: a CAN log (candump ``.log``, Vector ``.asc``, ``.blf``, or any other format
python-can's `can.LogReader` reads) of a cyclic synchronous torque run driven by another
master, or a CSV of sampled signals.

- Frames: the cycles are the SYNCs (COB-ID 0x080).  After SYNC k each drive's TPDO
  carries its position actual 0x6064 latched at that SYNC (and, if mapped, its
  statusword 0x6041); the master's RPDO to that drive before the next SYNC carries the
  target torque 0x6071 (per mille of the rated torque 0x6076) the drive applies from
  SYNC k + 1 on: the command c_k of cycle k, as `servohil control` records it.  The
  control cycles are the SYNCs that every drive answered in Operation Enabled (when the
  statusword is mapped) and that an RPDO followed commanding Enable Operation (when the
  controlword is mapped: the master's stop, a quick stop or disable sent through the
  RPDOs after its last control cycle, is not a control cycle); a cycle without a drive's TPDO is
  recorded as not measured, one without its RPDO holds the previous torque, as a drive
  does.  The PDO mapping comes from the drives' EDS or DCF (PDO communication and
  mapping parameters 0x1400-0x15FF, 0x1800-0x19FF; a DCF's ParameterValue over the
  EDS's DefaultValue; ``$NODEID`` resolved with the model's node ids), or from the
  command line (`parse_pdo`).  The rated torque is the drive's answer to an SDO upload
  of 0x6076 found in the log, else the EDS/DCF value, else the model's ``rated_torque``.
- CSV: a header line naming ``t`` [s] and, per axis A of the model, ``A_counts``
  (encoder counts) and ``A_torque_nm`` (the torque commanded at that sample, taking
  effect one sample later as over a bus), one row per control cycle.  The torque is put
  on the bus's per-mille grid of the model's rated torque (the recorded form); the RMS
  of that rounding is reported.

Output: ``DIR/controller.mcap`` with the channels and metadata `servohil control`
writes that `diagnose` reads (``/controller/axis/<A>``, ``/controller/timing``, the
``run`` and ``machine`` metadata), the frames as ``/can/tx`` (what the master sent:
NMT, SYNC, RPDOs, SDO requests) and ``/can/rx`` (the rest), and an ``import`` record
of what was read.  What the other master's controller estimated (observer, reference)
is not on the bus: those fields are NaN.
"""

from __future__ import annotations

import csv
import json
import math
import os
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np

from servohil.errors import ServohilError
from servohil.plant.machine import Machine
from servohil.protocol import cia402, frames, od, pdo, scaling
from servohil.protocol import objects as obj
from servohil.protocol.frames import FrameError
from servohil.telemetry import schemas
from servohil.telemetry.common import machine_metadata, message_payload, versions
from servohil.telemetry.mcap_file import McapFile
from servohil.telemetry.run_dir import CONTROLLER_FILE

SDO_UPLOAD_EXPEDITED = {0x4F: 1, 0x4B: 2, 0x47: 3, 0x43: 4}  # command byte: data bytes
MASTER_SENDS = (frames.NMT_COB_ID, frames.SYNC_COB_ID)
TIMING_RESOLUTION_S = 2e-6  # SYNC instants this close to a regular grid count as on it


class ImportFailed(ServohilError):
    """Input that cannot be imported, named in one line."""


@dataclass(frozen=True)
class Pdo:
    """One PDO as it travels: the node, who sends it, its layout."""

    node: int
    tpdo: bool  # sent by the drive
    layout: pdo.PdoLayout

    @property
    def cob_id(self) -> int:
        return self.layout.cob_id

    @property
    def keys(self) -> set[tuple[int, int]]:
        return set(self.layout.keys)

    def decode(self, msg: can.Message) -> dict[tuple[int, int], int | float] | None:
        """The fields' values; None for a frame that does not fit the mapping."""
        try:
            return self.layout.decode(msg)
        except FrameError:
            return None


def eds_pdos(d: od.ObjectDictionary, node: int) -> list[Pdo]:
    """The valid PDOs an EDS or DCF defines for ``node`` ($NODEID resolved)."""
    values = od.OdValues(d, node)
    out = []
    for ch in pdo.channels(d):
        try:
            layout = pdo.PdoLayout.from_values(values, ch)
        except ValueError as exc:
            raise ImportFailed(f"{d.source}: node {node}: {exc}") from None
        if layout.valid and layout.objects:
            out.append(Pdo(node, ch.direction is pdo.Direction.TRANSMIT, layout))
    return out


def rated_torque(d: od.ObjectDictionary, node: int) -> int | None:
    """0x6076 as the EDS/DCF gives it [mN m], if it does."""
    values = od.OdValues(d, node)
    key = obj.RATED_TORQUE
    return values.get_int(*key) if key in values and key not in values.unset else None


def parse_pdo(spec: str, tpdo: bool, d: od.ObjectDictionary) -> Pdo:
    """``COBID:OBJ,OBJ,...``, each OBJ ``INDEX[.SUB][:BITS]`` (hex with 0x), e.g.
    ``0x181:0x6041,0x6064``; the node is the COB-ID's low 7 bits, the objects' types are
    the dictionary's ``d``."""
    flag = "--tpdo" if tpdo else "--rpdo"
    cob_text, _, objs = spec.partition(":")
    try:
        cob = int(cob_text, 0)
    except ValueError:
        raise ImportFailed(f"{flag} {spec!r}: the COB-ID {cob_text!r} is not a number "
                           "(expected e.g. 0x181:0x6041,0x6064)") from None
    if not 0x080 < cob <= 0x7FF or not objs:
        raise ImportFailed(f"{flag} {spec!r}: expected COBID:OBJECT,... with an 11-bit "
                           "COB-ID, e.g. 0x181:0x6041,0x6064")
    mapped, types = [], []
    for item in objs.split(","):
        m = re.fullmatch(r"\s*(0x[0-9a-f]+|\d+)(?:\.(0x[0-9a-f]+|\d+))?(?::(\d+))?\s*", item,
                         re.IGNORECASE)
        if m is None:
            raise ImportFailed(f"{flag} {spec!r}: {item!r} is not INDEX[.SUB][:BITS]")
        key = (int(m.group(1), 0), int(m.group(2) or "0", 0))
        if key not in d:
            raise ImportFailed(f"{flag} {spec!r}: 0x{key[0]:04X}.{key[1]} is not in "
                               f"{d.source}: give the drives' EDS with --eds")
        dtype = d[key].data_type
        bits = int(m.group(3)) if m.group(3) else 8 * (dtype.size or 0)
        if not 0 < bits <= 64 or (dtype.size and bits != 8 * dtype.size):
            raise ImportFailed(f"{flag} {spec!r}: 0x{key[0]:04X}.{key[1]} is "
                               f"{dtype.name}, not {bits} bits")
        mapped.append(pdo.MappedObject(key[0], key[1], bits))
        types.append(dtype)
    direction = pdo.Direction.TRANSMIT if tpdo else pdo.Direction.RECEIVE
    layout = pdo.PdoLayout(channel=pdo.PdoChannel.of(direction, 1), cob_id=cob, valid=True,
                           objects=tuple(mapped), data_types=tuple(types))
    return Pdo(cob & 0x7F, tpdo, layout)


@dataclass
class AxisCycles:
    counts: np.ndarray  # int64
    measured: np.ndarray  # bool
    permille: np.ndarray  # int64
    statusword: np.ndarray  # int64


@dataclass
class Imported:
    """Per-cycle arrays of every axis, the SYNC instants, what was read."""

    axes: dict[str, AxisCycles]
    sync_index: np.ndarray
    sync_time: np.ndarray  # s (the log's timestamps)
    period_s: float
    quantum: dict[str, float]  # N m per per-mille step, per axis
    stats: dict = field(default_factory=dict)
    frames: list = field(default_factory=list)  # can.Message, file order


def _read_frames(path: str) -> list:
    import can

    try:
        reader = can.LogReader(path)
    except ValueError as exc:
        raise ImportFailed(f"{path}: {exc} (candump .log, .asc, .blf, .trc, .mf4 or a "
                           "CSV of signals)") from None
    except OSError as exc:
        raise ImportFailed(f"{path}: cannot read: {exc.strerror or exc}") from None
    out = []
    try:
        with reader:
            for msg in reader:
                out.append(msg)
    except Exception as exc:  # the readers raise whatever their parsers meet
        raise ImportFailed(f"{path}: cannot read frame {len(out) + 1} of this "
                           f"{Path(path).suffix or 'log'}: {type(exc).__name__}: "
                           f"{str(exc).splitlines()[0] if str(exc) else ''}") from None
    if not out:
        raise ImportFailed(f"{path}: no CAN frames in this file")
    return out


def _sdo_rated(msgs: list, node: int) -> int | None:
    """The drive's answer to an expedited SDO upload of 0x6076, if the log has one."""
    cob = frames.SDO_RESPONSE_BASE + node
    for m in msgs:
        d = bytes(m.data)
        if (m.arbitration_id == cob and not m.is_extended_id and len(d) == 8
                and d[0] in SDO_UPLOAD_EXPEDITED and d[1:4] == b"\x76\x60\x00"):
            return int.from_bytes(d[4:4 + SDO_UPLOAD_EXPEDITED[d[0]]], "little")
    return None


@dataclass
class _Roles:
    """Per axis, the COB-IDs of the PDOs carrying what the import needs."""

    position: dict[str, int] = field(default_factory=dict)  # TPDO with 0x6064
    statusword: dict[str, int] = field(default_factory=dict)  # TPDO with 0x6041
    torque: dict[str, int] = field(default_factory=dict)  # RPDO with 0x6071


def _roles(pdos: list[Pdo], nodes: dict[str, int], source: str) -> _Roles:
    r = _Roles()
    for name, node in nodes.items():
        for p in pdos:
            if p.node != node:
                continue
            if p.tpdo and obj.POSITION_ACTUAL in p.keys:
                r.position[name] = p.cob_id
            if p.tpdo and obj.STATUSWORD in p.keys:
                r.statusword[name] = p.cob_id
            if not p.tpdo and obj.TARGET_TORQUE in p.keys:
                r.torque[name] = p.cob_id
        for what, table, key in (("TPDO with the position actual 0x6064", r.position, "TPDO"),
                                 ("RPDO with the target torque 0x6071", r.torque, "RPDO")):
            if name not in table:
                raise ImportFailed(f"{source}: axis {name} (node {node}): no {what} in the "
                                   f"PDO mapping given ({key}s known: "
                                   f"{_cobs(pdos, key == 'TPDO') or 'none'})")
    return r


def _sync_cycles(msgs: list, pdos: list[Pdo], counts: dict, source: str) -> list[dict]:
    """Per SYNC: its time, its index and the PDOs that followed it, decoded by COB-ID."""
    by_cob = {p.cob_id: p for p in pdos}
    cycles: list[dict] = []
    cur: dict[str, Any] | None = None
    for m in msgs:
        if m.is_error_frame or m.is_remote_frame or m.is_extended_id:
            continue
        cob = m.arbitration_id
        if cob == frames.SYNC_COB_ID:
            cur = {"t": float(m.timestamp), "index": len(cycles), "pdo": {}}
            cycles.append(cur)
            continue
        p = by_cob.get(cob)
        if p is None:
            continue
        if cur is None:
            counts["pdo_before_first_sync"] += 1
            continue
        vals = p.decode(m)
        if vals is None:
            counts["pdo_short"] += 1
        elif cob in cur["pdo"]:
            counts["pdo_duplicate"] += 1
        else:
            cur["pdo"][cob] = vals
    counts["syncs"] = len(cycles)
    if not cycles:
        raise ImportFailed(f"{source}: no SYNC (COB-ID 0x080) in the log: not a synchronous "
                           "PDO run")
    return cycles


def _is_control(c: dict, roles: _Roles) -> bool:
    """Every drive's RPDO followed this SYNC commanding Enable Operation, and its TPDO said
    Operation Enabled (where the controlword and statusword are mapped)."""
    for name, cob in roles.torque.items():
        rpdo = c["pdo"].get(cob)
        if rpdo is None:
            return False
        cw = rpdo.get(obj.CONTROLWORD)
        if cw is not None and cia402.decode_command(cw, cw) \
                is not cia402.Command.ENABLE_OPERATION:
            return False
        if name in roles.statusword:
            sw = c["pdo"].get(roles.statusword[name], {}).get(obj.STATUSWORD)
            if sw is None or cia402.state_from_statusword(sw) \
                    is not cia402.State.OPERATION_ENABLED:
                return False
    return True


def _period(t: np.ndarray, source: str) -> float:
    diffs = np.diff(t)
    period = float(np.median(diffs)) if diffs.size else 0.0
    if not (math.isfinite(period) and period > 0):
        raise ImportFailed(f"{source}: the SYNCs' timestamps do not increase: cannot tell "
                           "the cycle period")
    return round(period * 1e6) * 1e-6  # the logs' timestamps are µs at best


def _axis_cycles(span: list[dict], name: str, roles: _Roles) -> AxisCycles:
    """One axis over the control cycles; a cycle without its RPDO holds the last torque."""
    n = len(span)
    a = AxisCycles(np.zeros(n, np.int64), np.zeros(n, bool), np.zeros(n, np.int64),
                   np.zeros(n, np.int64))
    last = 0
    for i, c in enumerate(span):
        pos = c["pdo"].get(roles.position[name])
        if pos is not None:
            a.counts[i] = pos[obj.POSITION_ACTUAL]
            a.measured[i] = True
        sw = c["pdo"].get(roles.statusword.get(name, -1), {}).get(obj.STATUSWORD)
        if sw is not None:
            a.statusword[i] = sw
        rp = c["pdo"].get(roles.torque[name])
        if rp is not None:
            last = rp[obj.TARGET_TORQUE]
        a.permille[i] = last
    return a


def _rated(msgs: list, node: int, name: str, model: Machine, dictionary: od.ObjectDictionary | None,
           source: str) -> tuple[int, str]:
    """0x6076 [mN m] and where it came from: the log's SDO answer, the EDS, the model."""
    rated, where = _sdo_rated(msgs, node), "the drive's SDO answer in the log"
    if rated is None and dictionary is not None:
        rated, where = rated_torque(dictionary, node), dictionary.source
    if rated is None:
        rated, where = scaling.object_6076(model.axis(name).rated_torque), model.source
    if rated <= 0:
        raise ImportFailed(f"{source}: axis {name}: rated torque 0x6076 = {rated} mN m "
                           f"(from {where})")
    return rated, where


def from_frames(msgs: list, pdos: list[Pdo], nodes: dict[str, int], model: Machine,
                source: str, dictionary: od.ObjectDictionary | None = None) -> Imported:
    """The control cycles of a frame log (see the module's docstring)."""
    roles = _roles(pdos, nodes, source)
    counts: dict = {"frames": len(msgs), "syncs": 0, "pdo_short": 0, "pdo_duplicate": 0,
                    "pdo_before_first_sync": 0}
    cycles = _sync_cycles(msgs, pdos, counts, source)
    ctl = [i for i, c in enumerate(cycles) if _is_control(c, roles)]
    if len(ctl) < 2:
        raise ImportFailed(f"{source}: {len(cycles)} SYNCs but {len(ctl)} control cycles "
                           "(every drive in Operation Enabled with an RPDO after the SYNC): "
                           "not a torque-mode run, or the PDO mapping does not match the log")
    span = cycles[ctl[0]:ctl[-1] + 1]
    t = np.array([c["t"] for c in span])
    axes, quantum = {}, {}
    for name, node in nodes.items():
        axes[name] = a = _axis_cycles(span, name, roles)
        rated, where = _rated(msgs, node, name, model, dictionary, source)
        quantum[name] = scaling.quantum_nm(scaling.rated_torque_nm(rated))
        counts[f"rated_torque_mnm_{name}"] = rated
        counts[f"rated_torque_from_{name}"] = where
        counts[f"not_measured_{name}"] = int((~a.measured).sum())
        counts[f"rpdo_missing_{name}"] = sum(roles.torque[name] not in c["pdo"] for c in span)
    counts.update(cycles=len(span), first_sync=int(span[0]["index"]),
                  last_sync=int(span[-1]["index"]))
    return Imported(axes, np.array([c["index"] for c in span]), t, _period(t, source), quantum,
                    counts, list(msgs))


def _cobs(pdos: list[Pdo], tpdo: bool) -> str:
    return ", ".join(f"0x{p.cob_id:03X}" for p in pdos if p.tpdo == tpdo)


def from_csv(path: str, model: Machine) -> Imported:
    """A CSV of ``t`` and per axis ``A_counts``, ``A_torque_nm`` (module docstring)."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ImportFailed(f"{path}: cannot read: {exc}") from None
    rows = [r for r in csv.reader(text.splitlines()) if r and not r[0].lstrip().startswith("#")]
    if len(rows) < 3:
        raise ImportFailed(f"{path}: expected a header line and at least two rows")
    head = [h.strip() for h in rows[0]]
    need = ["t"] + [f"{a}_{k}" for a in model.axes for k in ("counts", "torque_nm")]
    lack = [h for h in need if h not in head]
    if lack:
        raise ImportFailed(f"{path}: no column {', '.join(lack)} (the header needs t and, per "
                           f"axis of the model, A_counts and A_torque_nm; it has "
                           f"{', '.join(head)})")
    cols = {h: head.index(h) for h in need}
    data = np.empty((len(rows) - 1, len(need)))
    for i, r in enumerate(rows[1:], start=2):
        try:
            data[i - 2] = [float(r[cols[h]]) for h in need]
        except (ValueError, IndexError):
            raise ImportFailed(f"{path}: line {i}: expected numbers in "
                               f"{', '.join(need)}") from None
    if not np.isfinite(data).all():
        bad = int(np.flatnonzero(~np.isfinite(data).all(axis=1))[0]) + 2
        raise ImportFailed(f"{path}: line {bad}: values must be finite")
    t = data[:, 0]
    if (np.diff(t) <= 0).any():
        bad = int(np.flatnonzero(np.diff(t) <= 0)[0]) + 3
        raise ImportFailed(f"{path}: line {bad}: t must increase strictly")
    period = round(float(np.median(np.diff(t))) * 1e6) * 1e-6
    axes: dict[str, AxisCycles] = {}
    quantum: dict[str, float] = {}
    stats: dict[str, Any] = {"rows": int(t.size)}
    for j, name in enumerate(model.axes):
        c, tq = data[:, 1 + 2 * j], data[:, 2 + 2 * j]
        if (c != np.round(c)).any():
            raise ImportFailed(f"{path}: {name}_counts: encoder counts must be whole numbers")
        q = scaling.quantum_nm(model.axis(name).rated_torque)
        pm = np.round(tq / q)
        stats[f"torque_rounding_rms_mnm_{name}"] = float(np.sqrt(np.mean((pm * q - tq) ** 2))
                                                         * 1e3)
        axes[name] = AxisCycles(c.astype(np.int64), np.ones(t.size, bool),
                                pm.astype(np.int64), np.zeros(t.size, np.int64))
        quantum[name] = q
    return Imported(axes, np.arange(t.size), t, period, quantum, stats)


def write(imp: Imported, model: Machine, out_dir: str, source: str, settings: dict,
          master_ids: frozenset[int] = frozenset()) -> str:
    """DIR/controller.mcap from the imported cycles; its path.  ``master_ids``: the COB-IDs
    of the frames the master sent (its RPDOs) beside NMT, SYNC and SDO requests."""
    try:
        os.makedirs(out_dir, exist_ok=True)
        f = open(os.path.join(out_dir, CONTROLLER_FILE), "wb")  # noqa: SIM115 - closed below
    except OSError as exc:
        raise ImportFailed(f"{out_dir}: cannot write there: {exc.strerror}") from None
    names = list(imp.axes)
    period_ns = round(imp.period_s * 1e9)
    t0 = imp.sync_time[0]
    start_ns = round(t0 * 1e9) if t0 > 1e9 else 0
    log_t = start_ns + np.round((imp.sync_time - t0) * 1e9).astype(np.int64)
    late = (imp.sync_time - t0) - np.arange(imp.sync_time.size) * imp.period_s
    late -= late.min()
    regular = float(np.ptp(late)) <= TIMING_RESOLUTION_S  # lockstep, or a CSV on a grid
    with f:
        mc = McapFile(f, "servohil import")
        sid: dict[str, int] = {}

        def channel(topic, schema):
            if schema.name not in sid:
                sid[schema.name] = mc.register_schema(schema.name, schemas.SCHEMA_ENCODING,
                                                      schema.definition.encode())
            return mc.register_channel(topic, schemas.MESSAGE_ENCODING, sid[schema.name])

        c_axis = [channel(f"/controller/axis/{n}", schemas.AXIS_CYCLE) for n in names]
        c_timing = channel("/controller/timing", schemas.LOOP_TIMING)
        c_event = channel("/controller/events", schemas.EVENT)
        mc.add_metadata("run", _flat({
            "run_id": f"import-{Path(source).stem}", "process": "import",
            "command_line": sys.argv, "settings": settings, "clock": "imported",
            "period_ns": period_ns, "start_ns": start_ns, "versions": versions(),
            "source": source}))
        mc.add_metadata("machine", _flat(machine_metadata(model)))
        mc.add_metadata("import", _flat(imp.stats))
        mc.add_message(c_event, int(log_t[0]), schemas.EVENT.encode(0, "import", source),
                       int(log_t[0]))
        nan = math.nan
        pack_axis = schemas.AXIS_CYCLE.struct.pack
        pack_timing = schemas.LOOP_TIMING.struct.pack
        two_pi = 2 * math.pi
        cpr = [model.axis(n).encoder_counts for n in names]
        for k in range(imp.sync_time.size):
            lt = int(log_t[k])
            bridged = False
            for i, n in enumerate(names):
                a = imp.axes[n]
                pm = int(a.permille[k])
                tq = pm * imp.quantum[n]
                ok = bool(a.measured[k])
                bridged |= not ok
                mc.add_message(c_axis[i], lt, pack_axis(
                    k, int(imp.sync_index[k]), nan, nan, int(a.counts[k]) if ok else 0,
                    int(a.counts[k]) * two_pi / cpr[i] if ok else nan, ok, nan, nan, tq, pm,
                    tq, nan, nan, nan, int(a.statusword[k])), lt)
            period_us = (imp.sync_time[k] - imp.sync_time[k - 1]) * 1e6 if k else nan
            mc.add_message(c_timing, lt, pack_timing(
                k, int(imp.sync_index[k]), nan if regular else late[k] * 1e6, period_us, nan,
                bridged), lt)
            if k % 2000 == 1999:
                mc.flush()
        if imp.frames:
            c_tx = channel("/can/tx", schemas.CAN_FRAME)
            c_rx = channel("/can/rx", schemas.CAN_FRAME)
            tx_ids = set(MASTER_SENDS) | master_ids
            for j, m in enumerate(imp.frames):
                cob = m.arbitration_id
                tx = cob in tx_ids or frames.SDO_REQUEST_BASE <= cob < frames.HEARTBEAT_BASE
                ts = round(float(m.timestamp) * 1e9) if m.timestamp > 1e9 else int(log_t[0])
                mc.add_message(c_tx if tx else c_rx, ts, message_payload(m), ts,
                               sequence=j)
                if j % 20000 == 19999:
                    mc.flush()
        mc.finish()
    return os.path.join(out_dir, CONTROLLER_FILE)


def _flat(d: dict) -> dict[str, str]:
    return {k: v if isinstance(v, str) else json.dumps(v, sort_keys=True) for k, v in d.items()}


def import_log(path: str, model: Machine, out_dir: str, eds: str | None = None,
               tpdo: list[str] | None = None, rpdo: list[str] | None = None) -> dict:
    """Read ``path`` (a CAN log or a CSV), write ``out_dir``/controller.mcap; a summary."""
    if not os.path.isfile(path):
        raise ImportFailed(f"{path}: no such file")
    nodes = {name: a.node_id for name, a in model.axes.items()}
    settings = {"file": path, "eds": eds, "tpdo": tpdo or [], "rpdo": rpdo or [],
                "model": model.source}
    master_ids: frozenset[int] = frozenset()
    if path.lower().endswith(".csv"):
        if eds or tpdo or rpdo:
            raise ImportFailed(f"{path}: a CSV of signals has no PDOs: drop --eds/--tpdo/--rpdo")
        imp = from_csv(path, model)
    else:
        msgs = _read_frames(path)
        d = od.load_od(eds) if eds else None
        pdos = [p for node in nodes.values() for p in eds_pdos(d, node)] if d else []
        catalogue = d or od.load_od()
        given = [parse_pdo(s, True, catalogue) for s in tpdo or []] + \
                [parse_pdo(s, False, catalogue) for s in rpdo or []]
        if not pdos and not given:
            raise ImportFailed(f"{path}: say how the PDOs are mapped: --eds FILE (the drives' "
                               "EDS or DCF) or --tpdo COBID:OBJ,... and --rpdo COBID:OBJ,...")
        cobs = {p.cob_id for p in given}
        pdos = [p for p in pdos if p.cob_id not in cobs] + given
        master_ids = frozenset(p.cob_id for p in pdos if not p.tpdo)
        imp = from_frames(msgs, pdos, nodes, model, path, d)
    file = write(imp, model, out_dir, path, settings, master_ids)
    return {"file": file, "cycles": int(imp.sync_time.size), "period_s": imp.period_s,
            "duration_s": float(imp.sync_time.size * imp.period_s), "source": path,
            "stats": imp.stats}
