"""`servohil control`: the controller process, a CiA 402 master running PTC + DOB at 1 kHz.

Boot the drives, check identity and scaling, configure mode 10 and the watchdogs,
enable, run the cyclic loop with delay = 1 cycle, then zero torque, quick stop,
disable and NMT pre-operational.  Exit 0 after a clean run; 1 when the run was cut
short (a drive faulted or went silent); 2 for bad input or a drive that cannot be used;
130 after SIGINT and 143 after SIGTERM (128 + the signal's number).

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
from collections.abc import Iterator
from dataclasses import replace

import numpy as np

from servohil import threadlimit
from servohil.argtypes import positive_float, positive_int
from servohil.commands.options import add_cache_option
from servohil.commands.summary import summary_text
from servohil.controller import cyclic, master, references
from servohil.controller.busio import MasterPort
from servohil.controller.law import TS, AxisLaw, settings_for
from servohil.controller.tracking import AxisRun, Run
from servohil.errors import ServohilError
from servohil.plant import machine
from servohil.protocol.bus import open_bus
from servohil.telemetry.common import add_log_arguments

HEARTBEAT_PERIOD_S = 0.02
HEARTBEAT_TIMEOUT_MS = 200


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--bus", default="udp_multicast", help="bus spec INTERFACE[:CHANNEL][,k=v]")
    p.add_argument("--model", default="model", help="the controller's model (TOML or name)")
    p.add_argument("--reference", default="paper1",
                   help="paper1, paper2, circle, or a CSV file of t, x, y [rad]")
    p.add_argument("--duration", type=positive_float, default=30.0, help="seconds")
    p.add_argument("--clock", choices=("lockstep", "realtime"), default="realtime")
    p.add_argument("--dob", choices=("none", "sym", "asym"), default=None)
    p.add_argument("--dob-gain", choices=("poly", "exact"), default="poly")
    p.add_argument("--dob-discretisation", choices=("seed", "exact"), default="exact")
    p.add_argument("--quantize", choices=("round", "shaped"), default="shaped",
                   help="how the controller rounds torque to the bus's per-mille steps")
    p.add_argument("--torque-limit", type=positive_float, default=None, metavar="NM",
                   help="cap every axis' torque command at NM [N m]: lowers the model "
                        "file's [axes.<name>.safety] torque_limit (default there: "
                        "max_torque), never raises it; for a first run on a real drive")
    p.add_argument("--max-missing", type=positive_int, default=cyclic.MAX_MISSING, metavar="N",
                   help="stop safely after N cycles in a row without a drive's TPDO (fewer "
                        "are bridged from the observer; default %(default)s)")
    p.add_argument("--boot-timeout", type=positive_float, default=10.0)
    p.add_argument("--dry-run", action="store_true",
                   help="boot the drives, read identity, scaling and state back, enable "
                        "nothing, and print what was found")
    add_log_arguments(p)
    add_cache_option(p)
    p.add_argument("--json", action="store_true", help="print one JSON summary object")


class _Stop(BaseException):
    """SIGINT/SIGTERM before the drives were started (BaseException, like
    KeyboardInterrupt, so that no ``except Exception`` on the way swallows it)."""


class _DryRunDone(Exception):
    """The dry run has read everything it reads; nothing is enabled."""


class _Signals:
    """SIGINT and SIGTERM for the whole command.

    While ``interrupting``, the first signal raises `_Stop` wherever the main thread
    is; after that, or after `hold`, a signal is only remembered (`first`), for the
    cyclic loop to see at its next cycle and for the exit code.
    """

    NAMES = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.first: str | None = None
        self.interrupting = True
        self.deferring = False
        self._old = {s: signal.signal(s, self._on_signal) for s in self.NAMES}

    def _on_signal(self, signum: int, _frame) -> None:
        name = signal.Signals(signum).name
        self.first = self.first or name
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

    def __init__(self, bus, node_ids, signals: _Signals) -> None:
        super().__init__(bus, node_ids)
        self.signals = signals

    def read(self, node, index, subindex, data_type):
        with self.signals.deferred():
            return super().read(node, index, subindex, data_type)

    def write(self, node, index, subindex, data_type, value) -> None:
        with self.signals.deferred():
            super().write(node, index, subindex, data_type, value)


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
    model = capped(machine.load(args.model), args.torque_limit)
    reference = references.get(args.reference)
    names = [a for a in ("x", "y") if a in model.axes]
    laws = [AxisLaw(model.axis(name),
                    settings_for(model.axis(name), model.source, args.dob,
                                 exact_gain=args.dob_gain == "exact", delay=1,
                                 quantize=args.quantize, discretisation=args.dob_discretisation))
            for name in names]
    n = round(args.duration / TS)
    tf = AxisLaw.frame_times(n, 1)
    pos, vel = reference.at(tf)
    for name, law in zip(names, laws, strict=True):
        col = ("x", "y").index(name)
        law.plan(pos[:, col], vel[:, col])
        law.warm_up()
    # a full collection can take longer than the drives' heartbeat timeout: do it now, before
    # any watchdog is armed, and keep what is built out of later collections
    gc.collect()
    gc.freeze()
    log = bus = port = None
    drives: list[master.Drive] = []
    touched: list[master.Drive] = []  # configured (watchdogs armed): they get the stop
    rec = None
    cycling = False  # the cyclic phase began: a drive may be enabled
    failure: ServohilError | None = None
    problems: list[str] = []  # met by the stop sequence: reported on the one stderr line
    try:
        log = _open_log(args, model, names, reference, n)
        bus = open_bus(args.bus)
        port = _Port(bus, [model.axis(a).node_id for a in names], signals)
        if log is not None:
            log.echoes_of(port.own)
            port.on_frame = log.frame
            log.event(0, "start", " ".join(sys.argv[1:]))
        master.boot(port, args.boot_timeout)
        for name in names:
            drives.append(master.inspect(port, model.axis(name).node_id, name))
        port.sends_also(d.rpdo.cob_id for d in drives if d.rpdo is not None)
        if log is not None:
            log.echoes_of(port.own)
            log.drives(drives, port.nodes)
        if args.dry_run:
            for d in drives:
                d.state = master.read_state(port, d.node_id)
            raise _DryRunDone
        for d, law in zip(drives, laws, strict=True):
            law.quantum = d.torque_quantum if law.quantum else 0.0
            touched.append(d)
            master.configure(port, d, 1000 if args.clock == "realtime" else 0,
                             HEARTBEAT_TIMEOUT_MS, model.axis(d.axis).safety)
        port.heartbeat_period = HEARTBEAT_PERIOD_S
        signals.hold()  # from the NMT start on, a signal ends the loop at its next cycle
        master.start(port, [d.node_id for d in drives])
        for law in laws:
            law.reset(0.0)
        cols = [("x", "y").index(d.axis) for d in drives]
        cycling = True
        rec = cyclic.run(port, drives, laws, n, TS, args.clock == "realtime",
                         max_missing=args.max_missing, log=log,
                         reference=reference.at(np.arange(n) * TS)[0][:, cols],
                         stop_requested=signals.requested)
    except _DryRunDone:
        pass
    except _Stop:
        pass  # signals.first says which
    except ServohilError as exc:
        failure = exc
        raise
    finally:
        signals.hold()  # the stop sequence runs to its end
        if touched:
            if cycling:  # torque zero at the next SYNC, before the quick stop over SDO
                cyclic.zero_torque(port, touched if rec is None else
                                   [d for d, on in zip(drives, rec.enabled, strict=True) if on])
            problems = master.stop(port, [d.node_id for d in touched])
            if problems and failure is not None:  # one line: the failure, then these
                failure.args = (f"{failure}; while stopping: {'; '.join(problems)}",)
        if port is not None:
            port.heartbeat_period = None
        if bus is not None:
            bus.shutdown()
        if log is not None and (failure is not None or port is None):
            log.event(0, "stop", f"error: {failure}" if failure else "interrupted",
                      port.syncs if port is not None else 0)
            log.close({"error": str(failure)} if failure else {"stop_reason": "interrupted"})
    interrupted = signals.first
    if port is None:  # interrupted while the bus was being opened
        raise _Stop(interrupted)
    if args.dry_run and interrupted is None:
        if log is not None:
            log.event(0, "stop", "dry run", port.syncs)
            log.close({"dry_run": [d.as_dict() for d in drives]})
        return _dry_run_report(args, drives, model)
    summary = _summary(args, model, reference, drives, laws, rec, port)
    if problems:
        summary["stop_problems"] = problems
    if interrupted:
        summary["stop_reason"] = f"interrupted by {interrupted}"
    if log is not None:
        log.event(0, "stop", summary.get("stop_reason") or "end", port.syncs)
        summary["recording"] = log.close(summary)
    print(json.dumps(summary, sort_keys=True) if args.json else summary_text(summary))
    also = f"; while stopping: {'; '.join(problems)}" if problems else ""
    if rec is not None and rec.stop_reason:
        print(f"servohil control: stopped: {rec.stop_reason}{also}", file=sys.stderr)
        return 1
    if interrupted:
        what = "drives stopped" if touched else "nothing was enabled"
        print(f"servohil control: interrupted by {interrupted}; {what}{also}", file=sys.stderr)
        return exit_code(interrupted)
    return 0


def _dry_run_report(args, drives: list[master.Drive], model: machine.Machine) -> int:
    """What was read back, and the torque limit an enabled run would command within."""
    found = []
    for d in drives:
        limit = model.axis(d.axis).torque_limit
        found.append({**d.as_dict(), "cia402": d.state, "torque_limit_nm": limit,
                      "torque_limit_permille": int(limit / d.torque_quantum)})
    if args.json:
        print(json.dumps({"dry_run": True, "drives": found}, sort_keys=True))
    else:
        for d in found:
            print(f"node {d['node_id']} ({d['axis']}): {d['name']}, device type "
                  f"{d['device_type']}, modes {d['supported_modes']}, identity (vendor/product/"
                  f"revision/serial) {'/'.join(d['identity'])}, {d['counts_per_rev']} "
                  f"counts/rev, rated {d['rated_torque_mNm']} mN m, max "
                  f"{d['max_torque_permille']} per mille, "
                  f"{d['cia402']}; our torque limit {d['torque_limit_nm']:g} N m = "
                  f"{d['torque_limit_permille']} per mille")
        print("dry run: nothing was enabled")
    return 0


def _open_log(args, model, names, reference, n):
    """The controller's recorder, or None with --no-record."""
    if args.no_record:
        return None
    from servohil.telemetry import common
    from servohil.telemetry.controller_log import ControllerLog

    run_id = args.run_id or common.new_run_id()
    directory = common.run_directory(args.log_dir, run_id)
    cols = [("x", "y").index(a) for a in names]
    ref = reference.at(np.arange(n) * TS)[0][:, cols]
    tb = common.TimeBase(args.clock == "lockstep", TS, args.run_start_ns)
    return ControllerLog(os.path.join(directory, common.CONTROLLER_FILE), run_id, args, model,
                         names, ref, tb)


