"""`servohil control`: the controller process, a CiA 402 master running PTC + DOB at 1 kHz.

Boot the drives (NMT reset communication, per node), check identity, state, faults and
units, configure them by SDO (PDO mapping in CiA 301's order, mode 10, torque limits,
`controller.master`), check the bus load, arm the watchdogs, enable, run the cyclic loop
with delay = 1 cycle, then stop: zero torque and quick stop through the RPDOs, the
statusword's confirmation, disable, the watchdogs disarmed, NMT pre-operational.
`--dry-run` sends no NMT command and writes nothing: it reads and prints the plan.
`--configure-only` writes the configuration, reads it back, prints it and enables nothing.
Each phase is a method of `Session`, which owns the bus port, the recorder and the
drives; leaving it runs the stop sequence, whatever happened.
Exit 0 after a clean run; 1 when the run was cut short (a drive faulted or went silent);
2 for bad input or a drive that cannot be used; 130 after SIGINT and 143 after SIGTERM
(128 + the signal's number).

Signals, at any moment: until the drives are started, SIGINT/SIGTERM interrupt at once
(nothing moves yet; drives already configured still get the stop sequence), though
never in the middle of an SDO transfer (the stop sequence needs the channel); from the
enable sequence on they only ask the cyclic loop to end at its next cycle, and the
stop sequence that follows (zero torque, quick stop, disable, watchdogs disarmed,
pre-operational) is never interrupted, however many signals come.
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import json
import os
import signal
import sys
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, replace
from types import FrameType, TracebackType
from typing import Any

import can
import numpy as np

from servohil import threadlimit
from servohil.argtypes import positive_float, positive_int
from servohil.commands import board, options
from servohil.commands.summary import summary_text
from servohil.controller import configuration, cyclic, inspection, master, record, references
from servohil.controller.busio import MasterPort
from servohil.controller.law import TS, AxisLaw, Settings, settings_for
from servohil.controller.recorder import SessionRecorder
from servohil.controller.tracking import AxisRun, Run
from servohil.errors import ServohilError
from servohil.plant import machine
from servohil.plant.machine import AXIS_NAMES
from servohil.protocol import busload, scaling
from servohil.protocol import objects as obj
from servohil.protocol.bus import open_bus, parse_bus_spec
from servohil.protocol.od import DataType, Value
from servohil.telemetry.common import add_log_arguments

HEARTBEAT_PERIOD_S = 0.02
HEARTBEAT_TIMEOUT_MS = {"realtime": 200, "lockstep": 1000}
"""The drives' watch on the master's heartbeat (0x1016).  Lockstep arms no SYNC watchdog
(0x1006 = 0) and tolerates a loaded machine stalling either process for a few hundred
ms; a master silent for a second there is gone."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--bus", default="udp_multicast",
                   help="bus spec INTERFACE[:CHANNEL][,key=value…] (default udp_multicast, "
                        "host-local)")
    options.add_clock(p)
    options.add_controller_options(p)
    p.add_argument("--torque-limit", type=positive_float, default=None, metavar="NM",
                   help="cap every axis' torque command at NM [N m]: lowers the model "
                        "file's [axes.<name>.safety] torque_limit (default there: "
                        "max_torque), never raises it; for a first run on a real drive")
    p.add_argument("--max-missing", type=positive_int, default=cyclic.MAX_MISSING, metavar="N",
                   help="stop safely after N cycles in a row without a drive's TPDO (fewer "
                        "are bridged from the observer; default %(default)s)")
    p.add_argument("--max-ignored", type=positive_int, default=cyclic.MAX_IGNORED,
                   metavar="N", help="stop safely after N cycles in a row in which a drive "
                   "ignores or limits our torque (statusword bits 9, 11, 12; default "
                   "%(default)s)")
    p.add_argument("--boot-timeout", type=positive_float, default=10.0, metavar="S",
                   help="seconds to wait for the drives' boot-up (default %(default)s)")
    p.add_argument("--wait-fd", type=int, default=None, metavar="FD",
                   help="before booting the drives, wait (at most --boot-timeout) for a "
                        "line on this file descriptor (how `servohil run` says the "
                        "emulator's drives listen)")
    p.add_argument("--dry-run", action="store_true",
                   help="find the drives by SDO, read identity, state, faults, units and "
                        "PDOs, print the configuration a run would write and the bus load; "
                        "no NMT command, nothing written or enabled")
    p.add_argument("--boot", action="store_true",
                   help="with --dry-run: reset communication on the configured nodes first "
                        "and wait for their boot-up, as a run does")
    p.add_argument("--configure-only", action="store_true",
                   help="boot, check, configure, read back and print the configuration; "
                        "exit 0 without enabling")
    p.add_argument("--reset-faults", action="store_true",
                   help="reset a drive found in Fault (controlword bit 7); without it such a "
                        "drive is refused, with its 0x603F, 0x1001 and 0x1003")
    p.add_argument("--nmt-broadcast", action="store_true",
                   help="send NMT reset communication to all nodes (node 0), not only to ours")
    p.add_argument("--bitrate", type=positive_int, default=None, metavar="BIT_S",
                   help="the bus's bitrate for the bus-load check (default: the bus spec's "
                        "bitrate=, the interface's, else 1 Mbit/s)")
    p.add_argument("--force", action="store_true",
                   help=f"run even above {100 * busload.LOAD_LIMIT:g} %% bus load")
    add_log_arguments(p)
    options.add_cache_option(p)
    p.add_argument("--progress", default=None, metavar="FILE",
                   help="publish the phase and the loop's figures in this shared file "
                        "(what servohil run's supervisor draws; on a terminal, control "
                        "draws them itself)")
    p.add_argument("--json", action="store_true", help="print one JSON summary object")


