"""Hidden effects through real logs: lockstep runs of the two processes, then diagnose.

For each effect: a plant file with it at a realistic size, a model without it,
`servohil run --clock lockstep --plant P --model M --reference R --log-dir DIR`, and
`servohil diagnose DIR --model M --json` on the controller's log only.  The true effect
must come first on the right axis, its main parameter within 15 % of the truth, a held-out
reduction of at least 0.5, and the model written with `--write-model` must leave at most
half the squared torque residual on that axis.  (load_torque has its own real-log test in
test_diagnose_cli.py.)  The seed's story closes the file: symmetric model against the
asymmetric truth, diagnose, write, run again with the written model.
"""

from __future__ import annotations

import itertools
import json
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
from support.cli import servohil

from servohil.commands.cli import main
from servohil.plant import machine

pytestmark = [pytest.mark.subprocess, pytest.mark.slow]

DURATION = 5.0
SEED_STORY_S = 15.0  # paper1: the symmetric DOB's error builds after the 7.5 s reversal


def sweep(amplitude: float, period: float, t_end: float = DURATION + 2) -> np.ndarray:
    """t, x = A·sin(2πt/T), y = A/2·sin(2πt/0.7T) [rad]."""
    t = np.arange(0, t_end, 0.01)
    return np.column_stack([t, amplitude * np.sin(2 * np.pi * t / period),
                            0.5 * amplitude * np.sin(2 * np.pi * t / (0.7 * period))])


def mixed() -> np.ndarray:
    """The ±2 rad sweep with a 5 Hz, ±0.04 rad shake on top: friction and inertia torque."""
    a, b = sweep(2.0, 10.0), sweep(0.04, 0.2)
    a[:, 1:] += b[:, 1:]
    return a


REFS = {"travel": lambda: sweep(3.0, 10.0),  # ±3 rad, both directions in 5 s on y
        "shake": lambda: sweep(0.05, 0.2),  # 5 Hz, ±40 rad/s²
        "mixed": mixed}


def effect(axis: str, body: str) -> str:
    return f"\n[[axes.{axis}.effects]]\n{body}\n"


def _plant(spec: str) -> str:
    model = machine.load("model").text
    if spec == "truth":
        return machine.load("plant").text
    if spec == "viscous":  # σ2 of the x axis only
        return model.replace("sigma2 = 1083.0", "sigma2 = 2500.0", 1)
    if spec == "stribeck":  # Fs+ of the x axis only
        return model.replace("fs_pos = 15.0", "fs_pos = 20.0", 1)
    return model + spec


# name: (model, plant, reference, axis, main parameter, truth)
CASES = {
    "cogging": ("model", effect("y", 'type = "cogging"\namplitude = [0.001]\n'
                                'harmonic = [6.0]\nphase = [0.5]'), "travel",
                "y", "amplitude", 0.001),
    "torque_gain": ("model", effect("x", 'type = "torque_gain"\ngain = 0.9'), "mixed",
                    "x", "gain", 0.9),
    "inertia": ("model", effect("x", 'type = "inertia"\nadded_mass = 20.0'), "shake",
                "x", "added_mass", 20.0),
    "viscous": ("model", "viscous", "travel", "x", "sigma2", 2500.0),
    "position_friction": ("model", effect("x", 'type = "position_friction"\n'
                                          'position = [-0.001, 0.001]\nscale = [0.8, 1.3]'),
                          "travel", "x", "scale", None),
    "delay": ("model", effect("x", 'type = "delay"\ndelay = 0.008'), "mixed",
              "x", "delay", 0.008),
    # static friction 20 N instead of 15 N on x, positive direction; fs and vs trade off,
    # so only fs_pos is checked (vs came out 2.1e-3 against 1e-3 m/s)
    "stribeck": ("model", "stribeck", "travel", "x", "fs_pos", 20.0),
    # the truth is asymmetric on both axes: either may come first
    "asymmetric_friction": ("model_sym", "truth", "travel", "xy", "fs_neg", 27.0),
}

# runs of the model itself and of two hidden effects at once, both under `model`
OTHER_RUNS = {"identical": "",
              "two effects": effect("x", 'type = "load_torque"\ntorque = 0.002')
              + effect("y", 'type = "cogging"\namplitude = [0.001]\nharmonic = [6.0]\n'
                       'phase = [0.5]')}




def lockstep(tmp, plant: str, model, ref: str) -> Path:
    """The run directory of a lockstep run of `plant` under `model` on reference `ref`."""
    (tmp / "plant.toml").write_text(_plant(plant))
    np.savetxt(tmp / "ref.csv", REFS[ref](), delimiter=",")
    out = tmp / "run"
    r = servohil("run", "--clock", "lockstep", "--plant", tmp / "plant.toml", "--model",
                 model, "--reference", tmp / "ref.csv", "--duration", DURATION,
                 "--log-dir", out)
    assert r.returncode == 0, r.stderr
    return out


