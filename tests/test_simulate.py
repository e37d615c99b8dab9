"""The offline closed loop: the seed's claim, determinism, the CLI and its one-line errors."""

import json
import math

import numpy as np
import pytest
from support.cli import servohil

from servohil import simulation
from servohil.controller import references
from servohil.controller.contour import contour_error
from servohil.controller.law import Settings


def _rms(plant, model, ref, dob, delay, quantize="none", duration=30.0):
    s = Settings(dob=dob, delay=delay, quantize=quantize)
    run = simulation.simulate(plant, model, references.get(ref), {"x": s, "y": s}, duration)
    return run.summary()["axes"]["x"]["rms_error_counts"]


@pytest.mark.parametrize("delay", [0, 1])
def test_seed_claim_asymmetric_tracks_symmetric_does_not(plant, model, delay):
    """Asymmetric truth plant, continuous torque: goals ≤ 100 counts (paper1), ≤ 10 (paper2),
    and the symmetric controller at least 20x worse on both."""
    for ref, goal in (("paper1", 100.0), ("paper2", 10.0)):
        asym = _rms(plant, model, ref, "asym", delay)
        sym = _rms(plant, model, ref, "sym", delay)
        assert asym <= goal, (ref, asym)
        assert sym >= 20 * asym, (ref, sym, asym)


def test_bus_quantisation_with_error_feedback(plant, model):
    """Per-mille torque steps: error feedback stays near the continuous result; plain
    rounding is much worse (paper2, delay 1)."""
    cont = _rms(plant, model, "paper2", "asym", 1, "none")
    shaped = _rms(plant, model, "paper2", "asym", 1, "shaped")
    plain = _rms(plant, model, "paper2", "asym", 1, "round")
    assert shaped < 1.5 * cont
    assert plain > 5 * shaped


@pytest.mark.parametrize("effect", ["", '[[axes.y.effects]]\ntype = "delay"\ndelay = 0.0015\n'])
def test_one_thread_gives_the_bits_of_two(plant, model, effect):
    """One thread runs two rigid axes as one loop (their plants side by side); an axis with
    a transport delay runs alone.  Either way every signal is the two-thread run's."""
    from servohil.plant import machine

    if effect:
        plant = machine.parse(machine.dumps(plant) + effect, "delayed.toml")
    settings = {"x": Settings(delay=2), "y": Settings(dob="sym", delay=0, quantize="round")}
    ref = references.get("circle")
    one = simulation.simulate(plant, model, ref, settings, 1.0, threads=1)
    two = simulation.simulate(plant, model, ref, settings, 1.0, threads=2)
    for name, a in one.axes.items():
        for column, values in a.data.items():
            assert values.tobytes() == two.axes[name].data[column].tobytes(), (name, column)
    assert one.contour_um.tobytes() == two.contour_um.tobytes()


def test_contour_error_is_distance_to_the_path():
    theta = np.linspace(0, 2 * math.pi, 20001)
    path = np.column_stack([np.cos(theta), np.sin(theta)])
    pts = np.array([[1.1, 0.0], [0.0, -0.95], [math.sqrt(0.5), math.sqrt(0.5)]])
    assert contour_error(pts, path) == pytest.approx([0.1, 0.05, 0.0], abs=1e-7)
    line = np.column_stack([np.linspace(0, 1, 11), np.linspace(0, 1, 11)])
    # lagging along a diagonal path is no contour error
    assert contour_error(np.array([[0.33, 0.33]]), line)[0] == pytest.approx(0.0, abs=1e-12)


def test_csv_reference_runs(tmp_path, plant, model):
    t = np.linspace(0, 2, 201)
    rows = "\n".join(f"{a:.4f},{0.01 * math.sin(a):.6f},{0.01 * (1 - math.cos(a)):.6f}"
                     for a in t)
    path = tmp_path / "ref.csv"
    path.write_text("t,x,y\n" + rows + "\n")
    ref = references.get(str(path))
    pos, vel = ref.at(np.array([1.0, 5.0]))
    assert pos[0, 0] == pytest.approx(0.01 * math.sin(1.0), abs=1e-6)
    assert vel[1] == pytest.approx([0.0, 0.0])  # held after the end
    s = Settings()
    run = simulation.simulate(plant, model, ref, {"x": s, "y": s}, 2.0)
    assert run.summary()["contour"]["rms_um"] >= 0


