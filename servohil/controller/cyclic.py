"""The cyclic phase of the master: SYNC, TPDOs in, control law, RPDOs out, every 1 ms.

Per cycle k: SYNC goes out; each drive answers with TPDO1 (statusword, position latched
at this SYNC); as each TPDO comes in, that axis' control law computes the torque for
cycle k + 1 (delay 1: the drive applies an RPDO at the next SYNC) and its RPDO1 goes
out, carrying controlword and target torque in per-mille of the drive's 0x6076; an axis
whose drive has not answered when the wait is over is bridged.  Serving each axis on
arrival overlaps one axis' computation with the other drive's answer.

Clocks: ``realtime`` sends SYNC k at t0 + k·Ts (wait on the bus, then spin the last few
hundred µs; GC disabled in the loop; SCHED_FIFO where permitted; t0 half a millisecond
off the kernel tick's grid, `realtime.off_tick`); ``lockstep`` sends
the next SYNC as soon as every TPDO of the cycle is in and the RPDOs are out, so runs
go faster than real time and the emulator's plant advances exactly one period per SYNC.
Lockstep polls for the TPDOs for up to `LOCKSTEP_SPIN_S` before it blocks (a woken
process is slow here), except while the recording's writer lags (`Recorder.lags`).

Before the control cycles, the same SYNC schedule walks every drive to Operation
Enabled through the controlword in RPDO1 (CiA 402 6.3: fault reset on a rising bit 7,
shutdown, switch on, enable operation), with zero torque; SYNC therefore runs from the
moment the drives are operational, as their SYNC watchdog expects.

A TPDO counts for cycle k only if it arrived after SYNC k went out (realtime: by the bus's
receive timestamp, where it is on the wall clock); an earlier one answered a previous SYNC
late and is counted as late, never taken for a fresh position.

An isolated missing TPDO is bridged with the observer's own prediction (counted);
``max_missing`` in a row, a drive leaving Operation Enabled, an unexpected boot-up, an
EMCY other than the informational ones (error reset, PDO length), or a position outside
the model's safety limits (following error, position window) ends the loop with a
reason; the caller then stops the drives safely.
"""

from __future__ import annotations

import gc
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np

from servohil import realtime as realtime_sched
from servohil.controller.busio import MasterPort
from servohil.controller.law import AxisLaw
from servohil.controller.master import Drive
from servohil.protocol import cia402, frames
from servohil.protocol import objects as obj
from servohil.protocol.bus import LOCKSTEP_SPIN_S

SPIN_S = 3e-4  # wait on the bus until this long before a SYNC, then spin
LOCKSTEP_TPDO_TIMEOUT_S = 0.5
MAX_MISSING = 10  # cycles without a drive's TPDO before a safe stop (issue: within 10)
# EMCYs after which the drive goes on: error reset, and "PDO not processed" (the drive
# dropped one malformed PDO, CiA 301 7.2.7.1); any other EMCY ends the run
NOT_FATAL_EMCY = frozenset({0x0000, 0x8210, 0x8220})


@dataclass
class Record:
    """Everything the loop measured, one row per cycle."""

    n: int
    axes: tuple[str, ...]
    counts: np.ndarray = field(init=False)
    command_permille: np.ndarray = field(init=False)
    fhat: np.ndarray = field(init=False)
    statusword: np.ndarray = field(init=False)
    bridged: np.ndarray = field(init=False)
    sync_time: np.ndarray = field(init=False)  # perf_counter at SYNC send [s]
    scheduled: np.ndarray = field(init=False)
    compute_s: np.ndarray = field(init=False)  # per cycle: each axis' TPDO in -> RPDO out
    cycles: int = 0
    stop_reason: str | None = None
    interrupted: str | None = None  # what asked the loop to stop (a signal's name)
    late_tpdo: int = 0
    enabled: list[bool] = field(init=False)  # per drive: its last TPDO said Operation Enabled

    def __post_init__(self) -> None:
        self.enabled = [False] * len(self.axes)
        shape = (self.n, len(self.axes))
        self.counts = np.zeros(shape, dtype=np.int64)
        self.command_permille = np.zeros(shape, dtype=np.int64)
        self.fhat = np.zeros(shape)
        self.statusword = np.zeros(shape, dtype=np.int64)
        self.bridged = np.zeros(shape, dtype=bool)
        self.sync_time = np.zeros(self.n)
        self.scheduled = np.zeros(self.n)
        self.compute_s = np.zeros(self.n)
        # np.zeros maps pages lazily: write them now, so the loop takes no page faults
        # (and the process's memory does not grow through the run as the record fills)
        for a in (self.counts, self.command_permille, self.fhat, self.statusword,
                  self.bridged, self.sync_time, self.scheduled, self.compute_s):
            a.fill(0)

    def timing(self, ts: float, realtime: bool) -> dict:
        """period_error_us, compute_us (p50/p99/p99.9/max), missed cycles and their indices."""
        n = self.cycles
        if n == 0:
            return {}
        comp = self.compute_s[:n] * 1e6
        if realtime:
            err = (self.sync_time[:n] - self.scheduled[:n]) * 1e6
        else:
            err = np.abs(np.diff(self.sync_time[:n])) * 1e6 if n > 1 else np.zeros(1)
        missed = np.flatnonzero((err > 0.5 * ts * 1e6) if realtime else np.zeros(n, bool))
        missed = np.union1d(missed, np.flatnonzero(self.bridged[:n].any(axis=1)))
        wall = self.sync_time[n - 1] - self.sync_time[0] if n > 1 else 0.0

        def pct(a):
            return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
                    "p99_9": float(np.percentile(a, 99.9)), "max": float(np.max(a))}

        return {"clock": "realtime" if realtime else "lockstep",
                ("period_error_us" if realtime else "period_us"): pct(err),
                "compute_us": pct(comp), "cycles": n, "missed_cycles": int(missed.size),
                "missed_cycle_indices": missed[:1000].tolist(),
                "wall_s": float(wall), "speed_vs_realtime": float((n - 1) * ts / wall)
                if wall > 0 else None}


