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
process is slow here), except while the recording's writer lags (`Recorder.lags`) or
polling does not pay (`protocol.bus.Poller`).

Before the control cycles, the same SYNC schedule walks every drive to Operation
Enabled through the controlword in RPDO1 (CiA 402 6.3: fault reset on a rising bit 7,
shutdown, switch on, enable operation), with zero torque; SYNC therefore runs from the
moment the drives are operational, as their SYNC watchdog expects.

A TPDO counts for cycle k only if it arrived after SYNC k went out (realtime: by the bus's
receive timestamp, where it is on the wall clock); an earlier one answered a previous SYNC
late and is counted as late, never taken for a fresh position.

An isolated missing TPDO is bridged with the observer's own prediction (counted);
``max_missing`` in a row, a drive leaving Operation Enabled, a drive that ignores or
limits our torque for ``max_ignored`` cycles (statusword bit 9 remote or bit 12 "target
torque used" clear, or bit 11 internal limit set), an unexpected boot-up, an EMCY other
than the informational ones (error reset, PDO length), a frame the bus refused, or a
position outside the model's safety limits (following error, position window) ends the
loop with a reason.

However the loop ends, `quick_stop` follows at once on the same SYNC schedule: zero
torque and quick stop to every drive in one cycle, repeated each cycle until each
drive's statusword shows the quick-stop reaction of its 0x605A ended (Switch On Disabled,
or Quick Stop Active with bit 10 for codes 5-8), then disable voltage; a drive that has
stopped answering is not waited for.  The SDO half (watchdogs, NMT) is `master.stop`.
"""

from __future__ import annotations

import gc
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from servohil import realtime as realtime_sched
from servohil.controller.busio import MasterPort
from servohil.controller.inspection import Drive
from servohil.controller.law import AxisLaw
from servohil.controller.record import Record
from servohil.controller.recorder import LoopRecorder
from servohil.plant.machine import Safety
from servohil.protocol import cia402, frames
from servohil.protocol import objects as obj
from servohil.protocol.bus import LOCKSTEP_SPIN_S
from servohil.protocol.emcy import error_text

SPIN_S = 3e-4  # wait on the bus until this long before a SYNC, then spin
LOCKSTEP_TPDO_TIMEOUT_S = 0.5
SUSPECT_WAIT_S = 0.1
"""Lockstep: how long a SYNC waits for a drive that left the previous one unanswered
(after waiting `LOCKSTEP_TPDO_TIMEOUT_S` for it), once the others have answered: a
drive that is gone is found in about a second, not ``max_missing`` half-seconds."""
MAX_MISSING = 10  # cycles without a drive's TPDO before a safe stop
MAX_IGNORED = 10
"""Cycles in a row a drive in Operation Enabled may ignore or limit our torque (statusword
bit 12 clear, bit 9 clear, bit 11 set) before that is a safe stop."""
QUICK_STOP_TIMEOUT_S = 1.0
"""How long the stop waits for the drives' quick-stop reaction (0x605A) to end."""
SILENT_CYCLES = 3
"""A drive that has not answered this many SYNCs in a row is not waited for by the stop."""
STOP_TPDO_WAIT_S = 0.2
"""How long a stop cycle waits for the TPDOs (lockstep; realtime waits its 0.9 ms)."""
# EMCYs after which the drive goes on: error reset, and "PDO not processed" (the drive
# dropped one malformed PDO, CiA 301 7.2.7.1); any other EMCY ends the run
NOT_FATAL_EMCY = frozenset({0x0000, 0x8210, 0x8220})


_TOWARD_ENABLED = {
    cia402.State.NOT_READY_TO_SWITCH_ON: cia402.DISABLE_VOLTAGE,  # wait for it
    cia402.State.SWITCH_ON_DISABLED: cia402.SHUTDOWN,
    cia402.State.READY_TO_SWITCH_ON: cia402.SWITCH_ON,
    cia402.State.SWITCHED_ON: cia402.ENABLE_OPERATION,
    cia402.State.OPERATION_ENABLED: cia402.ENABLE_OPERATION,
    cia402.State.QUICK_STOP_ACTIVE: cia402.DISABLE_VOLTAGE,
    cia402.State.FAULT_REACTION_ACTIVE: cia402.DISABLE_VOLTAGE,
}


def next_controlword(state: cia402.State, previous: int, reset_faults: bool = True) -> int | None:
    """The controlword that moves a drive one step toward Operation Enabled; None for a
    drive in Fault when faults are not to be reset."""
    if state == cia402.State.FAULT:  # fault reset acts on the rising edge of bit 7
        if not reset_faults:
            return None
        return cia402.DISABLE_VOLTAGE if previous & cia402.FAULT_RESET else cia402.FAULT_RESET
    return _TOWARD_ENABLED[state]


