"""diagnose on the offline loop: a plant WITH a hidden effect, a model WITHOUT it.

Only counts and commands reach the analysis (`Measurement.from_run`), as on the bus.
Each case checks that the true effect is named first on the right axis, its main
parameter within 15 % of the truth, a held-out reduction of at least 0.5, and that the
model written with the finding leaves at most half the squared error.
"""

import itertools
import math

import numpy as np
import pytest

from servohil import simulation
from servohil.analysis.diagnose import Options, diagnose
from servohil.analysis.measurement import Measurement
from servohil.controller import references
from servohil.controller.law import Settings, default_dob
from servohil.plant import machine

DURATION = 8.0


def sweep(amplitude: float, period: float, t_end: float = DURATION + 1) -> references.Table:
    """x: A·sin(2πt/T), y: A/2·sin(2πt/0.7T) [rad] (the PTC needs |ω| <= 2 rad/s)."""
    t = np.arange(0, t_end, 0.01)
    xy = np.column_stack([amplitude * np.sin(2 * np.pi * t / period),
                          0.5 * amplitude * np.sin(2 * np.pi * t / (0.7 * period))])
    return references.Table(name="sweep", t=t, xy=xy)


TRAVEL = sweep(3.0, 10.0)  # ±3 rad: angle-periodic and position effects
SHAKE = sweep(0.05, 0.2)  # 5 Hz, ±40 rad/s²: inertia


def effect(axis: str, body: str) -> str:
    return f"\n[[axes.{axis}.effects]]\n{body}\n"


def measure(plant_text: str, model: machine.Machine, ref, duration: float = DURATION):
    plant = machine.parse(plant_text, "hidden-plant")
    settings = {n: Settings(dob=default_dob(model.axis(n))) for n in ("x", "y")}
    run = simulation.simulate(plant, model, ref, settings, duration)
    return Measurement.from_run(run, model)


def _model(name):
    return machine.load(name)


CASES = {
    "load_torque": ("model", effect("x", 'type = "load_torque"\ntorque = 0.002'), TRAVEL,
                    "x", "torque", 0.002),
    "cogging": ("model", effect("y", 'type = "cogging"\namplitude = [0.001]\n'
                                'harmonic = [6.0]\nphase = [0.5]'), TRAVEL,
                "y", "amplitude", 0.001),
    "torque_gain": ("model", effect("x", 'type = "torque_gain"\ngain = 0.9'), TRAVEL,
                    "x", "gain", 0.9),
    "inertia": ("model", effect("x", 'type = "inertia"\nadded_mass = 20.0'), SHAKE,
                "x", "added_mass", 20.0),
    "viscous": ("model", "viscous", TRAVEL, "x", "sigma2", 2500.0),
    "position_friction": ("model", effect("x", 'type = "position_friction"\n'
                                          'position = [-0.001, 0.001]\nscale = [0.8, 1.3]'),
                          TRAVEL, "x", "scale", None),
    "asymmetric_friction": ("model_sym", "plant", TRAVEL, "x", "fs_neg", 27.0),
}


def _plant_text(model: machine.Machine, spec: str) -> str:
    if spec == "plant":
        return machine.load("plant").text
    if spec == "viscous":  # σ2 of the x axis only
        return model.text.replace("sigma2 = 1083.0", "sigma2 = 2500.0", 1)
    return model.text + spec


@pytest.mark.slow
@pytest.mark.parametrize("name", list(CASES))
def test_hidden_effect_named_and_error_falls(name):
    model_name, spec, ref, axis, param, truth = CASES[name]
    model = _model(model_name)
    meas = measure(_plant_text(model, spec), model, ref)
    d = diagnose(meas)
    top = d.added[0] if d.added else d.rounds[0].findings[0]
    assert (top.effect, top.axis) == (name, axis), [f.describe() for f in d.rounds[0].findings]
    assert top.significant
    key, value, _sigma = top.main
    if name == "position_friction":  # the largest departure, against the true line
        key, i = key.rstrip("]").split("[")
        truth = float(np.interp(top.params["position"][int(i)], [-0.001, 0.001], [0.8, 1.3]))
    assert key == param
    assert value == pytest.approx(truth, rel=0.15)
    assert top.reduction >= 0.5
    written = machine.parse(machine.dumps(d.model), "written")
    again = diagnose(meas.with_model(written))
    before = d.waterfall()[0]["torque_rms_mnm"]
    after = again.waterfall()[0]["torque_rms_mnm"]
    assert 1 - (after / before) ** 2 >= 0.5
    assert not any(f.significant and f.effect == name and f.axis == axis
                   for f in again.rounds[0].findings)


def test_identical_plant_claims_nothing():
    model = _model("model")
    d = diagnose(measure(model.text, model, TRAVEL))
    assert not any(f.significant for f in d.rounds[0].findings)
    assert not d.added
    assert not d.unexplained["structured"]
    out = d.to_json()
    assert set(out["baseline"]) >= {"prediction_rms_counts", "torque_rms_mnm", "fit_percent"}
    for f in out["findings"]:
        assert set(f) >= {"effect", "axis", "params", "reduction", "significant"}


def test_backlash_is_left_unexplained():
    """No candidate models a dead band: nothing is claimed, the residual is reported."""
    model = _model("model")
    d = diagnose(measure(model.text + effect("x", 'type = "backlash"\nwidth = 0.002'),
                         model, TRAVEL))
    assert not any(f.significant for f in d.rounds[0].findings)
    u = d.unexplained
    assert u["structured"] and u["axes"]["x"]["structured"]
    assert u["axes"]["x"]["torque_rms_mnm"] > 3 * u["axes"]["y"]["torque_rms_mnm"]
    assert u["axes"]["x"]["spectrum_peaks_hz"]


def test_two_hidden_effects_iterate_waterfall():
    model = _model("model")
    text = model.text + effect("x", 'type = "load_torque"\ntorque = 0.002') + effect(
        "y", 'type = "cogging"\namplitude = [0.001]\nharmonic = [6.0]\nphase = [0.5]')
    d = diagnose(measure(text, model, TRAVEL), Options(iterate=3))
    found = {(f.effect, f.axis) for f in d.added}
    assert {("load_torque", "x"), ("cogging", "y")} <= found
    w = [s["torque_rms_mnm"] for s in d.waterfall()]
    assert len(w) >= 3
    drops = [1 - b / a for a, b in itertools.pairwise(w)][:2]
    assert all(x > 0.1 for x in drops), w
    assert w[2] < 0.5 * w[0]


def test_measurement_alignment():
    """u_k = c_{k-1}: the torque acting during [k, k+1) is the previous cycle's command."""
    model = _model("model")
    meas = measure(model.text, model, TRAVEL, duration=1.0)
    a = meas.axes["x"]
    assert a.applied[0] == 0 and np.array_equal(a.applied[1:], a.command[:-1])
    assert math.isclose(meas.ts, 1e-3)


def test_progress_bar_on_stderr(capsys):
    model = _model("model")
    diagnose(measure(model.text, model, TRAVEL, duration=2.0), Options(progress=True))
    err = capsys.readouterr().err
    assert "diagnose [" in err and "100%" in err