def _summary(args, model, reference, drives, laws, rec, port: MasterPort) -> dict:
    out: dict = {"drives": [d.as_dict() for d in drives]}
    if rec is not None and rec.cycles:
        t = np.arange(rec.cycles) * TS
        ref = reference.at(t)[0]
        axes = {}
        for i, d in enumerate(drives):
            col = ("x", "y").index(d.axis)
            counts = rec.counts[: rec.cycles, i].astype(float)
            counts[rec.bridged[: rec.cycles, i]] = np.nan  # no measurement that cycle
            axes[d.axis] = AxisRun(t=t, ref=ref[:, col], cpr=d.counts_per_rev,
                                   data={"counts": counts})
        out.update(Run.of(axes, {a: model.axis(a).screw_constant for a in axes}).summary())
        out["timing"] = rec.timing(TS, args.clock == "realtime")
        out["stop_reason"] = rec.stop_reason
        out["late_tpdo"] = rec.late_tpdo
        out["bridged_tpdo"] = int(rec.bridged[: rec.cycles].sum())
    out["frames"] = {"sent": dict(port.sent), "received": dict(port.received),
                     "ignored": dict(port.ignored), "bad": dict(port.bad),
                     "echo_filter": port.echo_filter}
    out["emcy"] = [[node, f"0x{code:04X}"] for _t, node, code in port.emcy]
    out["threadpools"] = threadlimit.report()
    out["settings"] = {"model": model.source, "reference": reference.name,
                       "duration_s": args.duration, "clock": args.clock, "delay_cycles": 1,
                       "quantize": args.quantize,
                       "dob": {law.axis.name: law.settings.dob for law in laws},
                       "dob_gain": args.dob_gain,
                       "dob_discretisation": args.dob_discretisation, "bus": args.bus,
                       "torque_limit_nm": {law.axis.name: law.axis.torque_limit
                                           for law in laws}}
    return out
