"""The emulator's bus loop: one thread, one bus, the drive nodes of one machine.

Frames are routed by COB-ID to what the nodes consume (NMT 0x000, SYNC 0x080, RPDO1,
SDO 0x600+id, the heartbeats of configured producers); the nodes' own frames that a
multicast bus loops back are dropped by the kernel (`echo_filter`), and counted as echoes
where one gets through; everything else, and any frame a decoder refuses, is counted as
bad by reason and dropped: no frame stops the loop.

The loop blocks in `bus.recv(timeout)` until the next timer (heartbeat, watchdog) or at
most MAX_WAIT_S; lockstep first polls for up to `LOCKSTEP_SPIN_S` (the master answers at
once, and a woken process is slow here), except while the recording's writer lags and
while polling does not pay (`Poller`: a loaded machine, a master that is away).  On
SYNC it samples every node and sends the TPDOs first (lockstep: each as soon as its node
has latched), then applies the RPDOs, so the SYNC -> TPDO turnaround stays short;
lockstep then integrates the next period ahead (`DriveNode.integrate_ahead`).

Each node is the drive its object dictionary describes: our drive.eds, or the EDS or DCF
the plant file's axis names (``eds = "..."``) or the command line gives for every axis.

Realtime: the SYNC's instant is the bus's receive timestamp of the frame (python-can's,
from the kernel), not the moment this process got round to it, so a scheduling delay here
moves neither the latched position nor the torque step in plant time.  A SYNC handled
later than `LATE_ANSWER` of a period after it arrived gets no TPDO: the answer would reach
the master after its next SYNC and be taken for that one's (a stale position).  Such
answers are counted (``tpdo_withheld_late``); the master sees a missing TPDO and bridges.

Injected faults (faults.py) act on the SYNC and its TPDOs.  TPDOs held back by the
``latency`` fault wait in a queue ordered by due time; the loop's timeout is bounded by
the first due time as by the nodes' timers, and `poll` sends what is due, so holding a
TPDO never blocks the SYNC, RPDO or SDO handling.  (The SYNC turnaround measures the
in-process handling only; the summary's ``tpdo_latency_us`` measures the held TPDOs.)

In-process use (tests):

    emulator = Emulator(can.Bus(interface="virtual", channel=ch), machine.load("plant"),
                        make_clock("lockstep", 0.001, 10))
    with running(emulator):          # run() on a thread; boot-up sent when it returns
        ...                          # talk to it over another bus on channel `ch`
    emulator.summary()
"""

from __future__ import annotations

import contextlib
import heapq
import math
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from functools import partial
from pathlib import Path
from typing import Protocol

import can
import numpy as np

from servohil.plant.machine import Axis, Machine
from servohil.protocol import echo_filter
from servohil.protocol.bus import LOCKSTEP_SPIN_S, Poller, waiting_check, waiting_frame
from servohil.protocol.emcy import EmcyCode
from servohil.protocol.frames import (
    NMT_COB_ID,
    SYNC_COB_ID,
    FrameError,
    NmtCommand,
    NmtRequest,
    decode_heartbeat,
    decode_nmt,
    decode_sdo_request,
    decode_sync,
)

from .clock import Clock
from .dictionary import NOT_COMMISSIONED, Commissioning, dictionaries
from .drive import DriveNode
from .events import EventLog
from .faults import FaultPlan
from .node import Out, Reply

MAX_WAIT_S = 0.005
"""Longest single wait in recv (the loop re-checks stop requests and timers this often)."""
WAITING_BEFORE_TIMERS = 8
"""Frames already waiting the loop takes in a row before it looks at the timers again."""
TURNAROUND_BINS_US = 10_000
LATE_ANSWER = 0.7
"""Fraction of the period after which a SYNC's TPDOs are withheld (realtime): the master
waits 0.9 of it, and the answer still has to cross the bus."""

FrameHook = Callable[[str, can.Message, float], None]
"""on_frame(direction "rx"/"tx", message, monotonic time)"""
Handler = Callable[[can.Message, float], str | None]
"""A route's handler: takes the frame, returns why it was not taken (None: taken)."""


class Recorder(Protocol):
    """What the loop asks of a recording attached to it."""

    @property
    def lags(self) -> bool:
        """The recording's writer is behind: the loop then blocks instead of polling."""
        ...

    @property
    def idle_work(self) -> Callable[[], bool] | None:
        """A short piece of the recording's work, done while the loop waits for a frame
        (False: none left); None where the recording has no such work."""
        ...