_TOWARD_ENABLED = {
    cia402.State.NOT_READY_TO_SWITCH_ON: cia402.DISABLE_VOLTAGE,  # wait for it
    cia402.State.SWITCH_ON_DISABLED: cia402.SHUTDOWN,
    cia402.State.READY_TO_SWITCH_ON: cia402.SWITCH_ON,
    cia402.State.SWITCHED_ON: cia402.ENABLE_OPERATION,
    cia402.State.OPERATION_ENABLED: cia402.ENABLE_OPERATION,
    cia402.State.QUICK_STOP_ACTIVE: cia402.DISABLE_VOLTAGE,
    cia402.State.FAULT_REACTION_ACTIVE: cia402.DISABLE_VOLTAGE,
}


def next_controlword(state: cia402.State, previous: int) -> int:
    """The controlword that moves a drive one step toward Operation Enabled."""
    if state == cia402.State.FAULT:  # fault reset acts on the rising edge of bit 7
        return cia402.DISABLE_VOLTAGE if previous & cia402.FAULT_RESET else cia402.FAULT_RESET
    return _TOWARD_ENABLED[state]


class _Cycle:
    """The SYNC schedule and the TPDO collection shared by the enable and control phases."""

    def __init__(self, port: MasterPort, drives: list[Drive], ts: float, realtime: bool,
                 log=None):
        self.port, self.drives, self.ts, self.realtime = port, drives, ts, realtime
        self.log = log
        self.by_cob = {d.tpdo.cob_id: i for i, d in enumerate(drives)}
        self.sync = frames.encode_sync()
        self.t0 = realtime_sched.off_tick(time.perf_counter() + 2 * ts)
        self.slot = 0
        self.wait = 0.9 * ts if realtime else LOCKSTEP_TPDO_TIMEOUT_S
        self.spin = 0.0 if realtime else LOCKSTEP_SPIN_S
        self.recorder = getattr(log, "rec", None)  # while it lags, no polling
        self.late_tpdo = 0
        self.missed_last = False
        self._wall = self._t_sync = 0.0  # of the last SYNC sent
        self._got: set[int] = set()  # the drives that answered it

    def sync_and_collect(self) -> tuple[float, float, dict[int, dict]]:
        """(scheduled, sent) times of this cycle's SYNC and the TPDOs that answered it."""
        scheduled, t_sync = self.send_sync()
        return scheduled, t_sync, dict(self.answers())

    def send_sync(self) -> tuple[float, float]:
        """SYNC of the next slot (realtime: at its time): (scheduled, sent) times."""
        scheduled = self.t0 + self.slot * self.ts
        self.slot += 1
        if self.realtime:
            self._idle_until(scheduled)
        elif self.missed_last:
            self.late_tpdo += self.port.drain()
        self._wall = time.time()
        self._t_sync = time.perf_counter()
        self._got = set()
        self.port.send(self.sync)
        return scheduled, self._t_sync

    def answers(self) -> Iterator[tuple[int, dict]]:
        """(drive index, TPDO fields) of each drive that answers this SYNC, as they come in,
        until every drive has or the wait is over (`silent` names the others)."""
        got, wall = self._got, self._wall
        end = self._t_sync + self.wait
        self.missed_last = True
        while len(got) < len(self.drives):
            left = end - time.perf_counter()
            if left <= 0:
                return
            lags = self.recorder is not None and self.recorder.lags
            msg = self.port.recv(left, spin=0.0 if lags else self.spin)
            if msg is None:
                return
            i = self.by_cob.get(msg.arbitration_id)
            if i is None or i in got:
                continue
            if self.realtime and 0.0 < wall - msg.timestamp < 1.0:
                self.late_tpdo += 1  # received before this SYNC went out: a late answer
                if self.log is not None:
                    self.log.event(msg.arbitration_id & 0x7F, "tpdo_late",
                                   "received before the SYNC went out", self.port.syncs)
                continue
            try:
                fields = self.drives[i].tpdo.decode(msg)
            except frames.FrameError as exc:
                self.port.bad[f"tpdo1: {exc}"] += 1
                continue
            got.add(i)
            if len(got) == len(self.drives):
                self.missed_last = False
            yield i, fields

    def silent(self) -> list[int]:
        """The drives that have not answered this cycle's SYNC (so far)."""
        return [i for i in range(len(self.drives)) if i not in self._got]

    def each_drive(self) -> Iterator[tuple[int, dict | None]]:
        """`answers` as they come in, then (index, None) for each drive still `silent` once
        the wait is over: every drive once per cycle, the answering ones first."""
        yield from self.answers()
        for i in self.silent():
            yield i, None

    def _idle_until(self, t: float) -> None:
        """Book-keep frames while waiting (a TPDO now is a late answer), then spin to t."""
        while (left := t - time.perf_counter() - SPIN_S) > 0:
            msg = self.port.recv(left)
            if msg is not None and msg.arbitration_id in self.by_cob:
                self.late_tpdo += 1
        while time.perf_counter() < t:
            pass

    def rpdo(self, i: int, controlword: int, permille: int) -> None:
        self.port.send(self.drives[i].rpdo.encode({obj.CONTROLWORD: controlword,
                                                   obj.TARGET_TORQUE: permille}))