class _Stop(BaseException):
    """SIGINT/SIGTERM before the drives were started (BaseException, like
    KeyboardInterrupt, so that no ``except Exception`` on the way swallows it)."""


def _wait_for_line(fd: int, timeout: float) -> None:
    """Until a line (or the end of file: the writer is gone) on ``fd``, at most
    ``timeout`` s; then ``fd`` is closed.  A signal interrupts it as it does any phase."""
    import select

    try:
        if select.select([fd], [], [], timeout)[0]:
            os.read(fd, 64)
    finally:
        os.close(fd)


class _Signals:
    """SIGINT and SIGTERM for the whole command.

    While ``interrupting``, the first signal raises `_Stop` wherever the main thread
    is; after that, or after `hold`, a signal is only remembered (`first`), for the
    cyclic loop to see at its next cycle and for the exit code.
    """

    NAMES = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.first: str | None = None
        self.during: str | None = None  # what the command was doing when it came
        self.phase: Callable[[], str | None] = lambda: None  # what the command is doing
        self.interrupting = True
        self.deferring = False
        self._old = {s: signal.signal(s, self._on_signal) for s in self.NAMES}

    def _on_signal(self, signum: int, _frame: FrameType | None) -> None:
        name = signal.Signals(signum).name
        if self.first is None:
            self.first, self.during = name, self.phase()
        if self.interrupting and not self.deferring:
            self.interrupting = False  # once: the stop that follows is not cut short
            raise _Stop(name)

    @contextlib.contextmanager
    def deferred(self) -> Iterator[None]:
        """Run the block to its end; a signal that came meanwhile interrupts right after."""
        outer, self.deferring = self.deferring, True
        try:
            yield
        finally:
            self.deferring = outer
            if not outer and self.first and self.interrupting:
                self.interrupting = False
                raise _Stop(self.first)

    def hold(self) -> None:
        """From now on a signal asks to stop; it never interrupts."""
        self.interrupting = False

    def requested(self) -> str | None:
        return self.first

    def restore(self) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)


class _Port(MasterPort):
    """A MasterPort whose SDO transfers a signal does not cut in two: a reply left in
    flight would answer the stop sequence's first request, which would then fail."""

    def __init__(self, bus: can.BusABC, node_ids: Iterable[int], signals: _Signals) -> None:
        super().__init__(bus, node_ids)
        self.signals = signals

    def read(self, node, index, subindex, data_type, **bounds):
        with self.signals.deferred():
            return super().read(node, index, subindex, data_type, **bounds)

    def write(self, node: int, index: int, subindex: int, data_type: DataType, value: Value,
              **bounds: Any) -> None:
        with self.signals.deferred():
            super().write(node, index, subindex, data_type, value, **bounds)


