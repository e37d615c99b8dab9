"""The `servohil` command line: a simulator, a drive emulator and a CiA 402 controller.

Every problem with the user's input ends in one line on stderr and exit code 2;
commands that measure accept ``--json`` and then print one JSON object on stdout.
"""

from __future__ import annotations

import argparse
import gc
import importlib
import json
import sys
from collections.abc import Callable, Sequence

from servohil import threadlimit
from servohil.argtypes import positive_float, positive_int
from servohil.commands import options
from servohil.errors import ServohilError


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line (no usage dump) and exit code 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        raise ServohilError(f"{self.prog}: {message}")


def _simulate_arguments(sim: argparse.ArgumentParser) -> None:
    sim.add_argument("--plant", default="plant", help="true plant description (TOML, or a "
                     "shipped name: plant, model, model_sym)")
    options.add_model(sim)
    options.add_reference(sim)
    options.add_duration(sim)
    sim.add_argument("--substeps", type=positive_int, default=10,
                     help="plant integration sub-steps per 1 ms cycle (default 10)")
    options.add_loop_options(sim)
    options.add_cache_option(sim)
    sim.add_argument("--json", action="store_true", help="print one JSON object")


def _module_arguments(name: str) -> Callable[[argparse.ArgumentParser], None]:
    """The ``add_arguments`` of the subcommand module ``servohil.commands.<name>``."""
    def add(p: argparse.ArgumentParser) -> None:
        importlib.import_module(f"servohil.commands.{name}").add_arguments(p)
    return add


def _recover_arguments(rec: argparse.ArgumentParser) -> None:
    rec.add_argument("log", help="a run directory or an .mcap file")
    rec.add_argument("--out", default=None, help="write here instead of in place (one file)")
    rec.add_argument("--json", action="store_true", help="print one JSON object")


def _replay_arguments(rp: argparse.ArgumentParser) -> None:
    rp.add_argument("log", help="a run directory or an .mcap file")
    rp.add_argument("--rerun", action="store_true", help="show it in a rerun viewer we spawn")
    rp.add_argument("--rerun-save", default=None, metavar="FILE.rrd", help="write an .rrd")
    rp.add_argument("--rerun-connect", default=None, metavar="URL",
                    help="send to a running viewer (rerun+http://HOST:PORT/proxy)")
    rp.add_argument("--bus", default=None, help="put the recorded frames on this bus spec")
    rp.add_argument("--direction", choices=("tx", "rx"), default="tx",
                    help="which frames of the process to replay (default: those it sent)")
    rp.add_argument("--source", choices=("controller", "emulator"), default="controller",
                    help="whose log, in a run directory (default controller)")
    rp.add_argument("--speed", type=positive_float, default=1.0, help="time scale (2 = 2x)")
    rp.add_argument("--through-model", default=None, metavar="MODEL",
                    help="drive this model (TOML or shipped name) with the recorded torque: "
                         "the compare figures `diagnose` prints")
    rp.add_argument("--horizon", type=positive_int, default=10,
                    help="k-step prediction horizon [cycles] (default 10, as diagnose)")
    rp.add_argument("--json", action="store_true", help="print one JSON object")


def _export_arguments(ex: argparse.ArgumentParser) -> None:
    ex.add_argument("log", help="a run directory or an .mcap file")
    ex.add_argument("--format", choices=("csv", "candump", "asc"), required=True,
                    help="csv: the per-cycle signals, one row per cycle; candump: can-utils' "
                         "log format (canplayer replays it); asc: Vector's ASCII log")
    ex.add_argument("--out", required=True, help="output file")
    ex.add_argument("--source", choices=("controller", "emulator"), default="controller",
                    help="whose log, in a run directory (default controller)")
    ex.add_argument("--json", action="store_true", help="print one JSON object")


def _paper_arguments(paper: argparse.ArgumentParser) -> None:
    paper.add_argument("--out", default="paper", help="output directory")
    paper.add_argument("--duration", type=positive_float, default=30.0, help="seconds per run")
    options.add_cache_option(paper)
    paper.add_argument("--json", action="store_true", help="print the table as one JSON object")


