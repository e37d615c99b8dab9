"""`servohil run`: the emulator and the controller as two OS processes on a fresh bus.

Each run gets its own interface-local multicast group and port (so concurrent runs never
hear each other), starts `servohil emulate`, then `servohil control`, waits for the
controller, stops the emulator with SIGTERM, and joins both JSON summaries: the
controller's figures (the same fields as `simulate`, plus timing) and the frame counts of
both sides, with the frames one side sent that the other never received.

Everything the children would refuse (references, machine files, faults, the bus spec and
whether the bus opens) is checked here, before either touches the bus: both are started
first, so that their imports (most of a run's start) overlap the check, and the
controller begins only once the check has passed and the emulator's drives listen.  A
check that fails stops them both and leaves nothing behind.  This module imports little
at the top, for the same reason.

Signals: the emulator runs in a session of its own, so the terminal's Ctrl-C reaches only
this supervisor and the controller (which shares our process group); a SIGINT or SIGTERM
sent to us is passed on to the controller.  The controller stops the drives (at any
moment, start-up included: see `servohil control`), and only then is the emulator
stopped; the partial summary is printed and one line says what happened, with exit code
130 (SIGINT) or 143 (SIGTERM).  A run interrupted before anything reached the bus leaves
no log directory behind.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from types import FrameType
from typing import TYPE_CHECKING

from servohil.argtypes import positive_int
from servohil.commands import options
from servohil.errors import ServohilError
from servohil.protocol.multicast import multicast_spec
from servohil.telemetry.run_dir import (
    CONTROLLER_FILE,
    EMULATOR_FILE,
    board_path,
    default_directory,
    new_run_id,
)

if TYPE_CHECKING:
    from servohil.commands.board import Watch
    from servohil.telemetry.rerun_view import View

EMULATOR_STOP_TIMEOUT_S = 10.0
LIVE_PERIOD_S = 0.5  # the writers flush every 0.5 s: what is new in the files
POLL_S = 0.25  # the supervisor's wait: signals, the children's health, the display
# frames the controller sends and the emulator consumes, and the other way round
# the master's heartbeat is a broadcast the drives consume only while their 0x1016 is armed
CONTROLLER_TO_EMULATOR = ("sync", "rpdo1", "nmt", "sdo_rx")
EMULATOR_TO_CONTROLLER = ("tpdo1", "sdo_tx", "emcy")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--bus", default=None,
                   help="bus spec INTERFACE[:CHANNEL][,key=value…] (default: udp_multicast "
                        "on a fresh host-local group and port, nothing leaves the host)")
    options.add_clock(p)
    p.add_argument("--fault", action="append", default=None, metavar="KEY=VALUE",
                   help="inject a fault in the emulator (repeatable; the keys: servohil "
                        "emulate --help)")
    p.add_argument("--plant", default="plant",
                   help="the emulator's true plant: a TOML file, or a shipped name (plant, "
                        "model, model_sym; default plant)")
    p.add_argument("--eds", default=None, metavar="FILE",
                   help="the emulated drives impersonate the drive of this EDS or DCF "
                        "(every axis; see servohil emulate)")
    options.add_controller_options(p)
    p.add_argument("--timeout-periods", type=positive_int, default=None, metavar="N",
                   help="the emulated drives' SYNC/RPDO watchdog in periods (0x2100; default "
                        "20: 20 ms at 1 kHz)")
    p.add_argument("--max-missing", type=positive_int, default=None, metavar="N",
                   help="cycles in a row without a drive's TPDO that the controller bridges "
                        "before it stops safely (default 10)")
    p.add_argument("--bitrate", type=positive_int, default=None, metavar="BIT_S",
                   help="the bus's bitrate for the controller's bus-load figure and check "
                        "(see servohil control)")
    p.add_argument("--force", action="store_true",
                   help="let the controller run above 80 %% bus load (see servohil control)")
    p.add_argument("--log-dir", default=None,
                   help="where the run's recordings go (default: logs/<run-id>/)")
    p.add_argument("--no-record", action="store_true", help="write no recordings")
    p.add_argument("--rerun", action="store_true",
                   help="stream the run live to a rerun viewer we spawn")
    p.add_argument("--rerun-connect", default=None, metavar="URL",
                   help="stream live to a running viewer (rerun+http://HOST:PORT/proxy)")
    p.add_argument("--rerun-save", default=None, metavar="FILE.rrd",
                   help="write the rerun recording to a file (headless)")
    options.add_cache_option(p)
    p.add_argument("--json", action="store_true", help="print one JSON summary object")


def _check_options(args: argparse.Namespace) -> None:
    """What the options alone tell, before anything starts."""
    if not args.duration > 0:
        raise ServohilError(f"--duration must be > 0, got {args.duration}")
    if (args.rerun or args.rerun_connect or args.rerun_save) and args.no_record:
        raise ServohilError("--rerun needs the recording: drop --no-record")


def _given(args: argparse.Namespace) -> set[str]:
    """The options whose values are not `add_arguments`' defaults."""
    p = argparse.ArgumentParser(add_help=False)
    add_arguments(p)
    defaults = vars(p.parse_args([]))
    return {k for k, v in vars(args).items() if k in defaults and v != defaults[k]}