def exit_code(signal_name: str) -> int:
    """128 + the signal's number, as a shell reports a process ended by it."""
    return 128 + int(signal.Signals[signal_name])


def main(args: argparse.Namespace) -> int:
    signals = _Signals()
    try:
        return _main(args, signals)
    except _Stop as stop:  # before the bus was opened: nothing was touched
        print(f"servohil control: interrupted by {stop}; nothing was enabled", file=sys.stderr)
        return exit_code(str(stop))
    finally:
        signals.restore()


def capped(model: machine.Machine, torque_limit: float | None) -> machine.Machine:
    """``model`` with every axis' safety torque limit lowered to ``torque_limit`` [N m]."""
    if torque_limit is None:
        return model
    axes = {name: replace(a, safety=replace(a.safety,
                                             torque_limit=min(a.torque_limit, torque_limit)))
            for name, a in model.axes.items()}
    return replace(model, axes=axes)


def _main(args: argparse.Namespace, signals: _Signals) -> int:
    if args.boot and not args.dry_run:
        raise ServohilError("--boot is for --dry-run (a run always boots the drives)")
    if args.dry_run and args.configure_only:
        raise ServohilError("--dry-run and --configure-only: choose one")
    model = capped(machine.load(args.model), args.torque_limit)
    reference = references.get(args.reference)
    names = [a for a in AXIS_NAMES if a in model.axes]
    settings = [settings_for(model.axis(name), model.source, args.dob,
                             exact_gain=args.dob_gain == "exact", delay=1,
                             quantize=args.quantize, discretisation=args.dob_discretisation)
                for name in names]
    n = round(args.duration / TS)
    shown = board.Publisher(args.progress, n, names, TS, args.clock == "realtime")
    signals.phase = shown.current
    try:
        return _run(args, signals, model, reference, names, settings, n, shown)
    finally:
        shown.close()


def _run(args: argparse.Namespace, signals: _Signals, model: machine.Machine,
         reference: references.Reference, names: list[str], settings: list[Settings], n: int,
         shown: board.Publisher) -> int:
    # a run designs its laws before it opens the bus (drives booted and configured wait
    # for nothing); the dry run and --configure-only need none
    if not (args.dry_run or args.configure_only):
        shown.phase("designing the observer")
    laws = [] if args.dry_run or args.configure_only else _laws(model, names, settings,
                                                                reference, n)
    with Session(args, signals, model, names, reference, n, shown) as session:
        try:
            ended = _phases(session, laws)
        except _Stop:
            if session.port is None:  # interrupted while the bus was being opened
                raise
            ended = Ended(load=session.load)  # signals.first says which
        problems = session.stop()
        session.name_faults(ended.rec)
        interrupted = signals.first
        if ended.finished and interrupted is None:
            report = _configuration_report(args, session.drives, model, ended.load,
                                           ended.finished)
            session.close_log(report, ended.finished)
            _print_configuration(args, report)
            if ended.refusal is not None:
                raise ended.refusal
            return 0
        assert session.port is not None  # open, or the _Stop above was raised on
        summary = _summary(args, model, reference, session.drives,
                           dict(zip(names, settings, strict=True)), ended.rec, session.port)
        summary.update(session.stop_summary())
        if interrupted:
            summary["stop_reason"] = f"interrupted by {interrupted}"
            summary["interrupted_during"] = signals.during
        recording = session.close_log(summary, summary.get("stop_reason") or "end")
        if recording is not None:
            summary["recording"] = recording
    shown.close()
    print(json.dumps(summary, sort_keys=True) if args.json else summary_text(summary))
    also = f"; while stopping: {'; '.join(problems)}" if problems else ""
    if ended.rec is not None and ended.rec.stop_reason:
        print(f"servohil control: stopped: {ended.rec.stop_reason}{also}", file=sys.stderr)
        return 1
    if interrupted:
        what = "drives stopped" if session.stopped_nodes() else "nothing was enabled"
        print(f"servohil control: interrupted by {interrupted}; {what}{also}", file=sys.stderr)
        return exit_code(interrupted)
    return 0