class _Cycle:
    """The SYNC schedule and the TPDO collection shared by the enable and control phases."""

    def __init__(self, port: MasterPort, drives: list[Drive], ts: float, realtime: bool,
                 log: LoopRecorder | None = None):
        self.port, self.drives, self.ts, self.realtime = port, drives, ts, realtime
        self.log = log
        self.by_cob = {d.tpdo.cob_id: i for i, d in enumerate(drives)}
        self.sync = frames.encode_sync()
        self.t0 = realtime_sched.off_tick(time.perf_counter() + 2 * ts)
        self.slot = 0
        self.wait = 0.9 * ts if realtime else LOCKSTEP_TPDO_TIMEOUT_S
        self.spin = 0.0 if realtime else LOCKSTEP_SPIN_S
        self.late_tpdo = 0
        self.missed_last = False
        self._wall = self._t_sync = 0.0  # of the last SYNC sent
        self._got: set[int] = set()  # the drives that answered it
        self.suspects: set[int] = set()  # the drives that did not answer the SYNC before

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
        if self._t_sync:
            self.suspects = set(range(len(self.drives))) - self._got
        self._t_sync = time.perf_counter()
        self._got = set()
        self.port.send(self.sync)
        return scheduled, self._t_sync

    def answers(self, expect: set[int] | None = None) -> Iterator[tuple[int, dict]]:
        """(drive index, TPDO fields) of each drive that answers this SYNC, as they come in,
        until every drive (of ``expect``, if given) has or the wait is over (`silent`
        names the others)."""
        got, wall = self._got, self._wall
        end = self._t_sync + self.wait
        self.missed_last = True
        expected = set(range(len(self.drives))) if expect is None else expect
        while not expected <= got:
            deadline = end
            if self.suspects and expected - self.suspects <= got:
                # only drives that left the last SYNC unanswered are still awaited
                deadline = min(end, self._t_sync + SUSPECT_WAIT_S)
            left = deadline - time.perf_counter()
            if left <= 0:
                return
            lags = self.log is not None and self.log.lags  # while it lags, no polling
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

    def rpdo(self, i: int, controlword: int, permille: int) -> bool:
        """RPDO1 to drive i; False if the bus refused it (`MasterPort.send`)."""
        return self.port.send(self.drives[i].rpdo.encode({obj.CONTROLWORD: controlword,
                                                          obj.TARGET_TORQUE: permille}))


def _enable(cyc: _Cycle, timeout: float, enabled: list[bool],
            stop_requested: Callable[[], str | None] = lambda: None,
            reset_faults: bool = False, faulted: set[int] | None = None) -> str | None:
    """Walk every drive to Operation Enabled through RPDO controlwords (zero torque); a
    reason on failure.  ``enabled`` follows what the TPDOs say.  A drive found in Fault
    is reset (controlword bit 7) only with ``reset_faults``; else that is the reason (its
    node id added to ``faulted``).

    A stop requested meanwhile ends the walk at once (None: the caller sees the request).
    """
    previous = [cia402.DISABLE_VOLTAGE] * len(cyc.drives)
    states = [cia402.State.NOT_READY_TO_SWITCH_ON] * len(cyc.drives)
    words: list[int | None] = [None] * len(cyc.drives)
    for _ in range(max(1, round(timeout / cyc.ts))):
        if stop_requested():
            return None
        _sched, _sent, got = cyc.sync_and_collect()
        for i, fields in got.items():
            words[i] = fields[obj.STATUSWORD]
            states[i] = cia402.state_from_statusword(fields[obj.STATUSWORD])
            enabled[i] = states[i] == cia402.State.OPERATION_ENABLED
        if all(s == cia402.State.OPERATION_ENABLED for s in states):
            return None
        for i, s in enumerate(states):
            cw = next_controlword(s, previous[i], reset_faults)
            if cw is None:
                if faulted is not None:
                    faulted.add(cyc.drives[i].node_id)
                return (f"node {cyc.drives[i].node_id}: went to Fault during the enable "
                        "sequence; not reset without --reset-faults")
            previous[i] = cw
            cyc.rpdo(i, cw, 0)
    stuck = []
    for d, s, sw in zip(cyc.drives, states, words, strict=True):
        if s != cia402.State.OPERATION_ENABLED:
            why = "no TPDO" if sw is None else f"{s.value}, statusword 0x{sw:04X}"
            if sw is not None and not sw & cia402.SW_REMOTE:
                why += ": bit 9 (remote) clear, the drive is under local control"
            stuck.append(f"node {d.node_id} ({why})")
    return f"did not reach Operation Enabled within {timeout:g} s: {'; '.join(stuck)}"


