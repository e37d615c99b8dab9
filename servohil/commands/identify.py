"""`servohil identify`: run, diagnose, write the model, run again under it (`analysis.identify`)."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from typing import TYPE_CHECKING

from servohil.argtypes import positive_float, positive_int
from servohil.commands import progress
from servohil.errors import ServohilError

if TYPE_CHECKING:
    from servohil.analysis.identify import RoundResult, Runner


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--plant", default=None,
                   help="the emulated true plant (TOML or shipped name; default plant); not "
                        "with --bus, where the machine is the plant")
    p.add_argument("--model", required=True, help="the model to start from (TOML or name)")
    p.add_argument("--reference", default="paper1",
                   help="paper1, paper2, circle, or a CSV of t, x, y [rad]")
    p.add_argument("--duration", type=positive_float, default=30.0, help="seconds per round")
    p.add_argument("--rounds", type=positive_int, default=4,
                   help="model updates at most: rounds 0 (the model as given) to N; the loop "
                        "ends earlier at the first round that claims nothing")
    p.add_argument("--out", required=True, metavar="DIR",
                   help="round<k>/ (model.toml, the recordings, report/ of that round), "
                        "model.toml (the final model), report/ (the last round's)")
    p.add_argument("--bus", default=None,
                   help="run only the controller, on this bus spec, against a real machine "
                        "(realtime)")
    p.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep",
                   help="the two-process runs' clock (default lockstep; --bus: realtime)")
    p.add_argument("--in-process", action="store_true",
                   help="run the rounds in this process (the offline loop, which equals a "
                        "lockstep run over the bus to the last digit); nothing is recorded")
    p.add_argument("--torque-limit", type=positive_float, default=None, metavar="NM",
                   help="with --bus: cap the torque commands [N m] (see servohil control)")
    p.add_argument("--iterate", type=positive_int, default=None,
                   help="claims per round at most (diagnose --iterate; default diagnose's)")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def _child(cmd: list[str], what: str) -> dict:
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode == 0 and r.stdout.strip():
        return json.loads(r.stdout)
    tail = (r.stderr.strip().splitlines() or ["no output"])[-1]
    if r.returncode == 1 and r.stdout.strip():
        reason = json.loads(r.stdout).get("stop_reason")
        raise ServohilError(f"{what} stopped early: {reason}")
    raise ServohilError(f"{what} failed (exit {r.returncode}): {tail.removeprefix('servohil: ')}")


def _bus_runner(args: argparse.Namespace) -> Runner:
    from servohil.analysis.identify import RunResult
    from servohil.analysis.logs import measurement_from_log
    from servohil.plant import machine

    py = [sys.executable, "-m", "servohil"]

    def run(model_file: str, directory: str) -> RunResult:
        common = ["--model", model_file, "--reference", args.reference, "--duration",
                  repr(args.duration), "--log-dir", directory, "--json"]
        if args.bus:
            cmd = [*py, "control", "--bus", args.bus, "--clock", "realtime", *common]
            if args.torque_limit:
                cmd += ["--torque-limit", repr(args.torque_limit)]
            summary = _child(cmd, "servohil control")
        else:
            cmd = [*py, "run", "--clock", args.clock, "--plant", args.plant or "plant", *common]
            summary = _child(cmd, "servohil run")
        meas = measurement_from_log(directory, machine.load(model_file))
        return RunResult(summary, meas, meas.source)
    return run


def round_text(r: RoundResult) -> str:
    from servohil.analysis.report import claim_summary, counts

    j = r.to_json()
    axes = ", ".join(f"{n} {counts(a['rms_error_counts'])}" for n, a in j["axes"].items())
    claims = "; ".join(claim_summary(c) for c in j["findings"]) or "none"
    return (f"round {j['round']}: {j['model']}\n  RMS tracking error [counts]: {axes}\n"
            f"  claims: {claims}")


def main(args: argparse.Namespace) -> int:
    from servohil.analysis.diagnose import Options
    from servohil.analysis.identify import fall, identify, offline_runner
    from servohil.controller import references
    from servohil.plant import machine

    if args.bus and (args.plant or args.in_process):
        raise ServohilError("--bus runs the controller against a real machine: it takes "
                            "neither --plant nor --in-process")
    if args.torque_limit and not args.bus:
        raise ServohilError("--torque-limit is for a real machine (with --bus)")
    machine.load(args.model)
    plant = machine.load(args.plant or "plant")
    reference = references.get(args.reference)
    runner = (offline_runner(plant, reference, args.duration) if args.in_process
              else _bus_runner(args))

    def show_round(r: RoundResult) -> None:
        if not args.json:
            print(round_text(r), flush=True)

    options = Options() if args.iterate is None else Options(iterate=args.iterate)
    ident = identify(args.model, runner, args.out, args.rounds, options, show_round)
    out = ident.to_json()
    out["fall"] = fall(ident)
    from servohil.analysis import report

    with progress.phase("writing the reports"):
        # the last round's at DIR/report, the earlier ones beside their model
        for r, row in zip(ident.rounds, out["rounds"], strict=True):
            row["report"] = (os.path.join(args.out, "report") if r is ident.rounds[-1] else
                             os.path.join(os.path.dirname(r.model_file), "report"))
        for r, row in zip(ident.rounds, out["rounds"], strict=True):
            report.write(r.diagnosis, row["report"], rounds=out["rounds"],
                         title=f"identify {args.out}: round {r.index}, "
                               f"its log diagnosed against {r.model_file}")
    out["report"] = out["rounds"][-1]["report"]
    if args.json:
        from servohil.commands.diagnose import finite

        print(json.dumps(finite(out), sort_keys=True))
        return 0
    falls = ", ".join(f"{n} {v:.3g}×" for n, v in out["fall"].items())
    print(f"final model: {out['model']} ({out['stopped']}); RMS tracking error round 0 / "
          f"last round: {falls}; report: {out['report']}/index.html")
    return 0