@dataclass
class Ended:
    """How the phases of a session ended, short of an error."""

    finished: str = ""  # "dry run" / "configure only": left before enabling, as asked
    load: busload.BusLoad | None = None  # the cycle's bus load, as planned or configured
    rec: record.Record | None = None  # the run's record
    refusal: ServohilError | None = None  # the dry run's: raised once its plan is printed


def _phases(session: Session, laws: list[AxisLaw]) -> Ended:
    """Open, boot, inspect; the dry run ends there, --configure-only once configured; a
    run arms, enables and runs.  A refusal or an abort raises (the session stops)."""
    args = session.args
    session.open()
    session.boot()
    load = session.inspect()
    refusal = _refusal(args, session.drives, load)
    if args.dry_run:
        session.record_drives()
        return Ended("dry run", load, refusal=refusal)
    if refusal is not None:
        raise refusal
    load = session.configure()
    if args.configure_only:
        return Ended("configure only", load)
    return Ended(load=load, rec=session.run(session.start(laws)))


class Session:
    """One controller session, owning the bus port, the recorder and the drives.

    Its phases, in order: `open` (recorder, bus), `boot`, `inspect` (read and plan),
    `configure` (by SDO, read back), `start` (watchdogs armed, NMT start: the loop that
    enables), `run`; then `stop`, the stop sequence of every drive this session armed
    (quick stop through the RPDOs in the loop, then disable, watchdogs disarmed, NMT
    pre-operational, per node).  Leaving the ``with`` block runs `stop` whatever
    happened, so no drive is left enabled or armed; an error leaving it is recorded, and
    carries what the stop met on its one line.
    """

    def __init__(self, args: argparse.Namespace, signals: _Signals, model: machine.Machine,
                 names: list[str], reference: references.Reference, n: int,
                 shown: board.Publisher) -> None:
        self.args, self.signals, self.model, self.names = args, signals, model, names
        self.reference, self.n, self.shown = reference, n, shown
        self.log: SessionRecorder | None = None
        self.bus: can.BusABC | None = None
        self.port: _Port | None = None
        self.drives: list[inspection.Drive] = []
        self.load: busload.BusLoad | None = None
        self.loop: cyclic.Loop | None = None
        self.problems: list[str] = []  # met by the stop sequence
        self._stopped = False
        self._log_open = False

    def __enter__(self) -> Session:
        return self

    def __exit__(self, _type: type[BaseException] | None, exc: BaseException | None,
                 _tb: TracebackType | None) -> None:
        try:
            problems = self.stop()
            if isinstance(exc, ServohilError) and problems:  # one line: the error, then these
                exc.args = (f"{exc}; while stopping: {'; '.join(problems)}",)
            if exc is not None and self._log_open:
                what = "interrupted" if isinstance(exc, _Stop) else f"error: {exc}"
                self.close_log({"stop_reason": "interrupted"} if isinstance(exc, _Stop)
                               else {"error": str(exc)}, what)
        finally:
            if self.bus is not None:
                self.bus.shutdown()

    # --- the phases ------------------------------------------------------------------------

    def open(self) -> None:
        """The recorder (unless --no-record), then the bus and the master's port on it."""
        args = self.args
        self.log = _open_log(args, self.model, self.names, self.reference, self.n)
        self._log_open = self.log is not None
        self.shown.phase("opening the bus")
        self.bus = open_bus(args.bus)
        self.port = _Port(self.bus, [self.model.axis(a).node_id for a in self.names],
                          self.signals)
        if self.log is not None:
            self.log.echoes_of(self.port.own)
            self.port.on_frame = self.log.frame
            self.port.on_idle = self.log.idle
            self.log.event(0, "start", " ".join(sys.argv[1:]))

    def boot(self) -> None:
        """NMT reset communication per node and the boot-ups (the dry run without --boot
        only finds the drives by SDO)."""
        if self.args.wait_fd is not None:
            _wait_for_line(self.args.wait_fd, self.args.boot_timeout)
        self.shown.phase("booting drives")
        if self.args.dry_run and not self.args.boot:
            master.find(self._port, self.args.boot_timeout)
        else:
            master.boot(self._port, self.args.boot_timeout, broadcast=self.args.nmt_broadcast)

    def inspect(self) -> busload.BusLoad:
        """Each axis' drive read (identity, state, faults, units, PDOs) and its
        configuration planned; the cycle's bus load as planned."""
        cycle_us = 1000 if self.args.clock == "realtime" else 0
        for name in self.names:
            a = self.model.axis(name)
            d = inspection.inspect(self._port, a.node_id, name, a.polarity)
            configuration.plan(d, cycle_us, HEARTBEAT_TIMEOUT_MS[self.args.clock], a.torque_limit,
                               a.safety)
            self.drives.append(d)
        self.load = _bus_load(self.args, self.drives)
        return self.load

    def configure(self) -> busload.BusLoad:
        """The plan written by SDO and read back (nothing armed, nothing enabled); the bus
        load of the PDOs as the drives now hold them."""
        self.shown.phase("configuring drives")
        for d in self.drives:
            configuration.apply(self._port, d)
        self.load = _bus_load(self.args, self.drives, configured=True)
        self._port.sends_also(d.rpdo.cob_id for d in self.drives if d.rpdo is not None)
        if self.log is not None:
            self.log.echoes_of(self._port.own)
        self.record_drives()
        return self.load

    def start(self, laws: list[AxisLaw]) -> cyclic.Loop:
        """Watchdogs armed, the master's heartbeat on, NMT start: the loop that enables
        the drives and runs (from here on a signal only asks it to end)."""
        port, drives = self._port, self.drives
        for d, law in zip(drives, laws, strict=True):
            law.quantum = d.torque_quantum if law.quantum else 0.0
            configuration.apply(port, d, at_start=True)
        port.heartbeat_period = HEARTBEAT_PERIOD_S
        self.signals.hold()
        master.start(port, [d.node_id for d in drives])
        for law in laws:
            law.reset(0.0)
        cols = [AXIS_NAMES.index(d.axis) for d in drives]
        ref = self.reference.at(np.arange(self.n) * TS)[0][:, cols]
        cpr = np.array([d.counts_per_rev for d in drives], dtype=float)
        self.shown.reference(ref * cpr / (2 * np.pi),
                             [self.model.axis(d.axis).screw_constant * 2 * np.pi / c * 1e6
                              for d, c in zip(drives, cpr, strict=True)])
        self.shown.phase("enabling drives")
        args = self.args
        self.loop = cyclic.Loop(port, drives, laws, self.n, TS, args.clock == "realtime",
                                max_missing=args.max_missing, max_ignored=args.max_ignored,
                                log=self.log, reference=ref,
                                stop_requested=self.signals.requested,
                                reset_faults=args.reset_faults, alloc=self.shown.alloc)
        return self.loop

    def run(self, loop: cyclic.Loop) -> record.Record:
        """The enable phase, the control cycles and the RPDO quick stop (`cyclic.Loop`)."""
        return loop.run()

    def stop(self) -> list[str]:
        """The stop sequence of the drives armed (`master.stop`), once; the master's
        heartbeat off.  What it met, for the one stderr line."""
        if self._stopped:
            return self.problems
        self._stopped = True
        self.signals.hold()  # the stop sequence runs to its end
        touched = [d for d in self.drives if d.armed]
        if touched and self.port is not None:
            self.shown.phase("stopping drives")
            loop = self.loop
            self.problems = master.stop(self.port, touched,
                                        cycled=loop.disabled if loop is not None else set(),
                                        silent=loop.silent if loop is not None else set())
        if self.port is not None:
            self.port.heartbeat_period = None
        return self.problems

    def name_faults(self, rec: record.Record | None) -> None:
        """A stop on a drive's Fault gets the fault as the drive states it, asked once the
        drives are stopped (`master.fault_cause`)."""
        loop, port = self.loop, self.port
        if rec is None or not rec.stop_reason or loop is None or port is None:
            return
        for node in sorted(loop.faulted):
            cause = master.fault_cause(port, node, silent=node in loop.silent)
            if cause:
                rec.stop_reason += f"; {cause}"

    # --- what it leaves ----------------------------------------------------------------------

    def record_drives(self) -> None:
        if self.log is not None:
            self.log.drives(self.drives, self._port.nodes)

    def stopped_nodes(self) -> list[int]:
        return [d.node_id for d in self.drives if d.armed]

    def stop_summary(self) -> dict:
        """The summary's keys of the stop: bus load, per-drive outcome, problems."""
        out: dict = {}
        if self.load is not None:
            out["bus_load"] = self.load.as_dict()
        if self.loop is not None:
            out["stop"] = {"drives": {str(k): v for k, v in self.loop.stop_outcome.items()},
                           "silent": sorted(self.loop.silent)}
        out["stopped_nodes"] = self.stopped_nodes()
        if self.problems:
            out["stop_problems"] = self.problems
        return out

    def close_log(self, summary: dict, reason: str) -> dict | None:
        """The stop event and the summary into the recording, closed; its counts."""
        if not self._log_open or self.log is None:
            return None
        self._log_open = False
        self.log.event(0, "stop", reason, self.port.syncs if self.port is not None else 0)
        return self.log.close(summary)

    @property
    def _port(self) -> _Port:
        assert self.port is not None, "the session's bus is not open"
        return self.port