class Loop:
    """The enable phase, ``n`` control cycles and the RPDO half of the stop.

    ``log`` (`LoopRecorder`) is told of each cycle the record holds whole (`cycle`:
    one whose every axis had its turn) and gets a kick where the loop
    would wait: realtime once the cycle's RPDOs are out, lockstep once the next SYNC is
    (its answer takes the drives longer than the kick).  ``stop_requested`` (e.g. a signal came) is
    asked before every cycle, the enable phase's included; when it names a reason the
    loop ends there (`Record.interrupted`).  However the loop ends (a reason, a request,
    an exception), `quick_stop` runs before `run` returns: `disabled` then names the
    drives whose statusword confirmed it, `silent` those that had stopped answering.
    ``alloc``: where the record's arrays live (see `Record`).
    """

    def __init__(self, port: MasterPort, drives: list[Drive], laws: list[AxisLaw], n: int,
                 ts: float, realtime: bool, max_missing: int = MAX_MISSING,
                 enable_timeout: float = 2.0, reference: np.ndarray | None = None,
                 log: LoopRecorder | None = None,
                 stop_requested: Callable[[], str | None] = lambda: None,
                 max_ignored: int = MAX_IGNORED, reset_faults: bool = False,
                 alloc: Callable[[str, tuple[int, ...], type], np.ndarray] | None = None
                 ) -> None:
        self.port, self.drives, self.laws, self.n, self.ts = port, drives, laws, n, ts
        self.realtime, self.max_missing, self.enable_timeout = realtime, max_missing, enable_timeout
        self.reference, self.log, self.stop_requested = reference, log, stop_requested
        self.max_ignored, self.reset_faults = max_ignored, reset_faults
        self.rec = Record(n=n, axes=tuple(d.axis for d in drives), alloc=alloc,
                          kept=n if log is not None and log.reads_rows else 1)
        self.scales = [d.scale for d in drives]
        self.missing_run = [0] * len(drives)
        self.ignored_run = [0] * len(drives)
        self.limited_run = [0] * len(drives)
        self.stop_outcome: dict[int, str] = {}  # node -> what its statusword confirmed
        self.disabled: set[int] = set()  # nodes whose TPDO confirmed the stop and disable
        self.silent: set[int] = set()
        self.cyc: _Cycle | None = None
        self._emcy_seen = 0  # EMCYs already judged
        self.faulted: set[int] = set()
        """The drives whose Fault stopped the loop (their cause is asked after the stop)."""

    def _axis(self, k: int, i: int, fields: dict | None) -> str | None:
        """Cycle k of drive i from its TPDO (None: bridged): RPDO out; a stop reason."""
        d, law, rec = self.drives[i], self.laws[i], self.rec
        if fields is None:
            self.missing_run[i] += 1
            rec.bridged[k, i] = True
            if self.missing_run[i] >= self.max_missing:
                return (f"node {d.node_id}: no TPDO for {self.max_missing} cycles in a row "
                        "(drive or emulator gone?)")
            theta = float(law.xhat[0])  # bridge: the observer's own prediction
        else:
            self.missing_run[i] = 0
            sw = fields[obj.STATUSWORD]
            rec.statusword[k, i] = sw
            state = cia402.state_from_statusword(sw)
            rec.enabled[i] = state == cia402.State.OPERATION_ENABLED
            if not rec.enabled[i]:
                if state in (cia402.State.FAULT, cia402.State.FAULT_REACTION_ACTIVE):
                    self.faulted.add(d.node_id)
                return (f"node {d.node_id}: drive left Operation Enabled "
                        f"({state.value}, statusword 0x{sw:04X})")
            why = self._ignored(i, sw)
            if why:
                return f"node {d.node_id}: {why}"
            counts = fields[obj.POSITION_ACTUAL]
            rec.counts[k, i] = counts
            theta = self.scales[i].rad(counts)
            limit = _safety_breach(law.axis.safety, theta,
                                   None if self.reference is None else self.reference[k, i])
            if limit:
                return f"node {d.node_id}: {limit}"
        torque = law.step(theta, k)
        permille = self.scales[i].permille(torque)
        rec.command_permille[k, i] = permille
        self.cyc.rpdo(i, cia402.ENABLE_OPERATION, permille)  # type: ignore[union-attr]
        rec.law_out[k % rec.kept, i] = law.out
        return None

    def _ignored(self, i: int, sw: int) -> str | None:
        """Statusword bits 9, 11, 12 in Operation Enabled: why the drive does not apply our
        torque, once it has not for ``max_ignored`` cycles in a row."""
        n = self.max_ignored
        if not sw & cia402.SW_REMOTE or not sw & cia402.SW_FOLLOWING_COMMAND:
            self.ignored_run[i] += 1
            if self.ignored_run[i] >= n:
                bit = ("bit 9 (remote) clear: under local control" if not sw & cia402.SW_REMOTE
                       else "bit 12 clear: target torque ignored")
                return (f"the drive ignores our torque for {n} cycles (statusword "
                        f"0x{sw:04X}, {bit})")
        else:
            self.ignored_run[i] = 0
        if sw & cia402.SW_INTERNAL_LIMIT:
            self.rec.limited[i] += 1
            self.limited_run[i] += 1
            if self.limited_run[i] >= n:
                return (f"the drive limits our torque for {n} cycles (statusword 0x{sw:04X}, "
                        "bit 11: internal limit active)")
        else:
            self.limited_run[i] = 0
        return None

    def run(self) -> Record:
        rec, port = self.rec, self.port
        if self.realtime:
            realtime_sched.fifo()
        gc.disable()  # the caller has frozen the heap before arming any watchdog
        self.cyc = cyc = _Cycle(port, self.drives, self.ts, self.realtime, self.log)
        try:
            rec.stop_reason = _enable(cyc, self.enable_timeout, rec.enabled,
                                      self.stop_requested, self.reset_faults, self.faulted)
            if rec.stop_reason is None and not rec.interrupted:
                self._cycles(cyc)
        finally:
            try:
                self.stop_outcome, self.disabled, self.silent = quick_stop(cyc,
                                                                           self.missing_run)
            finally:
                gc.enable()
                rec.late_tpdo = cyc.late_tpdo
        return rec

    def _cycles(self, cyc: _Cycle) -> None:
        """The ``n`` control cycles, until one gives a stop reason or a stop is asked."""
        rec, port = self.rec, self.port
        self._emcy_seen = len(port.emcy)
        port.bootups.clear()  # from here on a boot-up means a drive reset itself
        for k in range(self.n):
            if (why := self.stop_requested()) is not None:
                rec.interrupted = why
                break
            rec.stop_reason = self._cycle(cyc, k)
            if rec.stop_reason:
                break

    def _cycle(self, cyc: _Cycle, k: int) -> str | None:
        """Control cycle k: SYNC, each axis as its TPDO comes in (then the bridged ones),
        the record; a stop reason from an axis, else from the bus."""
        rec, port, log = self.rec, self.port, self.log
        failed = sum(port.send_failures.values())
        scheduled, t_sync = cyc.send_sync()
        if log is not None and not self.realtime:
            log.kick()  # lockstep: the last cycle's batch goes while the drives answer
        rec.sync_time[k], rec.scheduled[k] = t_sync, scheduled
        compute = 0.0
        why = None
        for i, fields in cyc.each_drive():
            t_rx = time.perf_counter()
            why = self._axis(k, i, fields)
            compute += time.perf_counter() - t_rx
            if why:
                break
        rec.compute_s[k] = compute
        rec.syncs[k % rec.kept] = port.syncs
        rec.cycles = k + 1
        if log is not None and not why:  # every axis had its cycle (`each_drive`)
            log.cycle(rec, k)
            if self.realtime:
                log.kick()  # the loop idles until the next SYNC's time
        return why or self._bus_events(failed)

    def _bus_events(self, failed: int) -> str | None:
        """A stop reason from the bus since the cycle began (``failed`` sends before it):
        a refused send, a drive's boot-up, a fatal EMCY."""
        port = self.port
        if sum(port.send_failures.values()) > failed:
            errors = "; ".join(port.bus_errors) or "no reason given"
            return f"the bus refused frames ({errors})"
        if port.bootups:
            return f"node(s) {sorted(port.bootups)}: unexpected boot-up (the drive reset itself)"
        while len(port.emcy) > self._emcy_seen:
            _t, node, code = port.emcy[self._emcy_seen]
            self._emcy_seen += 1
            if code not in NOT_FATAL_EMCY:
                return f"node {node}: EMCY {error_text(code)}"
        return None


