"""controller.mcap: what the master sent and heard, and every cycle of its loop.

Channels (schemas in `schemas`):

- ``/can/tx``, ``/can/rx`` (CanFrame): every frame sent; every frame received except
  the echoes of our own (on a multicast bus every process hears itself; frames with
  the COB-IDs this master produces are counted as echoes, not logged);
- ``/controller/axis/<x|y>`` (AxisCycle): reference, position, observer estimates,
  torque command, tracking error, statusword, per cycle;
- ``/controller/contour`` (ContourCycle): contour error per cycle (two axes);
- ``/controller/timing`` (LoopTiming): SYNC period error, period, compute time;
- ``/controller/events`` (Event): start, drive identity, NMT commands and states,
  CiA 402 states (from the statusword), EMCY, stop and its reason;
- metadata ``run``, ``machine`` (the model), ``summary`` (the figures printed).

The loop hands over tuples (`frame`) and its cycles (`cycle`: the record's row, named or
copied); the translation into messages and derived events, and the cycles' messages in
batches (`CYCLE_BATCH`, `CYCLE_BATCH_HERE`; numpy; the contour error against the
reference path's k-d tree), all run where the recording translates (`writer`): in the
writer process, which holds its own copy of this object, or in lockstep in the loop
itself while it waits.  State set after the writer started goes through
`Recorder.update`, in order with the items.
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Callable, Iterable, Sequence
from typing import Any, NamedTuple

import can
import numpy as np

from servohil.controller.contour import ContourPath
from servohil.controller.inspection import Drive
from servohil.controller.record import DTYPES, Record
from servohil.plant.machine import Machine
from servohil.protocol import cia402, frames
from servohil.protocol import objects as obj
from servohil.protocol.pdo import PdoLayout
from servohil.telemetry import schemas
from servohil.telemetry.common import (
    TimeBase,
    bus_time_ns,
    frame_message,
    frame_record,
    open_recorder,
)
from servohil.telemetry.mcap_file import Block
from servohil.telemetry.writer import Message

_pack_frame = schemas.CAN_FRAME.struct.pack  # a frame's fields (`common.message_payload`)
CYCLE_BATCH = 100
"""Cycles translated together (`ControllerLog._cycle_batch`) by a writer process: a numpy
pass per channel instead of a struct call per message."""
CYCLE_BATCH_HERE = 500
"""... by the loop itself (lockstep), in one of its waits: a batch costs mostly a fixed
part (some 60 numpy calls), which this spreads over five times the cycles.  A kill loses
the cycles of the batch not yet full, under half a second of simulated time (the
frames are kept)."""


class ControllerLog:
    """The recorder of `servohil control` (a `controller.recorder.SessionRecorder`);
    hooks: `frame`, `cycle`, `event`."""

    def __init__(self, path: str, run_id: str, args: argparse.Namespace, model: Machine,
                 names: list[str],
                 reference_rad: np.ndarray, time_base: TimeBase) -> None:
        self.tb = time_base
        self.names = names
        self.ref = reference_rad  # (n, len(names)) rad, the reference at k * Ts
        self.model = model
        self.rec, self.c_tx, self.c_rx = open_recorder(
            path, "controller", self._translate, run_id, args, model, time_base,
            counts=lambda: {"echoes_not_logged": self.echoes}, end_item=("end",))
        ch = self.rec.channel
        self.c_axis = [ch(f"/controller/axis/{n}", schemas.AXIS_CYCLE) for n in names]
        self.c_timing = ch("/controller/timing", schemas.LOOP_TIMING)
        self.c_event = ch("/controller/events", schemas.EVENT)
        self.c_contour = None
        self.contour = None
        if set(names) == {"x", "y"}:
            self.c_contour = ch("/controller/contour", schemas.CONTOUR)
            rs = [model.axis(n).screw_constant for n in names]
            self.contour = ContourPath(np.column_stack([reference_rad[:, i] * rs[i]
                                                        for i in range(len(names))]))
            if self.contour.tree is not None:  # its kernel loaded now, not in the loop's
                # first batch (a lockstep loop translates there: ~6 ms of one cycle)
                self.contour.distance(self.contour.path[:1])
        self._pending: list[tuple] = []  # cycle items not translated yet
        self._batch_scaling: tuple[list, list] = ([], [])  # (cpr, quantum) they were made with
        self.cpr = [model.axis(n).encoder_counts for n in names]
        self.quantum = [0.0] * len(names)
        self.tpdo: dict[int, tuple[int, PdoLayout]] = {}  # cob -> (node, layout)
        self.echo_ids: frozenset[int] = frozenset()
        self.echoes = 0
        self._sw: dict[int, cia402.State] = {}
        self._sw_last: dict[int, tuple[PdoLayout, slice | None, bytes, int]] = {}
        """cob -> its layout, the statusword's bytes in it, those of the last TPDO decoded,
        the layout's length"""
        self._nmt: dict[int, int] = {}
        self._last_sync: float | None = None
        self.put = self.rec.put
        self._here = self.rec.encode_here
        self.frame: Callable[[tuple], None] = self.rec.append if self._here else self._to_writer
        """The bus port's hook: (direction, t, syncs, can.Message) → the recorder.  Where
        the loop translates itself (lockstep) the item goes as it is, appended to the items
        in one builtin call (`Recorder.append`; the cycle's put and the kick send), the
        frame copied only when translated, off the loop's path (no frame changes once it
        has passed); to a writer process as a `FrameRecord`, which pickles ~10x faster."""
        self.kick = self.rec.kick
        self.idle = self.rec.idle_work
        self.rec.start()

    @property
    def reads_rows(self) -> bool:
        """`LoopRecorder.reads_rows`: where the loop translates (lockstep)."""
        return self._here

    @property
    def lags(self) -> bool:
        """The writer process has fallen behind (`Recorder.lags`)."""
        return self.rec.lags

    # --- set-up from the main thread ----------------------------------------------------

    def drives(self, drives: list[Drive], node_ids: Iterable[int]) -> None:
        """After inspection: scaling and PDO layouts (for derived events and torque)."""
        self.rec.update(  # signed by the axis' polarity: counts and per mille are the drive's
            quantum=[d.polarity * d.torque_quantum for d in drives],
            cpr=[d.polarity * (d.counts_per_rev or c) for d, c in zip(drives, self.cpr,
                                                                    strict=True)],
            tpdo={d.tpdo.cob_id: (d.node_id, d.tpdo) for d in drives if d.tpdo is not None})
        for d in drives:
            self.event(d.node_id, "drive", d.as_dict())

    def echoes_of(self, cob_ids: Iterable[int]) -> None:
        """COB-IDs this master produces (`MasterPort.own`): on a multicast bus whatever of
        them passes the kernel's echo filter is an echo, counted, not logged."""
        self.rec.update(echo_ids=frozenset(cob_ids))

    def _to_writer(self, item: tuple) -> None:
        """`frame` where a writer process translates."""
        self.put((item[0], item[1], item[2], frame_record(item[3])))

    def event(self, node: int, name: str, detail: object = "", syncs: int = 0) -> None:
        self.put(("event", time.perf_counter(), syncs, node, name, str(detail)))

    def cycle(self, record: Record, k: int) -> None:
        """`LoopRecorder.cycle`: where the loop translates itself (lockstep) the item names
        the record, whose rows the batch reads in one numpy pass; to a writer process the
        row's values go (`_row`)."""
        if self._here:
            self.put(("cycle", k, record))
        else:
            self.put(("cycle", k, *_row(record, k)))

    def close(self, summary: dict | None) -> dict:
        """Finish the file; the recording's own counts (messages, drops, echoes)."""
        return self.rec.close(summary)

    # --- the translation (writer process, or the lockstep loop while it waits) ---------

    def _translate(self, item: tuple[Any, ...]) -> Sequence[Message | Block]:
        kind = item[0]
        if kind == "tx" or kind == "rx":
            return self._frame(item)
        if kind == "cycle":
            return self._cycle(item)
        if kind == "event":
            _, t, syncs, node, name, detail = item
            return [(self.c_event, self.tb.at(t, syncs), 0,
                     schemas.EVENT.encode(node, name, detail))]
        if kind == "end":
            return self._cycle_batch()
        return ()

    def _frame(self, item: tuple[Any, ...]) -> Sequence[Message]:
        direction, t, syncs, r = item
        if type(r) is tuple:  # a FrameRecord, from the loop's process
            cob, rtr, ext, err, dlc, data, stamp = r
        else:  # the can.Message itself (lockstep: translated where it was put)
            cob, rtr, ext, err = (r.arbitration_id, r.is_remote_frame, r.is_extended_id,
                                  r.is_error_frame)
            dlc, data, stamp = r.dlc, r.data, r.timestamp
        tb = self.tb
        lt = tb.at(t, syncs)
        rx = direction == "rx"
        if rx and cob in self.echo_ids:
            self.echoes += 1
            return ()
        out = [(self.c_rx if rx else self.c_tx, lt,
                lt if tb.lockstep else bus_time_ns(stamp, lt),
                _pack_frame(cob, rtr, ext, err, dlc, data))]
        if not rx and cob != frames.NMT_COB_ID:
            return out  # of what the master sends, only NMT makes an event
        if rx and not (rtr or ext or err) and self._same_statusword(cob, data):
            return out
        ev = self._frame_event(direction, frame_message((cob, rtr, ext, err, dlc, bytes(data),
                                                         stamp)))
        if ev is not None:
            out.append((self.c_event, lt, lt, schemas.EVENT.encode(*ev)))
        return out

    def _same_statusword(self, cob: int, data: bytes | bytearray) -> bool:
        """A well-formed TPDO whose statusword bytes are those of the last one taken
        (which then made its state known): it cannot change the state."""
        if cob not in self.tpdo:
            return False
        layout = self.tpdo[cob][1]
        last = self._sw_last.get(cob)
        if last is None or last[0] is not layout:
            last = (layout, layout.span(obj.STATUSWORD), b"", layout.length)
        span = last[1]
        if span is None or len(data) != last[3]:
            return False
        if last[2] == data[span]:
            return True
        self._sw_last[cob] = (layout, span, bytes(data[span]), last[3])
        return False

    def _frame_event(self, direction: str, msg: can.Message) -> tuple[int, str, str] | None:
        """An event derived from a frame: NMT command, NMT state, CiA 402 state, EMCY."""
        cob = msg.arbitration_id
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            return None
        try:
            if direction == "tx":
                if cob == frames.NMT_COB_ID:
                    req = frames.decode_nmt(msg)
                    return (req.node_id, "nmt_command", req.command.name.lower())
                return None
            if cob in self.tpdo:
                node, layout = self.tpdo[cob]
                state = cia402.state_from_statusword(int(layout.decode(msg)[obj.STATUSWORD]))
                if self._sw.get(node) != state:
                    old = self._sw.get(node)
                    self._sw[node] = state
                    return (node, "cia402", f"{old.value if old else '?'} -> {state.value}")
            elif cob & 0x780 == frames.HEARTBEAT_BASE and cob != frames.HEARTBEAT_BASE:
                hb = frames.decode_heartbeat(msg)
                nmt_state = int(hb.state)
                if self._nmt.get(hb.node_id) != nmt_state:
                    old_nmt = self._nmt.get(hb.node_id)
                    self._nmt[hb.node_id] = nmt_state
                    return (hb.node_id, "nmt", f"{_nmt_label(old_nmt)} -> "
                            f"{_nmt_label(nmt_state)}")
            elif cob & 0x780 == 0x080 and cob != frames.SYNC_COB_ID:
                code = int.from_bytes(bytes(msg.data[:2]), "little")
                return (cob & 0x7F, "emcy", f"0x{code:04X}")
        except (frames.FrameError, KeyError, ValueError, TypeError):
            return None
        return None

    def _cycle(self, item: tuple[Any, ...]) -> list[Message | Block]:
        """A cycle joins the batch; a full batch (or one made with other scaling, set by
        `update` since) becomes its messages."""
        out: list[Message | Block] = []
        if self._pending and (self._batch_scaling[0] is not self.cpr
                              or self._batch_scaling[1] is not self.quantum):
            out = self._cycle_batch()
        if not self._pending:
            self._batch_scaling = (self.cpr, self.quantum)
        self._pending.append(item)
        if len(self._pending) >= (CYCLE_BATCH_HERE if self._here else CYCLE_BATCH):
            out += self._cycle_batch()
        return out

    def _cycle_batch(self) -> list[Message | Block]:
        """The batch's cycles as blocks (numpy, one per channel): each axis' AxisCycle,
        LoopTiming, ContourCycle.  The same values, op for op, as one cycle at a time."""
        if not self._pending:
            return []
        rows, self._pending = self._pending, []
        cpr, quantum = self._batch_scaling
        n, n_axes = len(rows), len(self.names)
        k = np.array([r[1] for r in rows], dtype=np.int64)
        c = _columns(rows, k)
        syncs, t_sync, scheduled, compute_s = c.syncs, c.sync_time, c.scheduled, c.compute_s
        lt = self.tb.at_many(t_sync, syncs)
        inside = k < len(self.ref)
        refs = np.full((n, n_axes), np.nan)
        refs[inside] = self.ref[k[inside]]
        out: list[Message | Block] = []
        measured_xy = []
        bridged = np.zeros(n, bool)
        for i in range(n_axes):
            counts, permille, sw = c.counts[:, i], c.command_permille[:, i], c.statusword[:, i]
            command, fhat, th, om, z = c.law_out[:, i, :].T
            measured = ~c.bridged[:, i]
            ref = refs[:, i]
            ref_counts = ref * cpr[i] / math.tau
            p = np.empty(n, schemas.AXIS_CYCLE.dtype)
            p["cycle"], p["sync_index"] = k, syncs - 1
            p["reference_rad"], p["reference_counts"] = ref, ref_counts
            p["position_counts"] = np.where(measured, counts, 0)
            p["position_rad"] = np.where(measured, counts * math.tau / cpr[i], np.nan)
            p["measured"] = measured
            p["velocity_hat_rad_s"], p["theta_hat_rad"] = om, th
            p["command_nm"], p["command_permille"] = command, permille
            p["command_torque_nm"] = permille * quantum[i]
            p["friction_hat_n"], p["bristle_hat_m"] = fhat, z
            p["error_counts"] = np.where(measured, ref_counts - counts, np.nan)
            p["statusword"] = sw
            out.append(Block(self.c_axis[i], lt, p))
            bridged |= ~measured
            measured_xy.append(np.where(measured, counts, np.nan))
        last = np.nan if self._last_sync is None else self._last_sync
        self._last_sync = float(t_sync[-1])
        timing = np.empty(n, schemas.LOOP_TIMING.dtype)
        timing["cycle"], timing["sync_index"] = k, syncs - 1
        timing["period_error_us"] = (np.nan if self.tb.lockstep
                                     else (t_sync - scheduled) * 1e6)
        timing["period_us"] = np.diff(t_sync, prepend=last) * 1e6
        timing["compute_us"] = compute_s * 1e6
        timing["bridged"] = bridged
        out.append(Block(self.c_timing, lt, timing))
        if self.contour is not None and self.c_contour is not None:
            out.append(self._contour(self.contour, self.c_contour, k, lt, measured_xy, cpr))
        return out

    def _contour(self, path: ContourPath, channel: int, k: np.ndarray, lt: np.ndarray,
                 measured: list[np.ndarray], cpr: Sequence[int]) -> Block:
        to_m = np.array([self.model.axis(n).screw_constant * math.tau / cpr[i]
                         for i, n in enumerate(self.names)])
        pts = np.column_stack(measured[:2]) * to_m
        d = np.full(len(k), np.nan)
        ok = np.isfinite(pts).all(axis=1)
        if ok.any():
            d[ok] = path.distance(pts[ok])
        payloads = np.empty(len(k), schemas.CONTOUR.dtype)
        payloads["cycle"], payloads["contour_um"] = k, d * 1e6
        payloads["contour_counts"] = d / to_m[0]
        return Block(channel, lt, payloads)


