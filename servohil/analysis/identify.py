"""Closed-loop identification: run, diagnose, write the model, run again under it.

Round r runs the controller with model r against the plant, diagnoses its log against
model r, and writes model r + 1 (model r's file with round r's claims, `model_writer`);
the loop ends after the first round that claims nothing, or after round N.  The
controller of round r + 1 compensates what round r found, so it drives the machine
where round r's controller could not, and its run is a check of the claims: a model
that explains the machine leaves a run in which nothing more is claimed.

Each round's run comes from a `Runner`: the two processes over a bus (`servohil run`,
lockstep or realtime; or `servohil control` alone against a real machine), or the
offline loop in this process (`servohil simulate --delay 1`, which a lockstep run over
the bus equals to the last digit).
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import dataclass, field

from servohil.analysis.diagnose import Diagnosis, Options, diagnose
from servohil.analysis.measurement import Measurement
from servohil.analysis.model_writer import write_text
from servohil.controller.references import Reference
from servohil.errors import ServohilError
from servohil.plant import machine

MODEL_FILE = "model.toml"


@dataclass
class RunResult:
    """What one round's run gives: its summary (errors per axis) and its measurement."""

    summary: dict
    measurement: Measurement
    log: str  # where the recording is (or what the measurement came from)


Runner = Callable[[str, str], RunResult]
"""(model file, round directory) -> the run of that round."""


@dataclass
class RoundResult:
    index: int
    model_file: str
    run: RunResult
    diagnosis: Diagnosis
    claims: list[dict] = field(default_factory=list)

    def to_json(self) -> dict:
        axes = {n: {k: v for k, v in a.items() if k in ("rms_error_counts", "max_error_counts")}
                for n, a in self.run.summary.get("axes", {}).items()}
        return {"round": self.index, "model": self.model_file, "log": self.run.log,
                "findings": self.claims, "claims": [f"{c['effect']} ({c['axis']})"
                                                    for c in self.claims],
                "axes": axes, "contour": self.run.summary.get("contour"),
                "waterfall": self.diagnosis.waterfall()}


@dataclass
class Identification:
    rounds: list[RoundResult]
    model_file: str  # the final model
    stopped: str  # why the loop ended

    def to_json(self) -> dict:
        return {"rounds": [r.to_json() for r in self.rounds], "model": self.model_file,
                "stopped": self.stopped}


def offline_runner(plant: machine.Machine, reference: Reference, duration: float) -> Runner:
    """The offline loop (`simulation.simulate` with the bus's one-cycle delay): no bus, no
    recording, the same counts and commands as a lockstep run over the bus."""
    from servohil import simulation
    from servohil.controller.law import settings_for

    def run(model_file: str, _directory: str) -> RunResult:
        model = machine.load(model_file)
        names = [n for n in model.axes if n in plant.axes]
        settings = {n: settings_for(model.axis(n), model.source, None) for n in names}
        result = simulation.simulate(plant, model, reference, settings, duration)
        return RunResult(result.summary(), Measurement.from_run(result, model),
                         f"offline loop ({model_file})")
    return run


def identify(model_file: str, runner: Runner, out_dir: str, rounds: int,
             options: Options | None = None,
             report: Callable[[RoundResult], None] | None = None) -> Identification:
    """Up to ``rounds`` + 1 runs (round 0: the model as given); ``report`` is called after
    each round (progress on the terminal)."""
    options = options or Options()
    try:
        os.makedirs(out_dir, exist_ok=True)
    except OSError as exc:
        raise ServohilError(f"{out_dir}: cannot create: {exc.strerror}") from None
    current = os.path.join(out_dir, "round0", MODEL_FILE)
    base = machine.load(model_file)
    _write(current, base.text or machine.dumps(base))
    done: list[RoundResult] = []
    stopped = f"{rounds} rounds done"
    for r in range(rounds + 1):
        directory = os.path.dirname(current)
        res = runner(current, directory)
        model = machine.load(current)
        meas = res.measurement.with_model(model)
        d = diagnose(meas, options)
        claims = [f.to_json() for f in d.added]
        rnd = RoundResult(r, current, res, d, claims)
        done.append(rnd)
        if report is not None:
            report(rnd)
        if not claims:
            stopped = f"round {r} claimed nothing"
            break
        if r == rounds:
            break
        nxt = os.path.join(out_dir, f"round{r + 1}", MODEL_FILE)
        _write(nxt, write_text(model, d.model, claims, res.log))
        current = nxt
    final = os.path.join(out_dir, MODEL_FILE)
    last = done[-1]
    if last.claims:  # the last round's claims, written but not run
        text = write_text(machine.load(last.model_file), last.diagnosis.model, last.claims,
                          last.run.log)
        stopped += "; its claims are in the final model, not run"
    else:
        text = machine.load(last.model_file).text
    _write(final, text)
    return Identification(done, final, stopped)


def _write(path: str, text: str) -> None:
    try:
        os.makedirs(os.path.dirname(path), exist_ok=True)
        with open(path, "w", encoding="utf-8") as f:
            f.write(text)
    except OSError as exc:
        raise ServohilError(f"{path}: cannot write: {exc.strerror}") from None


def fall(ident: Identification) -> dict[str, float]:
    """Per axis: RMS tracking error of round 0 over that of the last round run."""
    first = ident.rounds[0].run.summary.get("axes", {})
    last = ident.rounds[-1].run.summary.get("axes", {})
    return {n: a["rms_error_counts"] / last[n]["rms_error_counts"]
            if last.get(n, {}).get("rms_error_counts") else math.inf
            for n, a in first.items()}