def _laws(model: machine.Machine, names: list[str], settings: list[Settings],
          reference: references.Reference, n: int) -> list[AxisLaw]:
    """Each axis' control law, designed, planned and compiled; then the heap frozen, out
    of the collector's way, since a full collection can take longer than the drives'
    heartbeat timeout: this runs before the bus is opened.  Frozen, not collected first:
    the process has run without the collector since it started (`cli.LOOP_COMMANDS`),
    and its start-up leaves little cyclic garbage."""
    laws = [AxisLaw(model.axis(name), s) for name, s in zip(names, settings, strict=True)]
    pos, vel = reference.at(AxisLaw.frame_times(n, 1))
    for name, law in zip(names, laws, strict=True):
        col = AXIS_NAMES.index(name)
        law.plan(pos[:, col], vel[:, col])
        law.warm_up()
    gc.freeze()
    return laws


def _refusal(args: argparse.Namespace, drives: list[inspection.Drive], load: busload.BusLoad
             ) -> ServohilError | None:
    """The first reason not to write anything, if any: the drives' own, then the bus
    load."""
    try:
        for d in drives:
            inspection.check(d, args.reset_faults)
    except ServohilError as exc:
        return exc
    if load.load > busload.LOAD_LIMIT and not args.force:
        return ServohilError(f"{load.line()} is above {100 * busload.LOAD_LIMIT:g} %: the "
                             "cycle would not fit reliably (a faster bus, fewer drives, or "
                             "--force)")
    return None