class Emulator:
    """The drive nodes of `machine` (one per axis, its node id) on `bus`."""

    def __init__(self, bus: can.BusABC, machine: Machine, clock: Clock,
                 t0: float | None = None, faults: FaultPlan | None = None,
                 eds: Path | str | None = None, setup: Commissioning = NOT_COMMISSIONED) -> None:
        self.bus = bus
        self._waiting = waiting_check(bus)
        """The bus's cheap look for a waiting frame (None: only a receive can tell)."""
        self.faults = faults or FaultPlan()
        self.clock = clock
        self.t0 = time.monotonic() if t0 is None else t0
        ods = dictionaries(machine, eds)
        axes: list[Axis] = sorted(machine.axes.values(), key=lambda a: a.node_id)
        self.nodes: dict[int, DriveNode] = {
            a.node_id: DriveNode(a, clock, EventLog(a.node_id, self.t0), ods[a.name], setup)
            for a in axes
        }
        self.node_list = tuple(self.nodes.values())
        for node in self.node_list:
            node.on_cob_ids_changed = self._rebuild_routes
        self.received: Counter[str] = Counter()
        self.sent: Counter[str] = Counter()
        self.bad: Counter[str] = Counter()
        self.syncs = 0
        self.on_frame: FrameHook | None = None
        self.recorder: Recorder | None = None
        """The recording, if any: while it `lags`, lockstep blocks, never polls."""
        self.on_sync: Callable[[float], None] | None = None
        """Called with the SYNC's receipt time once every node has sampled and applied."""
        self.started = threading.Event()
        """Set once the boot-up messages are out (for tests that start `run` on a thread)."""
        self._stop = threading.Event()
        self._turnaround = np.zeros(TURNAROUND_BINS_US + 1, dtype=np.int64)
        self._turnaround_max = 0.0
        self._last_rx = self.t0
        self._held: list[tuple[float, int, str, can.Message, float]] = []
        """Heap of held frames: (due, sequence, frame class, message, SYNC receipt time)."""
        self._held_seq = 0
        self._held_due: dict[int, float] = {}  # COB-ID -> due time of its last held TPDO
        self._latency_noted: set[int] = set()
        self._latency_s = [0, 0.0, 0.0]  # held TPDOs sent: count, sum, max of SYNC -> send
        self._rebuild_routes()

    # --- routing ---------------------------------------------------------------------

    def _rebuild_routes(self) -> None:
        routes: dict[int, tuple[str, Handler]] = {
            NMT_COB_ID: ("nmt", self._on_nmt),
            SYNC_COB_ID: ("sync", self._on_sync),
        }
        consumers: dict[int, list[DriveNode]] = {}
        produced: set[int] = set()
        producers: dict[int, DriveNode] = {}
        for node in self.node_list:
            for cob_id, kind in node.consumed_cob_ids().items():
                if kind == "heartbeat":
                    consumers.setdefault(cob_id, []).append(node)
                elif kind == "sdo":
                    routes[cob_id] = (kind, partial(self._on_sdo, node))
                else:
                    routes[cob_id] = (kind, partial(self._on_rpdo, node))
            own = node.produced_cob_ids()
            produced |= own
            producers.update(dict.fromkeys(own, node))
        for cob_id, nodes in consumers.items():
            routes.setdefault(cob_id, ("heartbeat", partial(self._on_heartbeat, tuple(nodes))))
        self._routes = routes
        self._producers = producers
        self.produced = frozenset(produced - routes.keys())
        """COB-IDs only the nodes send: looped back by a multicast bus, they are echoes."""
        self.echo_filter = echo_filter.drop_own(self.bus, self.produced)

    def handle(self, msg: can.Message, now: float) -> None:
        """Take one received frame (never raises for a frame)."""
        if self.on_frame is not None:
            self.on_frame("rx", msg, now)
        if msg.is_error_frame:
            self.bad["error_frame"] += 1
            return
        if msg.is_remote_frame:
            self.bad["remote_frame"] += 1
            return
        if msg.is_extended_id:
            self.bad["extended_id"] += 1
            return
        route = self._routes.get(msg.arbitration_id)
        if route is None:
            if msg.arbitration_id in self.produced:
                self.received["echo"] += 1
            else:
                self.bad["unknown_cob_id"] += 1
                self._last_rx = now
            return
        kind, handler = route
        self.received[kind] += 1
        self._last_rx = now
        try:
            ignored = handler(msg, now)
            if ignored is not None:
                self.bad[ignored] += 1
        except FrameError:
            self.bad[f"{kind}_malformed"] += 1
        except Exception as exc:  # a frame must never stop the emulator
            self.bad["internal_error"] += 1
            for node in self.node_list:
                node.events.record(now, "internal_error", f"{type(exc).__name__}: {exc}")

    def _on_nmt(self, msg: can.Message, now: float) -> None:
        request = decode_nmt(msg)
        for node in self.node_list:
            self._send(node.handle_nmt(request, now), now)

    def _on_sync(self, msg: can.Message, now: float) -> None:
        counter = decode_sync(msg)
        if self.faults.active and self._inject_at_sync(now):
            return
        self.syncs += 1
        t = now
        stamped = False
        if self.clock.realtime:
            age = time.time() - msg.timestamp
            if 0.0 <= age < 1.0:  # a receive timestamp on the wall clock (else: unknown)
                t, stamped = now - age, True
        if not self.clock.realtime and not self.faults.active:
            # lockstep: each TPDO goes out as soon as its node has latched, so the master
            # takes the first in while the next node samples
            for node in self.node_list:
                self._send(node.sync_sample(t, counter), now)
            self._after_tpdos(t, now)
            return
        out: Out = []
        for node in self.node_list:
            out += node.sync_sample(t, counter)
        if stamped and self._late(msg):
            kept = []
            for kind, m in out:
                if kind != "tpdo":
                    kept.append((kind, m))
                    continue
                self.sent["tpdo_withheld_late"] += 1
                node = self._producer(m)
                node.events.record(now, "tpdo_withheld",
                                   f"SYNC handled {(now - t) * 1e3:.2f} ms after it arrived")
            out = kept
        if self.faults.active:
            out = self._inject_in_tpdos(out, now)
        self._send(out, now)  # all TPDOs together: one wake-up of the master, not one per node
        self._after_tpdos(t, now)

    def _after_tpdos(self, t: float, now: float) -> None:
        """The rest of a SYNC at instant ``t`` (received at ``now``): the turnaround so far,
        then the RPDO data applied, the truth recorded, the next period integrated."""
        took = time.monotonic() - now
        self._turnaround[min(int(took * 1e6), TURNAROUND_BINS_US)] += 1
        self._turnaround_max = max(self._turnaround_max, took)
        for node in self.node_list:
            self._send(node.sync_apply(t), now)
        if self.on_sync is not None:
            self.on_sync(t)  # the truth is the plant at the SYNC's instant
        if not self.clock.realtime:
            for node in self.node_list:
                node.integrate_ahead()

    def _producer(self, tpdo: can.Message) -> DriveNode:
        """The node that produced ``tpdo`` (by its COB-ID)."""
        return self._producers.get(tpdo.arbitration_id, self.node_list[0])

    def _late(self, sync: can.Message) -> bool:
        """The SYNC arrived more than `LATE_ANSWER` of a period ago (asked just before the
        TPDOs would go out)."""
        cycle = self.node_list[0].cycle_us()
        return time.time() - sync.timestamp > LATE_ANSWER * self.clock.nominal(cycle)

    # --- fault injection (faults.py) -----------------------------------------------------

    def _inject_at_sync(self, now: float) -> bool:
        """Drive-side faults due at this SYNC; True when the SYNC itself is lost."""
        f, sync, first = self.faults, self.syncs + 1, self.node_list[0]
        if f.sync_lost(sync):
            if sync == f.sync_loss:
                first.events.record(now, "fault_injected", "SYNC lost from here on")
            self.received["sync_lost"] += 1
            self.syncs += 1
            return True
        if sync == f.reset:
            first.events.record(now, "fault_injected", "the drive resets itself")
            self._send(first.handle_nmt(NmtRequest(NmtCommand.RESET_NODE, first.node_id),
                                        now), now)
        if sync == f.fault:
            first.events.record(now, "fault_injected", "drive fault (over-current)")
            self._send(first.inject_fault(now, EmcyCode.CONTINUOUS_OVER_CURRENT), now)
        return False

    def _inject_in_tpdos(self, out: Out, now: float) -> Out:
        """Loss, duplicates, garbage, reordering and latency on this SYNC's TPDOs: the
        frames to send now (held ones go to the queue `poll` sends from)."""
        f, sync = self.faults, self.syncs
        result: Out = []
        groups: list[tuple[DriveNode, Out]] = []  # a TPDO and what follows it
        for kind, msg in out:
            if kind != "tpdo":
                result.append((kind, msg))
                continue
            node = self._producer(msg)
            why = f.tpdo_lost(sync)
            if why:
                node.events.record(now, "fault_injected", f"TPDO {why}")
                self.sent["tpdo_dropped"] += 1
                continue
            group: Out = [(kind, msg)]
            if f.duplicated():
                node.events.record(now, "fault_injected", "TPDO duplicated")
                group.append((kind, msg))
            junk = f.garbage(msg)
            if junk is not None:
                node.events.record(now, "fault_injected", f"garbage 0x{junk.arbitration_id:03X}")
                group.append(("garbage", junk))
            groups.append((node, group))
        reordered = len(groups) > 1 and f.reordered()
        if reordered:
            ahead = [g[0] for g in groups]
            groups.reverse()
            for place, (node, _) in enumerate(groups):
                if place > ahead.index(node):
                    after = ", ".join(str(n.node_id) for n, _ in groups[:place])
                    node.events.record(now, "fault_injected", f"TPDO reordered: sent after "
                                                              f"node {after}'s")
                    self.sent["tpdo_reordered"] += 1
        if f.latency is None:
            for _, group in groups:
                result += group
            return result
        floor = now
        for node, group in groups:
            cob_id = group[0][1].arbitration_id
            due = max(now + f.tpdo_delay(), self._held_due.get(cob_id, now))
            if reordered:  # the delays must not undo the swap
                due = floor = max(due, floor)
            self._held_due[cob_id] = due
            if node.node_id not in self._latency_noted:
                self._latency_noted.add(node.node_id)
                mean, jitter = f.latency
                node.events.record(now, "fault_injected", f"TPDO latency {mean:g} µs ± "
                                                          f"{jitter:g} µs from here on")
            self.sent["tpdo_delayed"] += 1
            for kind, msg in group:
                heapq.heappush(self._held, (due, self._held_seq, kind, msg, now))
                self._held_seq += 1
        return result

    def _send_held(self, now: float, everything: bool = False) -> None:
        """Send the held frames due by `now` (all of them with `everything`)."""
        held, stats = self._held, self._latency_s
        while held and (everything or held[0][0] <= now):
            _due, _seq, kind, msg, sync_time = heapq.heappop(held)
            if kind == "tpdo":
                took = now - sync_time
                stats[0] += 1
                stats[1] += took
                stats[2] = max(stats[2], took)
            self._send([(kind, msg)], now)

    def _on_rpdo(self, node: DriveNode, msg: can.Message, now: float) -> str | None:
        return self._reply(node.handle_rpdo(msg, now), now)

    def _on_sdo(self, node: DriveNode, msg: can.Message, now: float) -> str | None:
        _, payload = decode_sdo_request(msg)
        return self._reply(node.handle_sdo(payload, now), now)

    def _reply(self, reply: Reply, now: float) -> str | None:
        if reply.out:
            self._send(reply.out, now)
        return reply.ignored

    def _on_heartbeat(self, nodes: tuple[DriveNode, ...], msg: can.Message, now: float) -> None:
        heartbeat = decode_heartbeat(msg)
        for node in nodes:
            self._send(node.handle_heartbeat(heartbeat, now), now)

    def _send(self, out: Out, now: float) -> None:
        for kind, msg in out:
            try:
                self.bus.send(msg)
            except (can.CanError, OSError):
                self.bad["send_failed"] += 1
                continue
            self.sent[kind] += 1
            if self.on_frame is not None:
                self.on_frame("tx", msg, now)

    # --- the loop --------------------------------------------------------------------

    def stop(self) -> None:
        """Ask `run` to finish (thread- and signal-safe)."""
        self._stop.set()

    def boot(self, now: float) -> None:
        """Every node sends its boot-up message and enters NMT pre-operational."""
        for node in self.node_list:
            self._send(node.boot(now), now)
        self._last_rx = now

    def run(self, exit_after: float | None = None, idle_exit: float | None = None) -> None:
        """Boot the nodes and serve the bus until `stop`, `exit_after` seconds of wall time,
        or `idle_exit` seconds without a frame; then zero the torques."""
        start = time.monotonic()
        self.boot(start)
        self.started.set()
        stop_at = start + exit_after if exit_after is not None else math.inf
        failures = 0
        now = start
        spin = 0.0 if self.clock.realtime else LOCKSTEP_SPIN_S  # the master answers at once
        poller = Poller(None if self.recorder is None else self.recorder.idle_work)
        taken = 0  # frames taken in a row without a look at the timers
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= stop_at or (idle_exit is not None and now - self._last_rx >= idle_exit):
                break
            if taken < WAITING_BEFORE_TIMERS:
                # a frame already waiting goes first (as `_drain` takes them first once a
                # timer is due), and is taken without working out the next timer
                taken += 1
                if self._take_waiting():
                    continue
            taken = 0
            deadline = self.deadline()
            if deadline <= now:
                # frames that arrived while this process was not running are older than the
                # deadline: take them first, so a stall here is not blamed on the master
                self._drain()
                self.poll(time.monotonic())
                continue
            try:
                wait = min(MAX_WAIT_S, deadline - now, stop_at - now)
                polls = self.recorder is None or not self.recorder.lags
                msg = poller.recv(self.bus, wait, spin if polls else 0.0)
                failures = 0
            except Exception:  # an undecodable datagram, a bus hiccup
                self.bad["undecodable"] += 1
                failures += 1
                if failures > 3:
                    time.sleep(MAX_WAIT_S)
                continue
            if msg is not None:
                now = time.monotonic()
                self.handle(msg, now)
        now = time.monotonic()
        self._send_held(now, everything=True)  # the TPDOs the drives produced all go out
        for node in self.node_list:
            self._send(node.shutdown(now), now)

    def _take_waiting(self) -> bool:
        """Handle a frame already waiting in the socket, if there is one (without blocking);
        whether one was there (an undecodable one counts)."""
        try:
            msg = waiting_frame(self.bus, self._waiting)
        except Exception:
            self.bad["undecodable"] += 1
            return True
        if msg is None:
            return False
        self.handle(msg, time.monotonic())
        return True

    def _drain(self, limit: int = 1000) -> None:
        """Handle what is already waiting in the socket, without blocking."""
        for _ in range(limit):
            if not self._take_waiting():
                return

    def deadline(self) -> float:
        """The next time `poll` has something to do (monotonic seconds; inf: nothing)."""
        t = min([node.deadline() for node in self.node_list])
        return min(t, self._held[0][0]) if self._held else t

    def poll(self, now: float) -> None:
        """Send the held TPDOs now due; run the nodes' timers (heartbeats, watchdogs)."""
        if self._held:
            self._send_held(now)
        for node in self.node_list:
            self._send(node.poll(now), now)

    # --- reporting -------------------------------------------------------------------

    def turnaround_us(self) -> dict[str, float]:
        """In-process SYNC receipt -> last TPDO handed to the bus, in µs."""
        hist = self._turnaround
        n = int(hist.sum())
        if n == 0:
            return {"n": 0}
        cumulative = np.cumsum(hist)
        centres = np.arange(hist.size) + 0.5

        def quantile(q: float) -> float:
            return float(np.searchsorted(cumulative, q * n))

        return {
            "n": n,
            "mean": round(float((hist * centres).sum() / n), 1),
            "p50": quantile(0.5),
            "p99": quantile(0.99),
            "max": round(self._turnaround_max * 1e6, 1),
        }

    def latency_us(self) -> dict[str, float]:
        """SYNC receipt -> send of the TPDOs the latency fault held back, in µs."""
        n, total, most = self._latency_s
        if n == 0:
            return {"n": 0}
        return {"n": n, "mean": round(total / n * 1e6, 1), "max": round(most * 1e6, 1)}

    def summary(self) -> dict:
        extra = {"tpdo_latency_us": self.latency_us()} if self.faults.latency else {}
        return {
            "frames": {
                "received": dict(self.received),
                "sent": dict(self.sent),
                "bad": dict(self.bad),
                "echo_filter": self.echo_filter,
            },
            "syncs": self.syncs,
            "clock": self.clock.name,
            "plant_time_s": max((n.plant_time for n in self.node_list), default=0.0),
            "sync_turnaround_us": self.turnaround_us(),
            "nodes": {str(i): node.summary() for i, node in self.nodes.items()},
            **extra,
        }


@contextlib.contextmanager
def running(emulator: Emulator, **run_kwargs: float | None) -> Iterator[Emulator]:
    """Run `emulator.run(**run_kwargs)` on a thread; stop and join it on exit."""
    thread = threading.Thread(target=emulator.run, kwargs=run_kwargs, daemon=True,
                              name="servohil-emulator")
    thread.start()
    emulator.started.wait(10.0)
    try:
        yield emulator
    finally:
        emulator.stop()
        thread.join(10.0)