def _row(record: Record, k: int) -> tuple:
    """Cycle k of ``record``, as Python values (for a writer process): `_Columns`' fields
    after ``k``, each axis' as a list."""
    kept = k % record.kept
    return (int(record.syncs[kept]), float(record.sync_time[k]), float(record.scheduled[k]),
            float(record.compute_s[k]), record.counts[k].tolist(), record.bridged[k].tolist(),
            record.command_permille[k].tolist(), record.law_out[kept].tolist(),
            record.statusword[k].tolist())


class _Columns(NamedTuple):
    """A batch's cycles, column by column, in the dtypes of `record.Record`."""

    syncs: np.ndarray
    sync_time: np.ndarray
    scheduled: np.ndarray
    compute_s: np.ndarray
    counts: np.ndarray  # (n, axes)
    bridged: np.ndarray
    command_permille: np.ndarray
    law_out: np.ndarray  # (n, axes, 5)
    statusword: np.ndarray


def _columns(rows: list[tuple], k: np.ndarray) -> _Columns:
    """The columns of cycles ``k``: read from the loop's record where every item names the
    same one (``("cycle", k, record)``), else from the items' values (`_row`); exact
    either way (the same numbers in the same dtypes)."""
    record = rows[0][2] if len(rows[0]) == 3 else None
    if record is not None and all(len(r) == 3 and r[2] is record for r in rows):
        return _Columns(*(getattr(record, f)[k] for f in _Columns._fields))
    values = [r[2:] if len(r) > 3 else _row(r[2], r[1]) for r in rows]
    return _Columns(*(np.array([v[j] for v in values], dtype=DTYPES[f])
                      for j, f in enumerate(_Columns._fields)))


def _nmt_label(state: int | None) -> str:
    """An NMT state byte as CiA 301 names it (hex if it is none of them; ? if unknown)."""
    if state is None:
        return "?"
    try:
        return frames.NmtState(state).label
    except ValueError:
        return hex(state)
