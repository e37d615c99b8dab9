"""`servohil emulate`: the drive emulator alone, two CiA 402 drives and their plants.

Each drive is our own (drive.eds), or the drive of an EDS/DCF: ``--eds FILE`` for every
axis, or ``eds = "path"`` per axis in the plant file.  SIGTERM and SIGINT stop it
cleanly: torque 0, the summary printed, exit 0.
"""

from __future__ import annotations

import argparse
import gc
import json
import signal
import sys
from collections.abc import Callable
from typing import TYPE_CHECKING

from servohil import realtime, threadlimit
from servohil.emulator import faults
from servohil.emulator.clock import CLOCKS, make_clock
from servohil.emulator.dictionary import Commissioning, dictionaries
from servohil.emulator.process import Emulator
from servohil.errors import ServohilError
from servohil.plant import machine
from servohil.protocol.bus import DEFAULT_BUS_SPEC, open_bus

if TYPE_CHECKING:
    from servohil.plant.machine import Machine
    from servohil.telemetry.emulator_log import EmulatorLog


def _positive(kind: Callable[[str], float]) -> Callable[[str], float]:
    def parse(text: str) -> float | int:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"expected {'an integer' if kind is int else 'a number'}, got {text!r}"
            ) from None
        if not value > 0 or value != value or value == float("inf"):
            raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text!r}")
        return value

    return parse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--bus", default=DEFAULT_BUS_SPEC,
                        help="INTERFACE[:CHANNEL][,key=value...] (default: udp_multicast, "
                             "host-local)")
    parser.add_argument("--plant", default="plant",
                        help="true plant description (TOML, or a shipped name)")
    parser.add_argument("--eds", default=None, metavar="FILE",
                        help="impersonate the drive of this EDS or DCF on every axis (its "
                             "object dictionary, defaults, PDOs and units; default: each "
                             "axis' eds in the plant file, else our own drive.eds)")
    parser.add_argument("--clock", choices=tuple(CLOCKS), default="realtime",
                        help="lockstep: one period of plant time per SYNC; realtime: the "
                             "wall time between SYNCs (default)")
    parser.add_argument("--period", type=_positive(float), default=0.001,
                        help="lockstep plant step [s] while 0x1006 is 0 (default 0.001)")
    parser.add_argument("--substeps", type=_positive(int), default=10,
                        help="plant integration sub-steps per period (default 10)")
    parser.add_argument("--fault", action="append", default=None, metavar="KEY=VALUE",
                        help="inject a fault (repeatable): loss=P, burst=SYNC:COUNT, "
                             "latency=MEAN_US[:JITTER_US], duplicate=P, reorder=P, corrupt=P, "
                             "sync_loss=SYNC, reset=SYNC, fault=SYNC, seed=S (see "
                             "servohil/emulator/faults.py)")
    parser.add_argument("--json", action="store_true", help="print one JSON summary at exit")
    parser.add_argument("--exit-after", type=_positive(float), default=None, metavar="S",
                        help="stop after S seconds of wall time")
    parser.add_argument("--idle-exit", type=_positive(float), default=None, metavar="S",
                        help="stop when no frame arrived for S seconds")
    parser.add_argument("--ready-fd", type=int, default=None, metavar="FD",
                        help="write a line to this file descriptor once the drives have "
                             "booted and listen (how `servohil run` knows when to start "
                             "the controller)")
    parser.add_argument("--timeout-periods", type=_positive(int), default=None, metavar="N",
                        help="SYNC/RPDO loss the drives tolerate for N periods of 0x1006 "
                             "before the 0x6007 reaction (our drive's 0x2100; default 20), "
                             "as a drive's setup tool would set it")
    from servohil.telemetry.common import add_log_arguments

    add_log_arguments(parser)


def _open_log(args: argparse.Namespace, plant: Machine) -> EmulatorLog | None:
    """The emulator's recorder, or None with --no-record."""
    if args.no_record:
        return None
    import os
    import time

    from servohil.telemetry import common, run_dir
    from servohil.telemetry.emulator_log import EmulatorLog

    run_id = args.run_id or run_dir.new_run_id()
    directory = run_dir.run_directory(args.log_dir, run_id)
    tb = common.TimeBase(args.clock == "lockstep", args.period, args.run_start_ns,
                         clock=time.monotonic)
    return EmulatorLog(os.path.join(directory, run_dir.EMULATOR_FILE), run_id, args, plant, tb)


def _tell_when_started(emulator: Emulator, fd: int) -> None:
    """Once the loop has booted the drives, one line on ``fd`` (then closed)."""
    import os
    import threading

    def tell() -> None:
        emulator.started.wait()
        try:
            os.write(fd, b"ready\n")
        except OSError:
            pass  # the supervisor is gone: nothing to tell
        finally:
            os.close(fd)

    threading.Thread(target=tell, name="ready", daemon=True).start()


def main(args: argparse.Namespace) -> int:
    if args.clock not in CLOCKS:
        raise ServohilError(f"--clock {args.clock!r}: expected one of {', '.join(CLOCKS)}")
    plant = machine.load(args.plant)
    dictionaries(plant, args.eds)  # an EDS that cannot be used: one line before anything
    plan = faults.parse(args.fault)
    clock = make_clock(args.clock, args.period, args.substeps)
    # listening first: the master's first NMT reset must find the drives' socket open,
    # not wait behind the recording's start (it loads the plant's kernels)
    bus = open_bus(args.bus)
    log = None
    try:
        log = _open_log(args, plant)
        emulator = Emulator(bus, plant, clock, faults=plan, eds=args.eds,
                            setup=Commissioning(timeout_periods=args.timeout_periods))
        if log is not None:
            log.attach(emulator)
        previous = {sig: signal.signal(sig, lambda *_: emulator.stop())
                    for sig in (signal.SIGTERM, signal.SIGINT)}
        if args.ready_fd is not None:
            _tell_when_started(emulator, args.ready_fd)
        gc.freeze()  # start-up objects out of the collector's way (`cli.LOOP_COMMANDS`)
        # and no collection in the loop at all: it makes no cyclic garbage (a full
        # collection after a 10 s recorded run found 0 objects), while the collector's
        # runs every ~512 SYNCs delayed TPDOs into missed cycles
        gc.disable()
        if clock.realtime:
            realtime.fifo()  # the drives must answer every SYNC in time, as the master must send it
        try:
            emulator.run(exit_after=args.exit_after, idle_exit=args.idle_exit)
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
    finally:
        bus.shutdown()
        if log is not None and sys.exc_info()[0] is not None:
            log.close(None)
    summary = emulator.summary()
    summary["threadpools"] = threadlimit.report()
    if log is not None:
        summary["recording"] = log.close(summary)
    if args.json:
        json.dump(summary, sys.stdout)
        sys.stdout.write("\n")
    else:
        nodes = ", ".join(f"node {i}: {n['nmt']}, {n['cia402']}"
                          for i, n in summary["nodes"].items())
        print(f"emulate: {summary['syncs']} SYNCs, plant time {summary['plant_time_s']:.3f} s, "
              f"{sum(summary['frames']['bad'].values())} bad frames; {nodes}")
    return 0