def _enable(cyc: _Cycle, timeout: float, enabled: list[bool],
            stop_requested: Callable[[], str | None] = lambda: None) -> str | None:
    """Walk every drive to Operation Enabled through RPDO controlwords (zero torque); a
    reason on failure.  ``enabled`` follows what the TPDOs say.

    A stop requested meanwhile ends the walk at once (None: the caller sees the request).
    """
    previous = [cia402.DISABLE_VOLTAGE] * len(cyc.drives)
    states = [cia402.State.NOT_READY_TO_SWITCH_ON] * len(cyc.drives)
    for _ in range(max(1, round(timeout / cyc.ts))):
        if stop_requested():
            return None
        _sched, _sent, got = cyc.sync_and_collect()
        for i, fields in got.items():
            states[i] = cia402.state_from_statusword(fields[obj.STATUSWORD])
            enabled[i] = states[i] == cia402.State.OPERATION_ENABLED
        if all(s == cia402.State.OPERATION_ENABLED for s in states):
            return None
        for i, s in enumerate(states):
            previous[i] = next_controlword(s, previous[i])
            cyc.rpdo(i, previous[i], 0)
    stuck = {d.node_id: s.value for d, s in zip(cyc.drives, states, strict=True)
             if s != cia402.State.OPERATION_ENABLED}
    return f"drive(s) did not reach Operation Enabled within {timeout:g} s: {stuck}"