def _check_inputs(args: argparse.Namespace) -> None:
    """Fail fast, in this process, on what the children would reject, of what the user
    gave: the defaults are the package's own (its tests load them), and checking them
    would only take CPU from the children's start."""
    given = _given(args)
    if given & {"plant", "eds"}:
        from servohil.emulator.dictionary import dictionaries
        from servohil.plant import machine

        dictionaries(machine.load(args.plant), args.eds)
    if "model" in given:
        from servohil.plant import machine

        machine.load(args.model)
    if "reference" in given:
        from servohil.controller import references

        references.get(args.reference)
    if args.fault:
        from servohil.emulator import faults

        faults.parse(args.fault)
    if args.bus is not None:  # the spec's keys, then whether it opens at all
        from servohil.protocol.bus import open_bus, resolve

        resolve(args.bus)
        open_bus(args.bus).shutdown()


# --- the children's command lines -------------------------------------------------------


@dataclass
class Plan:
    """What `main` starts: the run's id, bus, log directory, the controller's progress
    board (what the display draws, and the phase an interruption names) and both argvs."""

    run_id: str
    bus: str
    log_dir: str | None
    board: str
    emulator: list[str] = field(default_factory=list)
    controller: list[str] = field(default_factory=list)


def plan(args: argparse.Namespace) -> Plan:
    run_id = new_run_id()
    log_dir = None if args.no_record else os.path.abspath(
        args.log_dir or default_directory(run_id))
    p = Plan(run_id, args.bus or multicast_spec(run_id), log_dir, board_path(run_id))
    log_args = ["--no-record"] if log_dir is None else [
        "--log-dir", log_dir, "--run-id", run_id, "--run-start-ns", str(time.time_ns())]
    py = [sys.executable, "-m", "servohil"]
    p.emulator = [*py, "emulate", "--bus", p.bus, "--plant", args.plant, "--clock",
                  args.clock, "--json", *log_args]
    for fault in args.fault or []:
        p.emulator += ["--fault", fault]
    if args.timeout_periods:
        p.emulator += ["--timeout-periods", str(args.timeout_periods)]
    if args.eds:
        p.emulator += ["--eds", os.path.abspath(args.eds)]
    p.controller = [*py, "control", "--bus", p.bus, "--model", args.model, "--reference",
                    args.reference, "--duration", repr(args.duration), "--clock", args.clock,
                    "--dob-gain", args.dob_gain, "--dob-discretisation",
                    args.dob_discretisation, "--quantize", args.quantize, "--json", *log_args]
    if args.dob:
        p.controller += ["--dob", args.dob]
    if args.max_missing:
        p.controller += ["--max-missing", str(args.max_missing)]
    if args.no_cache:
        p.controller.append("--no-cache")
    if args.bitrate:
        p.controller += ["--bitrate", str(args.bitrate)]
    if args.force:
        p.controller.append("--force")
    p.controller += ["--progress", p.board]
    return p


# --- supervising them ---------------------------------------------------------------------


class _Signals:
    """SIGINT and SIGTERM while `run` supervises: remembered, and passed on to the
    controller at once (the terminal's SIGINT reaches it too: a second one is harmless,
    the controller's stop sequence is never cut short)."""

    def __init__(self, phase: Callable[[], str | None] = lambda: None) -> None:
        self.first: str | None = None
        self.phase: str | None = None  # the controller's, when the first signal came
        self._phase_of = phase
        self.controller: subprocess.Popen | None = None
        self._old = {s: signal.signal(s, self._on) for s in (signal.SIGINT, signal.SIGTERM)}

    def _on(self, signum: int, _frame: FrameType | None) -> None:
        if self.first is None:
            self.first = signal.Signals(signum).name
            self.phase = self._phase_of()
        c = self.controller
        if c is not None and c.poll() is None:
            with contextlib.suppress(OSError):
                c.send_signal(signum)

    def restore(self) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)