def _bitrate(args: argparse.Namespace) -> tuple[int, str]:
    """The bitrate for the bus-load figure, and where it came from."""
    if args.bitrate:
        return args.bitrate, "--bitrate"
    interface, channel, options = parse_bus_spec(args.bus)
    if isinstance(options.get("bitrate"), int):
        return int(options["bitrate"]), "bus spec"
    if interface == "socketcan" and channel:
        rate = _socketcan_bitrate(channel)
        if rate:
            return rate, f"{channel}'s bit timing"
    return busload.DEFAULT_BITRATE, "assumed: give --bitrate"


def _socketcan_bitrate(channel: str) -> int | None:
    """The bitrate `ip -details link show` reports for a SocketCAN interface, if any."""
    import subprocess

    try:
        out = subprocess.run(["ip", "-json", "-details", "link", "show", "dev", channel],
                             capture_output=True, text=True, timeout=2.0, check=True).stdout
        info = json.loads(out)[0]["linkinfo"]["info_data"]
        return int(info["bittiming"]["bitrate"])
    except (OSError, subprocess.SubprocessError, ValueError, KeyError, IndexError, TypeError):
        return None


def _bus_load(args: argparse.Namespace, drives: list[inspection.Drive],
              configured: bool = False) -> busload.BusLoad:
    """The frames of one cycle: SYNC, each drive's RPDO1 and TPDO1 (as planned, every
    entry counted, or once ``configured`` as the drive holds them), the master's
    heartbeat and the drives' own where they produce one."""
    frames_: list[tuple[str, int, float]] = [("SYNC", 0, 1.0)]
    for d in drives:
        if configured and d.rpdo is not None and d.tpdo is not None:
            frames_ += [(f"RPDO1 node {d.node_id}", d.rpdo.length, 1.0),
                        (f"TPDO1 node {d.node_id}", d.tpdo.length, 1.0)]
            _heartbeat_frames(frames_, d)
            continue
        rpdo = sum(_mapped_bytes(s) for s in d.steps if s.index == 0x1600 and s.subindex
                   and not s.count) if any(s.index == 0x1600 for s in d.steps) else None
        tpdo = sum(_mapped_bytes(s) for s in d.steps if s.index == 0x1A00 and s.subindex
                   and not s.count) if any(s.index == 0x1A00 for s in d.steps) else None
        frames_.append((f"RPDO1 node {d.node_id}", rpdo if rpdo is not None else
                        (d.rpdo.length if d.rpdo else 8), 1.0))
        frames_.append((f"TPDO1 node {d.node_id}", tpdo if tpdo is not None else
                        (d.tpdo.length if d.tpdo else 8), 1.0))
        _heartbeat_frames(frames_, d)
    frames_.append(("master heartbeat", 1, TS / HEARTBEAT_PERIOD_S))
    rate, source = _bitrate(args)
    return busload.BusLoad(tuple(frames_), TS, rate, source)