# name: (help, what adds its arguments); a subcommand's module is imported only when chosen
SUBCOMMANDS = {
    "simulate": ("closed loop of both axes in one process, no bus", _simulate_arguments),
    "emulate": ("the drive emulator alone: two CiA 402 drives and their plants",
                _module_arguments("emulate")),
    "run": ("emulator + controller as two processes on a fresh bus", _module_arguments("run")),
    "control": ("the controller alone: a CiA 402 master running PTC + DOB",
                _module_arguments("control")),
    "recover": ("rewrite an unfinished recording (killed process) as a finished MCAP",
                _recover_arguments),
    "replay": ("a recorded run: to rerun, back onto a bus, or through a model",
               _replay_arguments),
    "export": ("a recording as CSV signals or candump/ASC frames", _export_arguments),
    "diagnose": ("model vs measurement: compare, locate, explain, add",
                 _module_arguments("diagnose")),
    "excite": ("design an identification reference within the model's safety limits",
               _module_arguments("excite")),
    "identify": ("closed-loop identification: run, diagnose, write the model, run again "
                 "under it, until nothing new is claimed", _module_arguments("identify")),
    "import": ("a CiA 402 torque-mode run recorded by another master (CAN log) or a CSV of "
               "signals, as a log diagnose reads", _module_arguments("import_log")),
    "paper": ("reproduce the seed's figures 4-7 and a table of errors", _paper_arguments),
    "sweep": ("a grid or Monte-Carlo of offline runs, on all cores or a Dask cluster",
              _module_arguments("sweep")),
}


def _build_parser(argv: Sequence[str]) -> argparse.ArgumentParser:
    """Every subcommand listed; only the chosen one's arguments are built (and imported)."""
    chosen = next((a for a in argv if not a.startswith("-")), None)
    parser = _Parser(prog="servohil", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for name, (text, add_arguments) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=text)
        if name == chosen:
            add_arguments(p)
    return parser


def _cmd_simulate(args: argparse.Namespace) -> int:
    from servohil import simulation
    from servohil.commands import progress
    from servohil.controller import references
    from servohil.controller.law import settings_for
    from servohil.plant import machine

    plant = machine.load(args.plant)
    model = machine.load(args.model)
    reference = references.get(args.reference)
    common = [a for a in machine.AXIS_NAMES if a in plant.axes and a in model.axes]
    if not common:
        raise ServohilError(f"{args.plant} and {args.model} share no axis")
    settings = {name: settings_for(model.axis(name), model.source, args.dob,
                                   exact_gain=args.dob_gain == "exact", delay=args.delay,
                                   quantize=args.quantize,
                                   discretisation=args.dob_discretisation)
                for name in common}
    with progress.phase(f"designing the observer and simulating {args.duration:g} s of "
                        f"{reference.name}"):
        result = simulation.simulate(plant, model, reference, settings, args.duration,
                                     args.substeps)
    summary = result.summary()
    summary["settings"] = {
        "plant": plant.source, "model": model.source, "reference": reference.name,
        "duration_s": args.duration, "delay_cycles": args.delay, "quantize": args.quantize,
        "dob": {n: s.dob for n, s in settings.items()}, "dob_gain": args.dob_gain,
        "dob_discretisation": args.dob_discretisation, "substeps": args.substeps,
    }
    if args.json:
        print(json.dumps(summary, sort_keys=True))
        return 0
    print(f"{reference.name}, {args.duration:g} s, delay {args.delay} cycle(s), torque "
          f"{args.quantize}; plant: {plant.source}, model: {model.source}")
    for name, a in summary["axes"].items():
        print(f"  axis {name} (DOB {settings[name].dob}): tracking error RMS "
              f"{a['rms_error_counts']:.2f} counts = {a['rms_error_um']:.3f} µm, max "
              f"{a['max_error_counts']:.1f} counts = {a['max_error_um']:.3f} µm")
    if "contour" in summary:
        c = summary["contour"]
        print(f"  contour error: RMS {c['rms_um']:.4f} µm ({c['rms_counts']:.2f} counts), "
              f"max {c['max_um']:.4f} µm of table travel")
    return 0


def _cmd_paper(args: argparse.Namespace) -> int:
    from servohil.commands import paper

    table = paper.reproduce(args.out, args.duration)
    if args.json:
        print(json.dumps(table, sort_keys=True))
    else:
        print(paper.markdown(table))
        print(f"written to {args.out}/: {', '.join(paper.FIGURES)}, table.md, table.json")
    return 0


def _cmd_emulate(args: argparse.Namespace) -> int:
    from servohil.commands import emulate

    return emulate.main(args)


def _cmd_control(args: argparse.Namespace) -> int:
    from servohil.commands import control

    return control.main(args)


def _cmd_run(args: argparse.Namespace) -> int:
    from servohil.commands import run

    return run.main(args)