@dataclass
class Outcome:
    """How the children ended: exit codes, output, and what this supervisor saw."""

    controller: tuple[int | None, str, str] = (None, "", "")
    emulator: tuple[int | None, str, str] = (None, "", "")
    emulator_died: bool = False  # it exited before we stopped it


def _live_feed(args: argparse.Namespace, p: Plan) -> View | None:
    if not (args.rerun or args.rerun_connect or args.rerun_save):
        return None
    from servohil.telemetry.rerun_view import View, stream

    return View(stream("servohil", p.run_id, save=args.rerun_save,
                       connect=args.rerun_connect, spawn=args.rerun))


def _feed(live: View, log_dir: str) -> None:
    """What is new in the growing recordings, to rerun (in this process: the control loop
    pays nothing); a file not yet there, or without a whole chunk yet, waits."""
    from servohil.telemetry import reader

    path, emu = os.path.join(log_dir, CONTROLLER_FILE), os.path.join(log_dir, EMULATOR_FILE)
    with contextlib.suppress(Exception):
        live.send(reader.read(path), reader.read(emu) if os.path.exists(emu) else None)


@dataclass
class Children:
    """The two processes of a run, and the pipes between them.

    The emulator writes a line on its pipe once its drives listen; the controller,
    started at once (its imports and design overlap the emulator's start and this
    supervisor's check), waits for a line on its own before its first NMT reset, so
    that every run starts alike (lockstep logs repeat).  `release` passes the
    emulator's line on once the inputs are checked (the end of file too, where the
    emulator died first)."""

    emulator: subprocess.Popen[str]
    controller: subprocess.Popen[str] | None
    ready: int  # read end of the emulator's pipe
    gate: int  # write end of the controller's

    def release(self) -> None:
        threading.Thread(target=_pass_on, args=(self.ready, self.gate), daemon=True,
                         name="servohil-run-gate").start()

    def stop(self) -> None:
        """Both stopped (SIGTERM, then SIGKILL) before the controller was released: it
        has touched nothing, and each leaves its recording closed."""
        for child in (self.controller, self.emulator):
            if child is not None and child.poll() is None:
                child.terminate()
        for child in (self.controller, self.emulator):
            if child is not None:
                try:
                    child.communicate(timeout=EMULATOR_STOP_TIMEOUT_S)
                except subprocess.TimeoutExpired:
                    child.kill()
                    child.communicate()
        for fd in (self.ready, self.gate):
            with contextlib.suppress(OSError):
                os.close(fd)


def _pass_on(ready: int, gate: int) -> None:
    try:
        line = os.read(ready, 64)  # a line, or b"" at the end of file
        if line:
            with contextlib.suppress(OSError):  # the controller is gone already
                os.write(gate, line)
    finally:
        os.close(ready)
        os.close(gate)


def start(p: Plan, signals: _Signals) -> Children:
    """The emulator, then the controller (unless a signal came first)."""
    ready_r, ready_w = os.pipe()
    gate_r, gate_w = os.pipe()
    try:
        emulator = subprocess.Popen([*p.emulator, "--ready-fd", str(ready_w)],
                                    stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                    stdin=subprocess.DEVNULL, text=True,
                                    start_new_session=True, pass_fds=(ready_w,))
    except BaseException:
        for fd in (ready_r, gate_r, gate_w):
            os.close(fd)
        raise
    finally:
        os.close(ready_w)
    children = Children(emulator, None, ready_r, gate_w)
    try:
        if signals.first is None:
            children.controller = subprocess.Popen(
                [*p.controller, "--wait-fd", str(gate_r)], stdout=subprocess.PIPE,
                stderr=subprocess.PIPE, stdin=subprocess.DEVNULL, text=True,
                pass_fds=(gate_r,))
            signals.controller = children.controller
    except BaseException:
        children.stop()
        raise
    finally:
        os.close(gate_r)
    return children


