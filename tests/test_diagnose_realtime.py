"""Realtime logs, as a real drive gives them: two processes on the wall clock, then diagnose.

Their jitter, late and bridged cycles are part of the measurement (the analysis takes
the cycles' real lengths from the log's timing and leaves out what it cannot trust).
The main job's own kind of log, the model as its own plant on paper1, claims nothing
and leaves a residual at the run's floor; a hidden load on the slow sines is found.
The runs bridge up to 100 missed cycles: this shared machine stalls now and then.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from support import battery, host
from support.cli import servohil

from servohil.analysis.diagnose import diagnose
from servohil.analysis.explain import FLOOR_FACTOR
from servohil.analysis.logs import measurement_from_log
from servohil.plant import machine

pytestmark = [pytest.mark.subprocess, pytest.mark.slow, pytest.mark.realtime]


def realtime(tmp, plant_text: str, reference: str, duration: float):
    (tmp / "plant.toml").write_text(plant_text)
    ref = reference
    if reference in battery.REFERENCES and reference not in ("paper1", "circle"):
        table = battery.REFERENCES[reference][0](duration)
        np.savetxt(tmp / "ref.csv", np.column_stack([table.t, table.xy]), delimiter=",")
        ref = tmp / "ref.csv"
    out = tmp / "run"
    r = servohil("run", "--clock", "realtime", "--plant", tmp / "plant.toml", "--model",
                 "model", "--reference", ref, "--duration", duration, "--max-missing", 100,
                 "--timeout-periods", 200, "--log-dir", out, "--json")
    summary = json.loads(r.stdout) if r.stdout.strip() else {}
    host.ran(summary)
    assert r.returncode == 0, r.stderr
    return out, summary


def test_the_main_jobs_log_claims_nothing(tmp_path):
    model = machine.load("model")
    run_dir, summary = realtime(tmp_path, model.text, "paper1", 15.0)
    assert summary["timing"]["clock"] == "realtime"
    d = diagnose(measurement_from_log(run_dir, model))
    assert not d.added, [f.describe() for f in d.added]
    assert d.written is None
    for name, ctx in d.rounds[0].contexts.items():
        m = ctx.sig.mask & ctx.base.determined
        assert m.mean() > 0.3  # most of the log is analysed despite the machine's stalls
        assert float(np.sqrt(np.mean(ctx.r[m] ** 2))) <= FLOOR_FACTOR * d.floors[name]


def test_a_hidden_load_on_a_realtime_log(tmp_path):
    model = machine.load("model")
    run_dir, _summary = realtime(tmp_path, model.text + battery.LOAD_X, "sines", 8.0)
    d = diagnose(measurement_from_log(run_dir, model))
    assert [(f.effect, f.axis) for f in d.added] == [("load_torque", "x")]
    assert d.added[0].params["torque"] == pytest.approx(0.002, rel=0.15)
