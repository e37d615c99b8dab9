"""`servohil run`: the emulator and the controller as two OS processes on a fresh bus.

Each run gets its own interface-local multicast group and port (so concurrent runs never
hear each other), starts `servohil emulate`, then `servohil control`, waits for the
controller, stops the emulator with SIGTERM, and joins both JSON summaries: the
controller's figures (the same fields as `simulate`, plus timing) and the frame counts of
both sides, with the frames one side sent that the other never received.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import subprocess
import sys
import time

from servohil.argtypes import positive_int
from servohil.commands.options import add_cache_option
from servohil.errors import ServohilError
from servohil.protocol.bus import multicast_spec
from servohil.telemetry.common import CONTROLLER_FILE, EMULATOR_FILE, new_run_id, run_directory

EMULATOR_STOP_TIMEOUT_S = 10.0
LIVE_PERIOD_S = 0.5  # the writers flush every 0.5 s: what is new in the files
# frames the controller sends and the emulator consumes, and the other way round
# the master's heartbeat is a broadcast the drives consume only while their 0x1016 is armed
CONTROLLER_TO_EMULATOR = ("sync", "rpdo1", "nmt", "sdo_rx")
EMULATOR_TO_CONTROLLER = ("tpdo1", "sdo_tx", "emcy")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--bus", default=None,
                   help="bus spec (default: udp_multicast on a fresh host-local group/port)")
    p.add_argument("--clock", choices=("lockstep", "realtime"), default="realtime")
    p.add_argument("--fault", action="append", default=None, metavar="KEY=VALUE",
                   help="inject a fault in the emulator (repeatable; see servohil emulate)")
    p.add_argument("--plant", default="plant", help="the emulator's true plant (TOML or name)")
    p.add_argument("--eds", default=None, metavar="FILE",
                   help="the emulated drives impersonate the drive of this EDS or DCF "
                        "(every axis; see servohil emulate)")
    p.add_argument("--model", default="model", help="the controller's model (TOML or name)")
    p.add_argument("--reference", default="paper1",
                   help="paper1, paper2, circle, or a CSV file of t, x, y [rad]")
    p.add_argument("--duration", type=float, default=30.0, help="seconds")
    p.add_argument("--dob", choices=("none", "sym", "asym"), default=None)
    p.add_argument("--dob-gain", choices=("poly", "exact"), default="poly")
    p.add_argument("--dob-discretisation", choices=("seed", "exact"), default="exact")
    p.add_argument("--quantize", choices=("round", "shaped"), default="shaped")
    p.add_argument("--timeout-periods", type=positive_int, default=None, metavar="N",
                   help="the emulated drives' SYNC/RPDO watchdog in periods (0x2100; see "
                        "servohil emulate)")
    p.add_argument("--max-missing", type=positive_int, default=None, metavar="N",
                   help="the controller's bound on TPDOs missing in a row (see servohil "
                        "control)")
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
    add_cache_option(p)
    p.add_argument("--json", action="store_true", help="print one JSON summary object")


def _check_inputs(args: argparse.Namespace) -> None:
    """Fail fast, in this process, on what the children would reject."""
    from servohil.controller import references
    from servohil.plant import machine

    if not args.duration > 0:
        raise ServohilError(f"--duration must be > 0, got {args.duration}")
    from servohil.emulator import faults
    from servohil.emulator.dictionary import dictionaries

    dictionaries(machine.load(args.plant), args.eds)
    machine.load(args.model)
    references.get(args.reference)
    faults.parse(args.fault)


# the emulator's names for the classes it counts, in busio.cob_class terms
_EMULATOR_RECEIVED = {"rpdo": "rpdo1", "sdo": "sdo_rx"}
_EMULATOR_SENT = {"tpdo": "tpdo1", "sdo": "sdo_tx", "bootup": "heartbeat"}


def _rename(counts: dict, names: dict) -> dict:
    out: dict = {}
    for k, v in counts.items():
        out[names.get(k, k)] = out.get(names.get(k, k), 0) + v
    return out


def _lost(sender: dict, receiver: dict, classes) -> dict:
    return {c: max(sender.get(c, 0) - receiver.get(c, 0), 0) for c in classes
            if sender.get(c, 0)}


def _wait(controller: subprocess.Popen, live, log_dir: str | None) -> tuple[str, str]:
    """The controller's output once it exits; meanwhile, with ``live``, feed rerun from
    its growing recording (in this process, so the control loop pays nothing): every
    LIVE_PERIOD_S, or five times as long as the last read took."""
    if live is None:
        return controller.communicate()
    from servohil.telemetry import reader

    path = os.path.join(log_dir, CONTROLLER_FILE)
    emu_path = os.path.join(log_dir, EMULATOR_FILE)
    period = LIVE_PERIOD_S
    while True:
        try:
            out = controller.communicate(timeout=period)
            break
        except subprocess.TimeoutExpired:
            t = time.monotonic()
            # a file not yet there, or without a whole chunk yet: try again next time
            with contextlib.suppress(Exception):
                live.send(reader.read(path),
                          reader.read(emu_path) if os.path.exists(emu_path) else None)
            period = max(LIVE_PERIOD_S, 5 * (time.monotonic() - t))
    live.send(reader.read(path), reader.read(emu_path) if os.path.exists(emu_path) else None)
    live.rr.flush()
    return out


def main(args: argparse.Namespace) -> int:
    _check_inputs(args)
    run_id = new_run_id()
    spec = args.bus or multicast_spec(run_id)
    log_args: list[str] = ["--no-record"]
    log_dir = None
    if not args.no_record:
        log_dir = os.path.abspath(run_directory(args.log_dir, run_id))
        log_args = ["--log-dir", log_dir, "--run-id", run_id, "--run-start-ns",
                    str(time.time_ns())]
    py = [sys.executable, "-m", "servohil"]
    emulator_cmd = [*py, "emulate", "--bus", spec, "--plant", args.plant, "--clock", args.clock,
                    "--json", *log_args]
    for fault in args.fault or []:
        emulator_cmd += ["--fault", fault]
    if args.timeout_periods:
        emulator_cmd += ["--timeout-periods", str(args.timeout_periods)]
    if args.eds:
        emulator_cmd += ["--eds", os.path.abspath(args.eds)]
    controller_cmd = [*py, "control", "--bus", spec, "--model", args.model, "--reference",
                      args.reference, "--duration", repr(args.duration), "--clock", args.clock,
                      "--dob-gain", args.dob_gain, "--dob-discretisation",
                      args.dob_discretisation, "--quantize", args.quantize, "--json"]
    if args.dob:
        controller_cmd += ["--dob", args.dob]
    if args.max_missing:
        controller_cmd += ["--max-missing", str(args.max_missing)]
    if args.no_cache:
        controller_cmd.append("--no-cache")
    if args.bitrate:
        controller_cmd += ["--bitrate", str(args.bitrate)]
    if args.force:
        controller_cmd += ["--force"]
    controller_cmd += log_args
    live = None
    if args.rerun or args.rerun_connect or args.rerun_save:
        if args.no_record:
            raise ServohilError("--rerun needs the recording: drop --no-record")
        from servohil.telemetry.rerun_view import View, stream

        live = View(stream("servohil", run_id, save=args.rerun_save,
                           connect=args.rerun_connect, spawn=args.rerun))
    emulator = subprocess.Popen(emulator_cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True)
    controller = None
    try:
        controller = subprocess.Popen(controller_cmd, stdout=subprocess.PIPE,
                                      stderr=subprocess.PIPE, text=True)
        try:
            c_out, c_err = _wait(controller, live, log_dir)
        except KeyboardInterrupt:
            controller.send_signal(signal.SIGINT)
            c_out, c_err = controller.communicate()
        emulator.send_signal(signal.SIGTERM)
        try:
            e_out, e_err = emulator.communicate(timeout=EMULATOR_STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            emulator.kill()
            e_out, e_err = emulator.communicate()
            raise ServohilError("the emulator did not stop within "
                                f"{EMULATOR_STOP_TIMEOUT_S:g} s of SIGTERM; killed") from None
    finally:
        for p in (controller, emulator):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
    if controller.returncode not in (0, 1) or not c_out.strip():
        tail = (c_err.strip().splitlines() or ["no output"])[-1]
        emu_tail = (e_err.strip().splitlines() or [""])[-1]
        raise ServohilError(f"controller failed (exit {controller.returncode}): {tail}"
                            + (f"; emulator: {emu_tail}" if emu_tail else ""))
    summary = json.loads(c_out)
    try:
        emu = json.loads(e_out) if e_out.strip() else {}
    except json.JSONDecodeError:
        emu = {}
    cf = summary.get("frames", {})
    ef = dict(emu.get("frames", {}))
    ef["received"] = _rename(ef.get("received", {}), _EMULATOR_RECEIVED)
    ef["sent"] = _rename(ef.get("sent", {}), _EMULATOR_SENT)
    summary["frames"] = {
        "controller": cf, "emulator": ef,
        "lost": {"controller_to_emulator": _lost(cf.get("sent", {}), ef.get("received", {}),
                                                 CONTROLLER_TO_EMULATOR),
                 "emulator_to_controller": _lost(ef.get("sent", {}), cf.get("received", {}),
                                                 EMULATOR_TO_CONTROLLER)}}
    summary["run_id"] = run_id
    summary["log_dir"] = log_dir
    summary["bus"] = spec
    summary["emulator"] = {k: v for k, v in emu.items() if k != "frames"}
    if args.json:
        print(json.dumps(summary, sort_keys=True))
    else:
        from servohil.commands.summary import summary_text

        print(summary_text(summary))
        lost = summary["frames"]["lost"]
        print(f"  frames lost: controller->emulator {lost['controller_to_emulator']}, "
              f"emulator->controller {lost['emulator_to_controller']}")
        if log_dir:
            print(f"  recorded to {log_dir}/ ({CONTROLLER_FILE}, {EMULATOR_FILE})")
    if controller.returncode:
        print(f"servohil run: controller stopped early: {summary.get('stop_reason')}",
              file=sys.stderr)
    return controller.returncode