def supervise(args: argparse.Namespace, p: Plan, children: Children, signals: _Signals,
              watch: Watch) -> Outcome:
    """Release the controller, wait for it, then stop the emulator."""
    out = Outcome()
    emulator, controller = children.emulator, children.controller
    try:
        children.release()
        live = _live_feed(args, p)
        if controller is not None:
            out.controller = _wait(controller, emulator, live, p, watch, out)
        watch.poll(None, "stopping the emulator…")
        if emulator.poll() is None:
            emulator.send_signal(signal.SIGTERM)
        try:
            e_out, e_err = emulator.communicate(timeout=EMULATOR_STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            emulator.kill()
            e_out, e_err = emulator.communicate()
            e_err += (f"\nthe emulator did not stop within {EMULATOR_STOP_TIMEOUT_S:g} s "
                      "of SIGTERM; killed")
        out.emulator = (emulator.returncode, e_out, e_err)
        if live is not None and p.log_dir:
            _feed(live, p.log_dir)
            live.rr.flush()
    finally:
        signals.controller = None
        for child in (controller, emulator):  # only if this supervisor itself failed
            if child is not None and child.poll() is None:
                child.kill()
                child.wait()
    return out


def _wait(controller: subprocess.Popen[str], emulator: subprocess.Popen[str], live: View | None,
          p: Plan, watch: Watch,
          out: Outcome) -> tuple[int | None, str, str]:
    """The controller's (exit code, stdout, stderr) once it exits; meanwhile the display,
    the live feed, and a look at the emulator: if it dies, the controller is stopped."""
    next_feed = time.monotonic() + LIVE_PERIOD_S
    while True:
        try:
            c_out, c_err = controller.communicate(timeout=POLL_S)
            return controller.returncode, c_out, c_err
        except subprocess.TimeoutExpired:
            pass
        watch.poll(p.board)
        if not out.emulator_died and emulator.poll() is not None:
            out.emulator_died = True  # the drives are gone: nothing left to control
            with contextlib.suppress(OSError):
                controller.send_signal(signal.SIGTERM)
        if live is not None and p.log_dir and time.monotonic() >= next_feed:
            t = time.monotonic()
            _feed(live, p.log_dir)
            next_feed = time.monotonic() + max(LIVE_PERIOD_S, 5 * (time.monotonic() - t))


# --- what it says ----------------------------------------------------------------------


def _last_line(text: str) -> str:
    line = (text.strip().splitlines() or [""])[-1]
    for prefix in ("servohil: error: ", "servohil control: ", "servohil emulate: "):
        line = line.removeprefix(prefix)
    return line


def failure_line(out: Outcome) -> str:
    """One line for children that failed: the controller's reason, and the emulator's if
    it said something else (the same error from both is given once)."""
    code, _o, c_err = out.controller
    e_code, _eo, e_err = out.emulator
    ctl, emu = _last_line(c_err), _last_line(e_err)
    if out.emulator_died:
        why = emu or f"exit {e_code}"
        return f"the emulator stopped (exit {e_code}): {why}" + (
            f"; controller: {ctl}" if ctl and ctl != emu else "")
    line = f"controller failed (exit {code}): {ctl or 'no output'}"
    if emu and emu != ctl and e_code not in (0, None):
        line += f"; emulator: {emu}"
    return line


def merge(c: dict, emu: dict, p: Plan) -> dict:
    """The controller's summary with the emulator's, frames lost either way."""
    cf = c.get("frames", {})
    ef = dict(emu.get("frames", {}))
    ef["received"] = _rename(ef.get("received", {}), _EMULATOR_RECEIVED)
    ef["sent"] = _rename(ef.get("sent", {}), _EMULATOR_SENT)
    c["frames"] = {
        "controller": cf, "emulator": ef,
        "lost": {"controller_to_emulator": _lost(cf.get("sent", {}), ef.get("received", {}),
                                                 CONTROLLER_TO_EMULATOR),
                 "emulator_to_controller": _lost(ef.get("sent", {}), cf.get("received", {}),
                                                 EMULATOR_TO_CONTROLLER)}}
    c["run_id"] = p.run_id
    c["log_dir"] = p.log_dir
    c["bus"] = p.bus
    c["emulator"] = {k: v for k, v in emu.items() if k != "frames"}
    return c


# the emulator's names for the classes it counts, in busio.cob_class terms
_EMULATOR_RECEIVED = {"rpdo": "rpdo1", "sdo": "sdo_rx"}
_EMULATOR_SENT = {"tpdo": "tpdo1", "sdo": "sdo_tx", "bootup": "heartbeat"}


def _rename(counts: dict, names: dict) -> dict:
    out: dict = {}
    for k, v in counts.items():
        out[names.get(k, k)] = out.get(names.get(k, k), 0) + v
    return out


def _lost(sender: dict, receiver: dict, classes: Iterable[str]) -> dict:
    return {c: max(sender.get(c, 0) - receiver.get(c, 0), 0) for c in classes
            if sender.get(c, 0)}


def _json(text: str) -> dict | None:
    try:
        value = json.loads(text) if text.strip() else None
    except json.JSONDecodeError:
        return None
    return value if isinstance(value, dict) else None


def _forget(log_dir: str | None, existed: bool) -> None:
    """Remove the recordings of a run that never reached the bus (and its directory, if
    this run made it and nothing else is in it)."""
    if log_dir is None or not os.path.isdir(log_dir):
        return
    for name in (CONTROLLER_FILE, EMULATOR_FILE):
        for path in (name, name + ".unfinished"):
            with contextlib.suppress(OSError):
                os.remove(os.path.join(log_dir, path))
    if not existed:
        with contextlib.suppress(OSError):
            os.rmdir(log_dir)


START_UP = (None, "starting", "designing the observer", "opening the bus")


def interrupted_line(name: str, s: dict | None, phase: str | None, elapsed: float,
                     log_dir: str | None, duration: float) -> str:
    """The one line of an interrupted run: how far it got, the drives, the log.
    ``phase``: the controller's when the signal came (its summary says, where it printed
    one; else its board)."""
    phase = (s or {}).get("interrupted_during", phase)
    cycles = (s or {}).get("timing", {}).get("cycles", 0)
    if cycles:
        when = f"after {cycles * 1e-3:.1f} s of {duration:g} s"
        if phase in ("stopping drives", "done"):
            when += ", while stopping"
    elif phase in START_UP:
        when = f"after {elapsed:.1f} s, during start-up"
    else:
        when = f"after {elapsed:.1f} s, while {phase}"
    drives = "drives stopped" if (s or {}).get("stopped_nodes") else "nothing was enabled"
    if s is None or log_dir is None:
        log = "nothing recorded" if log_dir is not None else "not recorded"
    else:
        from servohil.commands.summary import shown_dir

        log = f"log at {shown_dir(log_dir)}"
    return f"interrupted by {name} {when}; {drives}; {log}"


def main(args: argparse.Namespace) -> int:
    t0 = time.monotonic()
    watch: Watch | None = None
    signals = _Signals(lambda: None if watch is None else watch.phase())
    p: Plan | None = None
    out = Outcome()
    existed = False
    try:
        _check_options(args)
        p = plan(args)
        existed = p.log_dir is not None and os.path.exists(p.log_dir)
        children = start(p, signals) if signals.first is None else None
        if children is not None:
            try:
                from servohil.commands import board

                watch = board.Watch()
                watch.poll(None, "checking the inputs…")
                _check_inputs(args)
            except BaseException:
                children.stop()
                _forget(p.log_dir, existed)
                raise
            watch.poll(None, "starting the emulator and the controller…")
            out = supervise(args, p, children, signals, watch)
    finally:
        if watch is not None:
            watch.close()
        signals.restore()
        if p is not None:
            with contextlib.suppress(OSError):
                os.unlink(p.board)
    return _report(args, p, out, existed, signals, time.monotonic() - t0)


def _report(args: argparse.Namespace, p: Plan | None, out: Outcome, existed: bool,
            signals: _Signals,
            elapsed: float) -> int:
    """Print the summary and the one line; the exit code."""
    code, c_out, _c_err = out.controller
    s = _json(c_out)
    interrupted = signals.first or (None if out.emulator_died else
                                  {130: "SIGINT", 143: "SIGTERM"}.get(code or 0))
    if interrupted:
        log_dir = None if p is None else p.log_dir
        if s is None or p is None:  # nothing reached the bus
            _forget(log_dir, existed)
        else:
            s = merge(s, _json(out.emulator[1]) or {}, p)
            s["stop_reason"] = s.get("stop_reason") or f"interrupted by {interrupted}"
            _print(args, s)
        line = interrupted_line(interrupted, s, signals.phase, elapsed, log_dir, args.duration)
        print(f"servohil run: {line}", file=sys.stderr)
        return 128 + int(signal.Signals[interrupted])
    if code not in (0, 1) or s is None or out.emulator_died or p is None:
        raise ServohilError(failure_line(out))
    s = merge(s, _json(out.emulator[1]) or {}, p)
    _print(args, s)
    if code:
        from servohil.commands.summary import late_answers, shown_dir

        where = f"; log at {shown_dir(p.log_dir)}" if p.log_dir else ""
        why = late_answers(s)
        late = f" ({why})" if why else ""
        print(f"servohil run: stopped early: {s.get('stop_reason')}{late}{where}",
              file=sys.stderr)
    return code or 0


def _print(args: argparse.Namespace, s: dict) -> None:
    if args.json:
        print(json.dumps(s, sort_keys=True))
        return
    from servohil.commands.summary import run_text

    print(run_text(s))
