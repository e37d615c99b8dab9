"""`servohil diagnose` on a real log: a lockstep run of two processes, the controller's .mcap.

The emulator's plant has a load torque on X that the controller's model lacks; the
analysis reads the controller's file only.
"""

import json
import subprocess
import sys

import numpy as np
import pytest

from servohil.analysis.logs import measurement_from_log
from servohil.commands.cli import main
from servohil.plant import machine

pytestmark = pytest.mark.subprocess


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("diag")
    t = np.arange(0, 6, 0.01)
    ref = tmp / "ref.csv"
    np.savetxt(ref, np.column_stack([t, 3 * np.sin(2 * np.pi * t / 10),
                                     1.5 * np.sin(2 * np.pi * t / 7)]), delimiter=",")
    plant = tmp / "plant.toml"
    plant.write_text(machine.load("model").text
                     + '\n[[axes.x.effects]]\ntype = "load_torque"\ntorque = 0.002\n')
    out = tmp / "run"
    subprocess.run([sys.executable, "-m", "servohil", "run", "--clock", "lockstep",
                    "--plant", str(plant), "--model", "model", "--reference", str(ref),
                    "--duration", "5", "--log-dir", str(out)], check=True,
                   capture_output=True, timeout=300)
    return out


def _diagnose(capsys, *argv):
    rc = main(["diagnose", *map(str, argv)])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def test_from_log_reads_only_the_controller(run_dir):
    meas = measurement_from_log(run_dir)
    assert meas.source.endswith("controller.mcap")
    assert set(meas.axes) == {"x", "y"} and meas.n >= 4900
    assert meas.model.axis("x").node_id == 1  # the recorded model
    a = meas.axes["x"]
    q = meas.model.axis("x").rated_torque / 1000
    assert np.allclose(np.round(a.command / q), a.command / q)  # per-mille steps


def test_diagnose_json_write_model_and_error_falls(run_dir, tmp_path, capsys):
    out_model = tmp_path / "found.toml"
    rc, out, err = _diagnose(capsys, run_dir, "--model", "model", "--json",
                             "--write-model", out_model, "--report", tmp_path / "rep")
    assert rc == 0, err
    j = json.loads(out)
    assert set(j) >= {"baseline", "findings", "unexplained"}
    top = j["findings"][0]
    assert (top["effect"], top["axis"], top["significant"]) == ("load_torque", "x", True)
    assert top["params"]["torque"] == pytest.approx(0.002, rel=0.15)
    assert top["reduction"] >= 0.5
    found = machine.load(out_model)
    assert [e.type for e in found.axis("x").effects] == ["load_torque"]
    assert (tmp_path / "rep" / "index.html").exists()
    assert (tmp_path / "rep" / "waterfall.png").exists()
    rc, out2, err = _diagnose(capsys, run_dir, "--model", out_model, "--json")
    assert rc == 0, err
    j2 = json.loads(out2)
    assert j2["baseline"]["torque_rms_mnm"] ** 2 <= 0.5 * j["baseline"]["torque_rms_mnm"] ** 2
    assert not any(f["significant"] and f["effect"] == "load_torque" for f in j2["findings"])


def test_diagnose_text_iterate_rerun(run_dir, tmp_path, capsys):
    pytest.importorskip("rerun")
    rrd = tmp_path / "d.rrd"
    rc, out, err = _diagnose(capsys, run_dir, "--iterate", "2", "--rerun-save", rrd)
    assert rrd.stat().st_size > 1000
    assert rc == 0, err
    assert "waterfall" in out and "load_torque (x)" in out and "CLAIMED" in out
    assert "negative lags" in out  # the closed-loop warning


@pytest.mark.parametrize("what", ["unknown_effect", "no_channels", "other_machine", "missing",
                                  "not_mcap"])
def test_bad_input_is_one_line_exit_2(run_dir, tmp_path, capsys, what):
    log, model = run_dir, "model"
    if what == "unknown_effect":
        model = tmp_path / "bad.toml"
        model.write_text(machine.load("model").text + '\n[[axes.x.effects]]\ntype = "warp"\n')
    elif what == "no_channels":
        log = run_dir / "emulator.mcap"
    elif what == "other_machine":
        model = tmp_path / "other.toml"
        model.write_text(machine.load("model").text.replace("node_id = 1", "node_id = 5"))
    elif what == "missing":
        log = tmp_path / "nothing-here"
    else:
        log = tmp_path / "x.mcap"
        log.write_text("hello")
    rc, _out, err = _diagnose(capsys, log, "--model", model)
    assert rc == 2
    assert err.count("\n") == 1 and err.startswith("servohil: error:"), err