@pytest.mark.subprocess
def test_simulate_json_is_deterministic():
    args = ("simulate", "--reference", "circle", "--duration", "3", "--json")
    a, b = servohil(*args), servohil(*args)
    assert a.returncode == 0, a.stderr
    assert a.stdout == b.stdout
    out = json.loads(a.stdout)
    for axis in ("x", "y"):
        assert set(out["axes"][axis]) >= {"rms_error_counts", "max_error_counts"}
    assert set(out["contour"]) >= {"rms_um", "max_um"}


@pytest.mark.subprocess
def test_simulate_human_summary():
    r = servohil("simulate", "--duration", "1", "--dob", "sym", "--delay", "0")
    assert r.returncode == 0, r.stderr
    assert "tracking error RMS" in r.stdout and "contour error" in r.stdout
    assert "counts = " in r.stdout and " µm" in r.stdout and "um" not in r.stdout.split()


@pytest.mark.subprocess
@pytest.mark.parametrize("args, needle", [
    (("simulate", "--reference", "spiral"), "unknown reference 'spiral'"),
    (("simulate", "--dob", "asymm"), "invalid choice: 'asymm'"),
    (("simulate", "--plant", "/nonexistent/plant.toml"), "no such file"),
    (("simulate", "--duration", "-3"), "must be > 0"),
    (("simulate", "--model", "model_sym", "--dob", "asym"), "needs fc_neg and fs_neg"),
    (("simulate", "--reference", "/nonexistent/ref.csv"), "no such reference file"),
    (("frobnicate",), "invalid choice: 'frobnicate'"),
])
def test_bad_input_is_one_line_and_exit_2(args, needle):
    r = servohil(*args)
    assert r.returncode == 2
    assert needle in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "Traceback" not in r.stderr


@pytest.mark.subprocess
def test_bad_files_are_one_line_and_exit_2(tmp_path):
    bad_toml = tmp_path / "bad.toml"
    bad_toml.write_text("[axes.x]\nnode_id = 1\ninertia = 'heavy'\n")
    bad_csv = tmp_path / "bad.csv"
    bad_csv.write_text("t,x,y\n0,0,0\n1,0.1,zz\n")
    backwards = tmp_path / "back.csv"
    backwards.write_text("0,0,0\n1,0,0\n0.5,0,0\n")
    for args, needle in ((("--plant", str(bad_toml)), "axes.x.inertia"),
                         (("--model", str(bad_toml)), "expected a number"),
                         (("--reference", str(bad_csv)), "line 3"),
                         (("--reference", str(backwards)), "increase strictly")):
        r = servohil("simulate", *args)
        assert r.returncode == 2, r.stderr
        assert needle in r.stderr
        assert len(r.stderr.strip().splitlines()) == 1
        assert "Traceback" not in r.stderr


@pytest.mark.subprocess
def test_paper_writes_figures_and_table(tmp_path):
    out = tmp_path / "paper"
    r = servohil("paper", "--out", str(out), "--duration", "2", "--json")
    assert r.returncode == 0, r.stderr
    table = json.loads(r.stdout)
    assert len(table["tracking"]) == 3 * 2 * 2
    assert len(table["circle_contour"]) == 3 * 2
    for name in ("fig4_5_observer_gain.png", "fig6_paper1.png", "fig7_paper2.png",
                 "fig8_circle_contour.png", "table.md", "table.json"):
        assert (out / name).stat().st_size > 0
    assert (out / "fig6_paper1.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "| paper2 | asym | 1 |" in (out / "table.md").read_text()