def _heartbeat_frames(frames_: list, d: inspection.Drive) -> None:
    hb = d.found.get(obj.PRODUCER_HEARTBEAT_TIME)
    if hb:
        frames_.append((f"heartbeat node {d.node_id}", 1, TS / (hb / 1000.0)))


def _mapped_bytes(step: configuration.Step) -> int:
    return (step.value & 0xFF) // 8


def _configuration_report(args: argparse.Namespace, drives: list[inspection.Drive],
                          model: machine.Machine, load: busload.BusLoad | None,
                          finished: str) -> dict:
    """What was read, the configuration (found, written, read back), the bus load."""
    found = []
    for d in drives:
        limit = model.axis(d.axis).torque_limit
        found.append({**d.as_dict(), "torque_limit_nm": limit,
                      "torque_limit_permille": scaling.permille_within(
                          limit, scaling.rated_torque_nm(d.rated_mnm)),
                      "configuration": [s.row() for s in d.steps]})
    return {"dry_run": finished == "dry run", "configure_only": finished == "configure only",
            "drives": found, "bus_load": load.as_dict() if load is not None else None}


def _print_configuration(args: argparse.Namespace, report: dict) -> None:
    if args.json:
        print(json.dumps(report, sort_keys=True))
        return
    written = report["configure_only"]
    for d in report["drives"]:
        for line in _drive_lines(d, written):
            print(line)
    if report["bus_load"]:
        b = report["bus_load"]
        print(busload.BusLoad(tuple((f["frame"], f["bytes"], f["per_cycle"])
                                    for f in b["frames"]),
                              b["period_s"], b["bitrate"], b["bitrate_source"]).line())
    print("configured and read back; nothing was enabled" if written
          else "dry run: nothing was written or enabled")