def tracking(model) -> dict:
    """Per-axis tracking errors of a lockstep run of the truth on paper1 (no log)."""
    r = servohil("run", "--clock", "lockstep", "--reference", "paper1", "--duration",
                 SEED_STORY_S, "--model", model, "--no-record", "--json")
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """All the module's lockstep runs, two at a time (each is two processes that take
    turns), started on first use: name -> future of the run directory."""
    with ThreadPoolExecutor(max_workers=2) as pool:
        futures = {name: pool.submit(lockstep, tmp_path_factory.mktemp(name), plant, model,
                                     ref)
                   for name, (model, plant, ref, *_rest) in CASES.items()}
        for name, plant in OTHER_RUNS.items():
            futures[name] = pool.submit(lockstep, tmp_path_factory.mktemp(name), plant,
                                        "model", "travel")
        futures["paper1 model_sym"] = pool.submit(tracking, "model_sym")
        yield lambda name: futures[name].result()
        for f in futures.values():
            f.cancel()


def diagnose_json(capsys, *argv) -> dict:
    rc = main(["diagnose", *map(str, argv), "--json"])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    return json.loads(cap.out)


@pytest.mark.parametrize("name", list(CASES))
def test_hidden_effect_through_a_real_log(name, runs, tmp_path, capsys):
    model, _plant_spec, _ref, axis, param, truth = CASES[name]
    run_dir = runs(name)
    written = tmp_path / "found.toml"
    j = diagnose_json(capsys, run_dir, "--model", model, "--write-model", written)
    top = j["findings"][0]
    assert top["effect"] == name and top["axis"] in axis, [
        (f["effect"], f["axis"], f["reduction"]) for f in j["findings"][:4]]
    axis = top["axis"]
    assert top["significant"]
    key, value = top["main"]["name"], top["main"]["value"]
    if name == "position_friction":  # the largest departure, against the true line
        key, i = key.rstrip("]").split("[")
        truth = float(np.interp(top["params"]["position"][int(i)], [-0.001, 0.001],
                                [0.8, 1.3]))
    assert key == param
    assert value == pytest.approx(truth, rel=0.15)
    assert top["reduction"] >= 0.5
    assert name in [e.type for e in machine.load(written).axis(axis).effects] or (
        name in ("viscous", "stribeck", "asymmetric_friction"))  # these change [friction] instead
    again = diagnose_json(capsys, run_dir, "--model", written)
    before = j["axes"][axis]["torque_rms_mnm"]
    after = again["axes"][axis]["torque_rms_mnm"]
    assert 1 - (after / before) ** 2 >= 0.5, (before, after)
    assert not any(f["significant"] and (f["effect"], f["axis"]) == (name, axis)
                   for f in again["findings"])


def test_seed_story_symmetric_model_diagnosed_then_tracking_falls_10x(runs, tmp_path, capsys):
    """Symmetric model vs the asymmetric truth: diagnose names asymmetric_friction on both
    axes with Fc-/Fs- near 25/27 N; the written model's run (asymmetric DOB, its default
    when the model has fc_neg/fs_neg) tracks the seed's paper1 at least 10x better.

    The identification run is the ±3 rad sweep: under the symmetric controller on paper1
    the table never slides in the negative direction, so Fs- is not seen there.
    """
    run_dir = runs("asymmetric_friction")
    written = tmp_path / "found.toml"
    j = diagnose_json(capsys, run_dir, "--model", "model_sym", "--iterate", "2",
                      "--write-model", written)
    found = {f["axis"]: f["params"] for f in j["findings"][:2]
             if f["effect"] == "asymmetric_friction" and f["significant"]}
    assert set(found) == {"x", "y"}, j["findings"][:3]
    for p in found.values():
        assert p["fc_neg"] == pytest.approx(25.0, rel=0.15)
        assert p["fs_neg"] == pytest.approx(27.0, rel=0.15)
    m = machine.load(written)
    assert all(m.axis(n).friction.fs_neg is not None for n in ("x", "y"))
    sym, asym = runs("paper1 model_sym"), tracking(written)
    assert set(sym["settings"]["dob"].values()) == {"sym"}
    assert set(asym["settings"]["dob"].values()) == {"asym"}
    for n in ("x", "y"):
        before = sym["axes"][n]["rms_error_counts"]
        after = asym["axes"][n]["rms_error_counts"]
        assert after * 10 <= before, (n, before, after)


def test_identical_plant_claims_nothing_on_a_real_log(runs, capsys):
    j = diagnose_json(capsys, runs("identical"), "--model", "model")
    assert not any(f["significant"] for f in j["findings"]), j["findings"][:3]
    assert not j["unexplained"]["structured"]


def test_two_hidden_effects_iterate_3_on_a_real_log(runs, capsys):
    j = diagnose_json(capsys, runs("two effects"), "--model", "model", "--iterate", "3")
    added = [w["added"] for w in j["waterfall"][1:]]
    assert {"load_torque (x)", "cogging (y)"} <= set(added[:2]), added
    w = [s["torque_rms_mnm"] for s in j["waterfall"]]
    drops = [1 - (b / a) ** 2 for a, b in itertools.pairwise(w)][:2]
    assert all(d > 0.2 for d in drops), w
    assert w[2] ** 2 < 0.2 * w[0] ** 2, w