def _cmd_recover(args: argparse.Namespace) -> int:
    from servohil.telemetry.recover import recover

    files = recover(args.log, args.out)
    if args.json:
        print(json.dumps({"files": files}, sort_keys=True))
    for f in files if not args.json else ():
        state = "was finished" if f["was_finished"] else f"cut: {f['cut']}"
        print(f"{f['file']}: {f['messages']} messages, {f['metadata']} metadata ({state})")
    return 0


def _cmd_replay(args: argparse.Namespace) -> int:
    from servohil.telemetry import replay

    out: dict = {}
    if args.through_model:
        from servohil.commands.diagnose import through_model

        out["through_model"] = through_model(args.log, args.through_model, args.horizon)
    if args.rerun or args.rerun_save or args.rerun_connect:
        out["rerun"] = replay.to_rerun(args.log, save=args.rerun_save,
                                       connect=args.rerun_connect, spawn=args.rerun)
    if args.bus:
        out["bus"] = replay.to_bus(args.log, args.bus, args.direction, args.source, args.speed)
    if not out:
        raise ServohilError("replay: say where to: --rerun, --rerun-save FILE, "
                            "--rerun-connect URL, --bus SPEC or --through-model FILE")
    if args.json:
        from servohil.commands.diagnose import finite

        print(json.dumps(finite(out), sort_keys=True))
        return 0
    if "through_model" in out:
        from servohil.commands.diagnose import compare_lines

        tm = out["through_model"]
        print(f"{tm['file']} through {tm['model']}:")
        print("\n".join(compare_lines(tm["axes"], tm["floor_mnm"])))
    if "rerun" in out:
        print(f"rerun: {out['rerun']['cycles']} cycles of {out['rerun']['file']}"
              + (f" -> {args.rerun_save}" if args.rerun_save else ""))
    if "bus" in out:
        b = out["bus"]
        print(f"bus: {b['frames']} {b['direction']} frames of {b['file']} in "
              f"{b['wall_s']:.2f} s, send late p99 {b['send_late_us']['p99']:.0f} us")
    for key in ("rerun",):
        if out.get(key, {}).get("truncated"):
            print("note: the log is unfinished; replayed what it holds", file=sys.stderr)
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    from servohil.telemetry.export import export

    out = export(args.log, args.format, args.out, args.source)
    if args.json:
        print(json.dumps(out, sort_keys=True))
    else:
        what = f"{out['rows']} rows" if "rows" in out else f"{out['frames']} frames"
        print(f"{what} of {out['file']} -> {out['out']}")
    if out["truncated"]:
        print("note: the log is unfinished; exported what it holds", file=sys.stderr)
    return 0


def _cmd_excite(args: argparse.Namespace) -> int:
    from servohil.commands import excite

    return excite.main(args)


def _cmd_identify(args: argparse.Namespace) -> int:
    from servohil.commands import identify

    return identify.main(args)


def _cmd_import(args: argparse.Namespace) -> int:
    from servohil.commands import import_log

    return import_log.main(args)


def _cmd_sweep(args: argparse.Namespace) -> int:
    from servohil.commands import sweep

    return sweep.main(args)


def _cmd_diagnose(args: argparse.Namespace) -> int:
    from servohil.commands import diagnose

    return diagnose.main(args)


COMMANDS = {"simulate": _cmd_simulate, "paper": _cmd_paper, "emulate": _cmd_emulate,
            "control": _cmd_control, "run": _cmd_run, "recover": _cmd_recover,
            "replay": _cmd_replay, "export": _cmd_export, "diagnose": _cmd_diagnose,
            "import": _cmd_import, "identify": _cmd_identify, "excite": _cmd_excite,
            "sweep": _cmd_sweep}


LOOP_COMMANDS = ("emulate", "control")
"""Their processes run a 1 kHz loop, which runs without the garbage collector; they go
without it from the start: their start-up makes little cyclic garbage, while the
collections during its imports (numba's, mostly) are a good part of it."""


def main(argv: Sequence[str] | None = None) -> int:
    threadlimit.limit_environment()  # before any subcommand loads numpy
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] and argv[0] in LOOP_COMMANDS:
        gc.disable()
    try:
        args = _build_parser(argv).parse_args(argv)
        options.apply_cache_option(args)
        from servohil.commands import progress  # numpy: after the thread limits

        progress.configure(quiet=bool(getattr(args, "json", False)))
        return COMMANDS[args.command](args)
    except ServohilError as exc:
        print(f"servohil: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("servohil: interrupted", file=sys.stderr)
        return 130