def run(port: MasterPort, drives: list[Drive], laws: list[AxisLaw], n: int, ts: float,
        realtime: bool, **options: Any) -> Record:
    """`Loop(...).run()`: the enable phase, ``n`` control cycles, the RPDO quick stop."""
    return Loop(port, drives, laws, n, ts, realtime, **options).run()


def _safety_breach(safety: Safety, theta: float, ref: float | None) -> str | None:
    """The model file's safety limits (plant.machine.Safety): which one θ breaks, if any."""
    if not safety.position_min <= theta <= safety.position_max:
        return (f"position {theta:.4f} rad outside the window [{safety.position_min:g}, "
                f"{safety.position_max:g}] rad")
    if ref is not None and abs(ref - theta) > safety.following_error:
        return (f"following error {abs(ref - theta):.4f} rad > {safety.following_error:g} rad")
    return None


def _quick_stop_done(sw: int) -> bool | None:
    """From a statusword after our quick stop: True once the axis is at rest and disabled
    or stopped in Quick Stop Active (bit 10, target reached: 0x605A codes 5-8), False while
    it still reacts, None if it is still in Operation Enabled (not yet applied)."""
    state = cia402.state_from_statusword(sw)
    if state is cia402.State.OPERATION_ENABLED:
        return None
    if state is cia402.State.QUICK_STOP_ACTIVE:
        return bool(sw & cia402.SW_TARGET_REACHED)
    return state is not cia402.State.FAULT_REACTION_ACTIVE


