"""`servohil diagnose DIRECTORY`: every run directory under it diagnosed through the sweep
engine, and how often each effect was claimed.

The logs are offline-loop runs of battery cases (`support.battery`) written as controller
logs by `servohil import` from a CSV of their counts and commands (the per-mille grid
kept: the same cycles a lockstep run records), plus a run directory holding a file that
is not a recording: that log's error, not the batch's.
"""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import numpy as np
import pytest
from support import battery

from servohil.analysis.diagnose import diagnose
from servohil.analysis.logs import measurement_from_log
from servohil.commands.cli import main
from servohil.commands.diagnose import directory_text
from servohil.plant import machine

CASES = ("load x, sines", "model itself, sines", "gain 0.9 y, sines")
DURATION = 6.0


def _write_log(case: battery.Case, out: Path) -> None:
    m = battery.measure(case, DURATION)
    cols = {"t": np.arange(m.n) * m.ts}
    for name, a in m.axes.items():
        cols[f"{name}_counts"] = a.counts
        cols[f"{name}_torque_nm"] = a.command
    csv = out.parent / f"{out.name}.csv"
    np.savetxt(csv, np.column_stack(list(cols.values())), delimiter=",",
               header=",".join(cols), comments="", fmt="%.17g")
    with contextlib.redirect_stdout(io.StringIO()):
        assert main(["import", str(csv), "--model", case.model, "--out", str(out)]) == 0
    csv.unlink()


@pytest.fixture(scope="module")
def directory(tmp_path_factory) -> Path:
    """batch/run<i>/controller.mcap for each case, and batch/zz-broken/controller.mcap (a
    file that is not MCAP)."""
    root = tmp_path_factory.mktemp("runs") / "batch"
    root.mkdir()
    for i, name in enumerate(CASES):
        _write_log(battery.case(name), root / f"run{i}")
    broken = root / "zz-broken"
    broken.mkdir()
    (broken / "controller.mcap").write_bytes(b"not a recording")
    return root


@pytest.mark.slow
def test_a_directory_of_runs(directory, capsys):
    assert main(["diagnose", str(directory), "--model", "model", "--workers", "2",
                 "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["logs"] == 4 and out["diagnosed"] == 3
    broken = str(directory / "zz-broken")
    assert list(out["failed"]) == [broken]
    per_log = {r["log"]: r for r in out["per_log"]}
    assert per_log[broken]["error"]
    claims = {r["log"].rsplit("/", 1)[1]: r["claims"] for r in out["per_log"] if not r["error"]}
    assert claims["run0"][:1] == ["load_torque (x)"]
    assert claims["run1"] == []  # the model as its own plant: nothing
    assert claims["run2"][:1] == ["torque_gain (y)"]
    counted = {(c["effect"], c["axis"]): c["logs"] for c in out["claimed"]}
    assert counted[("load_torque", "x")] == 1 and counted[("torque_gain", "y")] == 1
    assert sum(counted.values()) == sum(len(c) for c in claims.values())
    # each log's diagnosis is the one `diagnose LOG` gives
    alone = diagnose(measurement_from_log(directory / "run0", machine.load("model")))
    assert claims["run0"] == [f"{f.effect} ({f.axis})" for f in alone.added]
    mine = [f["main"]["value"] for f in per_log[str(directory / "run0")]["findings"]]
    assert mine == [f.to_json()["main"]["value"] for f in alone.added]
    text = directory_text(out)
    assert text.splitlines()[0].startswith(f"diagnose {directory}: 4 logs, 3 diagnosed, "
                                           "1 failed")
    assert "  load_torque (x): 1" in text and "not diagnosed: " in text
    assert "nothing claimed" in text  # the model as its own plant


@pytest.mark.parametrize("extra, needle", [
    (("--report", "{tmp}/rep"), "--report is for one log"),
    (("--write-model", "{tmp}/m.toml"), "--write-model is for one log"),
])
def test_options_for_one_log_are_refused_for_a_directory(tmp_path, capsys, extra, needle):
    (tmp_path / "runs" / "a").mkdir(parents=True)
    (tmp_path / "runs" / "a" / "controller.mcap").write_bytes(b"")
    argv = [x.replace("{tmp}", str(tmp_path)) for x in extra]
    assert main(["diagnose", str(tmp_path / "runs"), *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err, err


def test_an_empty_directory_and_workers_for_one_log(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert main(["diagnose", str(tmp_path / "empty")]) == 2
    assert "no run directories" in capsys.readouterr().err
    (tmp_path / "one").mkdir()
    (tmp_path / "one" / "controller.mcap").write_bytes(b"")
    assert main(["diagnose", str(tmp_path / "one"), "--workers", "2"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "is one log" in err, err