def run(port: MasterPort, drives: list[Drive], laws: list[AxisLaw], n: int, ts: float,
        realtime: bool, max_missing: int = MAX_MISSING, enable_timeout: float = 2.0,
        reference: np.ndarray | None = None,
        log=None, stop_requested: Callable[[], str | None] = lambda: None) -> Record:
    """The enable phase and ``n`` control cycles.  ``log`` (a recorder with ``put`` and
    ``kick``) gets one small tuple per cycle and a kick once the cycle's RPDOs are out.
    ``stop_requested`` (e.g. a signal came) is asked before every cycle, the enable
    phase's included; when it names a reason the loop ends there (`Record.interrupted`)
    and sends nothing more: the caller stops the drives."""
    rec = Record(n=n, axes=tuple(d.axis for d in drives))
    quanta = [d.torque_quantum for d in drives]
    two_pi = 2.0 * math.pi
    missing_run = [0] * len(drives)
    if realtime:
        realtime_sched.fifo()
    gc.disable()  # the caller has collected and frozen the heap before arming any watchdog
    cyc = _Cycle(port, drives, ts, realtime, log)

    def axis(k: int, i: int, fields: dict | None, logged: list) -> str | None:
        """Cycle k of drive i from its TPDO (None: bridged): RPDO out; a stop reason."""
        d, law = drives[i], laws[i]
        if fields is None:
            missing_run[i] += 1
            rec.bridged[k, i] = True
            if missing_run[i] >= max_missing:
                return (f"node {d.node_id}: no TPDO for {max_missing} cycles in a row "
                        "(drive or emulator gone?)")
            theta = float(law.xhat[0])  # bridge: the observer's own prediction
        else:
            missing_run[i] = 0
            sw = fields[obj.STATUSWORD]
            rec.statusword[k, i] = sw
            state = cia402.state_from_statusword(sw)
            rec.enabled[i] = state == cia402.State.OPERATION_ENABLED
            if not rec.enabled[i]:
                return (f"node {d.node_id}: drive left Operation Enabled "
                        f"({state.value}, statusword 0x{sw:04X})")
            counts = fields[obj.POSITION_ACTUAL]
            rec.counts[k, i] = counts
            theta = counts * two_pi / d.counts_per_rev
            limit = _safety_breach(law.axis.safety, theta,
                                   None if reference is None else reference[k, i])
            if limit:
                return f"node {d.node_id}: {limit}"
        torque = law.step(theta, k)
        permille = round(torque / quanta[i])
        rec.command_permille[k, i] = permille
        rec.fhat[k, i] = law.out[1]
        cyc.rpdo(i, cia402.ENABLE_OPERATION, permille)
        if log is not None:
            logged[i] = ((0, False, permille, *law.out.tolist(), 0) if fields is None
                         else (counts, True, permille, *law.out.tolist(), sw))
        return None

    try:
        rec.stop_reason = _enable(cyc, enable_timeout, rec.enabled, stop_requested)
        emcy_seen = len(port.emcy)
        port.bootups.clear()  # from here on a boot-up means a drive reset itself
        for k in range(n if rec.stop_reason is None else 0):
            if (why := stop_requested()) is not None:
                rec.interrupted = why
                break
            scheduled, t_sync = cyc.send_sync()
            rec.sync_time[k], rec.scheduled[k] = t_sync, scheduled
            logged: list = [None] * len(drives)
            compute = 0.0
            for i, fields in cyc.each_drive():  # each axis as its TPDO is in, then bridged
                t_rx = time.perf_counter()
                rec.stop_reason = axis(k, i, fields, logged)
                compute += time.perf_counter() - t_rx
                if rec.stop_reason:
                    break
            rec.compute_s[k] = compute
            rec.cycles = k + 1
            if log is not None and None not in logged:
                log.put(("cycle", k, port.syncs, t_sync, scheduled, rec.compute_s[k],
                         tuple(logged)))
                log.kick()
            if rec.stop_reason is None and port.bootups:
                rec.stop_reason = (f"node(s) {sorted(port.bootups)}: unexpected boot-up "
                                   "(the drive reset itself)")
            while rec.stop_reason is None and len(port.emcy) > emcy_seen:
                _t, node, code = port.emcy[emcy_seen]
                emcy_seen += 1
                if code not in NOT_FATAL_EMCY:
                    rec.stop_reason = f"node {node}: EMCY 0x{code:04X}"
            if rec.stop_reason:
                break
    finally:
        gc.enable()
        rec.late_tpdo = cyc.late_tpdo
    return rec


def _safety_breach(safety, theta: float, ref: float | None) -> str | None:
    """The model file's safety limits (plant.machine.Safety): which one θ breaks, if any."""
    if not safety.position_min <= theta <= safety.position_max:
        return (f"position {theta:.4f} rad outside the window [{safety.position_min:g}, "
                f"{safety.position_max:g}] rad")
    if ref is not None and abs(ref - theta) > safety.following_error:
        return (f"following error {abs(ref - theta):.4f} rad > {safety.following_error:g} rad")
    return None


def zero_torque(port: MasterPort, drives: list[Drive]) -> None:
    """One more cycle with zero torque, so the drives stop pushing before they disable.

    Its controlword is Enable Operation: give it only to drives in Operation Enabled
    (`Record.enabled`); to one still in the enable sequence it would be a step forward.
    """
    for d in drives:
        port.send(d.rpdo.encode({obj.CONTROLWORD: cia402.ENABLE_OPERATION,
                                 obj.TARGET_TORQUE: 0}))
    port.send(frames.encode_sync())