def quick_stop(cyc: _Cycle, missing_run: list[int] | None = None,
               timeout: float = QUICK_STOP_TIMEOUT_S
               ) -> tuple[dict[int, str], set[int], set[int]]:
    """The stop through the RPDOs: zero torque and quick stop to every drive in the same
    cycle, each cycle, until its statusword confirms that the axis has stopped (0x605A's
    reaction run to its end) or ``timeout``; then disable voltage until it shows a
    disabled state.  A drive that has not answered for `SILENT_CYCLES` is left out of the
    wait, so a silent drive never delays the others.  Never raises.

    Returns (node -> what its statusword showed, the nodes confirmed disabled, the silent
    nodes).
    """
    drives = cyc.drives
    quiet = list(missing_run or [0] * len(drives))
    phase = ["quick stop"] * len(drives)
    outcome: dict[int, str] = {}
    silent: set[int] = set()
    end = time.monotonic() + timeout
    cyc.wait = min(cyc.wait, STOP_TPDO_WAIT_S)  # a lockstep drive answers in well under this
    first = True
    try:
        while True:
            waiting = {i for i, p in enumerate(phase) if p != "done"}
            for i in waiting:
                if quiet[i] >= SILENT_CYCLES and not first:  # the first cycle goes to all
                    phase[i] = "done"
                    silent.add(drives[i].node_id)
            waiting = {i for i, p in enumerate(phase) if p != "done"}
            if not waiting or time.monotonic() >= end:
                break
            for i in waiting:
                cw = cia402.QUICK_STOP if phase[i] == "quick stop" else cia402.DISABLE_VOLTAGE
                cyc.rpdo(i, cw, 0)
            cyc.send_sync()
            answered = set()
            expect = {i for i in waiting if quiet[i] < SILENT_CYCLES}
            for i, fields in cyc.answers(expect=expect):
                answered.add(i)
                sw = fields[obj.STATUSWORD]
                state = cia402.state_from_statusword(sw)
                if phase[i] == "quick stop" and _quick_stop_done(sw):
                    phase[i] = "disable"
                    outcome[drives[i].node_id] = f"quick stop: {state.value}"
                elif phase[i] == "disable" and state not in (cia402.State.OPERATION_ENABLED,
                                                           cia402.State.QUICK_STOP_ACTIVE):
                    phase[i] = "done"
                    outcome[drives[i].node_id] += f", then {state.value}"
            for i in waiting:
                quiet[i] = 0 if i in answered else quiet[i] + 1
            first = False
        for i, p in enumerate(phase):
            node = drives[i].node_id
            if p != "done":
                outcome[node] = (outcome.get(node, "quick stop") +
                                 f": not confirmed within {timeout:g} s")
    except Exception as exc:  # the SDO half of the stop must still run
        for d in drives:
            outcome.setdefault(d.node_id, f"quick stop by RPDO failed: {exc}")
    disabled = {drives[i].node_id for i, p in enumerate(phase)
                if p == "done" and drives[i].node_id not in silent}
    for node in silent:
        outcome[node] = "silent: " + outcome.get(node, "no answer")
    return outcome, disabled, silent