def _drive_lines(d: dict, written: bool) -> list[str]:
    """One drive of the configuration report: what was found, then the table."""
    ident = "/".join(v or "-" for v in d["identity"])
    history = d["error_history"]
    units = ", ".join(f"{k} {v[0]}/{v[1]}" if isinstance(v, list | tuple) else f"{k} 0x{v:02X}"
                      for k, v in d["units"].items())
    lines = [
        f"node {d['node_id']} ({d['axis']}): {d['name'] or '(no 0x1008 name)'}, device type "
        f"{d['device_type']}, modes {d['supported_modes']}, identity (vendor/product/"
        f"revision/serial) {ident}",
        f"  {d['cia402']} (statusword {d['statusword']}); error code 0x603F "
        f"{d['error_code'] or '-'}, error register 0x1001 {d['error_register'] or '-'}, "
        f"error history 0x1003 {'absent' if history is None else history or 'empty'}",
        f"  {d['counts_per_rev']} counts per motor revolution ({units}), rated torque "
        f"{d['rated_torque_mNm']} mN m; our torque limit {d['torque_limit_nm']:g} N m = "
        f"{d['torque_limit_permille']} per mille"]
    rows = d["configuration"]
    if not rows:
        return [*lines, "  configuration: nothing to write (the drive already holds it)"]
    head = ["object", "name", "found", "written" if written else "to write"]
    head += ["read back"] * written + ["why"]
    table = [head]
    for r in rows:
        if r["at_start"] and r["read_back"] is None:
            wrote = f"{r['write']} at start"
        elif written and r["read_back"] is None:
            wrote = "refused" if r["note"].startswith("left out") else "not written"
        else:
            wrote = r["write"]
        cells = [r["object"], r["name"], r["found"] if r["found"] is not None else "-", wrote]
        cells += [r["read_back"] or "-"] * written
        table.append([*cells, r["why"] + (f" [{r['note']}]" if r["note"] else "")])
    widths = [max(len(str(row[c])) for row in table) for c in range(len(head) - 1)]
    for row in table:
        cells = [str(v).ljust(w) if c < 2 else str(v).rjust(w)
                 for c, (v, w) in enumerate(zip(row[:-1], widths, strict=True))]
        lines.append("  " + "  ".join(cells) + "  " + row[-1])
    return lines


def _open_log(args, model, names, reference, n):
    """The controller's recorder, or None with --no-record."""
    if args.no_record:
        return None
    from servohil.telemetry import common, run_dir
    from servohil.telemetry.controller_log import ControllerLog

    run_id = args.run_id or run_dir.new_run_id()
    directory = run_dir.run_directory(args.log_dir, run_id)
    cols = [AXIS_NAMES.index(a) for a in names]
    ref = reference.at(np.arange(n) * TS)[0][:, cols]
    tb = common.TimeBase(args.clock == "lockstep", TS, args.run_start_ns)
    return ControllerLog(os.path.join(directory, run_dir.CONTROLLER_FILE), run_id, args, model,
                         names, ref, tb)


def _summary(args: argparse.Namespace, model: machine.Machine, reference: references.Reference,
             drives: list[inspection.Drive], settings: dict, rec: record.Record | None,
             port: MasterPort) -> dict:
    out: dict = {"drives": [d.as_dict() for d in drives]}
    if rec is not None and rec.cycles:
        t = np.arange(rec.cycles) * TS
        ref = reference.at(t)[0]
        axes = {}
        for i, d in enumerate(drives):
            col = AXIS_NAMES.index(d.axis)
            counts = d.polarity * rec.counts[: rec.cycles, i].astype(float)
            counts[rec.bridged[: rec.cycles, i]] = np.nan  # no measurement that cycle
            axes[d.axis] = AxisRun(t=t, ref=ref[:, col], cpr=d.counts_per_rev,
                                   data={"counts": counts})
        out.update(Run.of(axes, {a: model.axis(a).screw_constant for a in axes}).summary())
        out["timing"] = rec.timing(TS, args.clock == "realtime")
        out["late_tpdo"] = rec.late_tpdo
        out["bridged_tpdo"] = int(rec.bridged[: rec.cycles].sum())
        out["internal_limit_cycles"] = {d.axis: rec.limited[i] for i, d in enumerate(drives)}
    if rec is not None:
        out["stop_reason"] = rec.stop_reason
    out["frames"] = {"sent": dict(port.sent), "received": dict(port.received),
                     "ignored": dict(port.ignored), "bad": dict(port.bad),
                     "echo_filter": port.echo_filter,
                     "send_failures": dict(port.send_failures),
                     "bus_errors": dict(port.bus_errors)}
    out["emcy"] = [[node, f"0x{code:04X}"] for _t, node, code in port.emcy]
    out["threadpools"] = threadlimit.report()
    out["settings"] = {"model": model.source, "reference": reference.name,
                       "duration_s": args.duration, "clock": args.clock, "delay_cycles": 1,
                       "quantize": args.quantize,
                       "dob": {name: s.dob for name, s in settings.items()},
                       "dob_gain": args.dob_gain,
                       "dob_discretisation": args.dob_discretisation, "bus": args.bus,
                       "torque_limit_nm": {name: model.axis(name).torque_limit
                                           for name in settings}}
    return out
