"""The analysis' parts on the offline loop: the reconstructed motion against the
emulator's truth, the residual at the floor, the statistics, the long-log segments.

The truth (the plant's bristle state, recorded by the offline loop) is used here to check
the analysis, never by it: only counts and commands reach `diagnose`.
"""

import math

import numpy as np
import pytest
from support import battery

from servohil import simulation
from servohil.analysis import stats
from servohil.analysis.confounding import information_condition
from servohil.analysis.diagnose import Options, diagnose
from servohil.analysis.measurement import Measurement
from servohil.analysis.motion import reconstruct
from servohil.analysis.residual import residual
from servohil.controller import references
from servohil.controller.law import Settings, default_dob
from servohil.plant import machine


def _offline(plant_text: str, ref, duration: float, model: str = "model"):
    m = machine.load(model)
    settings = {n: Settings(dob=default_dob(m.axis(n))) for n in m.axes}
    run = simulation.simulate(machine.parse(plant_text), m, ref, settings, duration)
    return run, Measurement.from_run(run, m)


@pytest.fixture(scope="module")
def paper1_itself():
    model = machine.load("model")
    return _offline(model.text, references.get("paper1"), 30.0)


def test_the_bristle_state_follows_the_truth_through_reversals(paper1_itself):
    """The stiff pre-sliding: one count of table travel is worth ~0.07 mN·m of friction
    torque, and the sub-count vibration the quantised torque excites decides the
    bristles' hysteresis; the reconstructed z stays within a tenth of a count."""
    run, meas = paper1_itself
    axis = meas.model.axis("x")
    sig = meas.signals("x", 50.0)
    p, tab = axis.kernel_params()
    res = residual(sig, axis, reconstruct(sig.measured, sig.applied, sig.dt, p, tab))
    m = sig.mask & res.determined
    count_m = axis.screw_constant * 2 * math.pi / axis.encoder_counts  # table travel
    z_err = res.z[m] - run.axes["x"].data["z"][m]
    assert np.sqrt(np.mean(z_err**2)) < 0.1 * count_m  # was 3.8 counts
    rms, peak = np.sqrt(np.mean(res.r[m] ** 2)), np.abs(res.r[m]).max()
    assert rms < 0.005e-3 and peak < 0.03e-3, (rms, peak)  # N m; was 0.26 / 1.6 mN·m


def test_measurement_alignment():
    """u_k = c_{k-1}: the torque acting during [k, k+1) is the previous cycle's command."""
    model = machine.load("model")
    _run, meas = _offline(model.text, references.get("paper2"), 1.0)
    a = meas.axes["x"]
    assert a.applied[0] == 0 and np.array_equal(a.applied[1:], a.command[:-1])
    assert math.isclose(meas.ts, 1e-3)


def test_a_long_log_is_analysed_on_segments_with_the_same_answer():
    case = battery.case("load x, sines")
    meas = battery.measure(case, duration=80.0)
    d = diagnose(meas, Options(analysed_s=30.0, segment_s=10.0))
    out = d.to_json()["settings"]
    assert len(out["segments_s"]) == 3 and out["analysed_s"] == pytest.approx(30.0)
    assert [(f.effect, f.axis) for f in d.added] == [("load_torque", "x")]
    assert d.added[0].params["torque"] == pytest.approx(0.002, rel=0.01)


def test_information_condition_names_what_a_run_cannot_separate():
    """The excitation's figure of merit: on slow sines the torque needed is nearly all
    friction, so a torque gain and the friction levels are nearly one direction; a shake
    adds inertia torque and separates them."""
    model = machine.load("model")
    slow = battery.measure(battery.case("model itself, sines"), duration=6.0)
    shaken = battery.measure(battery.case("model itself, shaken"), duration=6.0)
    a, b = information_condition(slow), information_condition(shaken)
    for info in (a, b):
        assert set(info) == {"x", "y"}
        assert {"condition", "columns", "least_separable", "smallest_claimable"} <= set(
            info["x"])
    assert a["x"]["smallest_claimable"]["added_mass"] > 5 * b["x"]["smallest_claimable"][
        "added_mass"]
    assert model.axes


def test_hac_intervals_hold_on_correlated_noise():
    """The sandwich with Andrews' bandwidth on AR(1) errors: the 95 % interval of a mean
    holds the truth about 95 % of the time, where the i.i.d. formula would not."""
    rng = np.random.default_rng(7)
    hits = naive = 0
    trials = 300
    for _ in range(trials):
        e = np.empty(2000)
        e[0] = rng.normal()
        for k in range(1, e.size):
            e[k] = 0.9 * e[k - 1] + rng.normal()
        x = np.ones((e.size, 1))
        beta = float(e.mean())
        cov, dof = stats.hac(x, e - beta)
        t = stats.t_quantile(0.95, dof)
        hits += abs(beta) <= t * math.sqrt(cov[0, 0])
        naive += abs(beta) <= 1.96 * e.std() / math.sqrt(e.size)
    assert hits / trials >= 0.9
    assert naive / trials < 0.6


def test_backlash_is_left_unexplained():
    """No candidate models a dead band: nothing is claimed for it, its residual is
    reported as structure on its axis."""
    model = machine.load("model")
    ref = battery.REFERENCES["sines"][0](8.0)
    _run, meas = _offline(model.text + battery.effect("x", 'type = "backlash"\nwidth = 0.002'),
                          ref, 8.0)
    d = diagnose(meas)
    assert not d.written or all(f.axis == "x" for f in d.added)
    u = d.unexplained
    assert u["structured"] and u["axes"]["x"]["structured"]
    assert not u["axes"]["y"]["structured"]


def test_progress_bar_on_stderr(capsys):
    meas = battery.measure(battery.case("model itself, sines"), duration=2.0)
    diagnose(meas, Options(progress=True))
    err = capsys.readouterr().err
    assert "diagnose [" in err and "100%" in err


def _finding(effect, x, r0, params):
    from types import SimpleNamespace

    from servohil.analysis.explain import Finding, Fit

    theta = np.linalg.lstsq(x, r0, rcond=None)[0]
    r = r0 - x @ theta
    red = 1 - float(r @ r) / float(r0 @ r0)
    cand = SimpleNamespace(idx=np.arange(r0.size), derived=frozenset())
    return Finding(effect, "y", params, {}, red, red, 1e-9, -10.0, 100.0,
                   float(np.sqrt(np.mean(r0**2))), float(np.sqrt(np.mean(r**2))),
                   float(np.sqrt(max(np.mean(r0**2) - np.mean(r**2), 0))), ("p", 0.0, 0.0),
                   significant=True, candidate=cand, theta=theta, fit=Fit(theta, r, x))


def test_two_candidates_that_explain_the_same_residual_are_named_not_claimed():
    """The rivals test and its sentence: two regressors that are one direction on this run
    (a load and a friction level while the axis moves one way) explain the same residual;
    a regressor of its own (a harmonic) is not a rival."""
    from types import SimpleNamespace

    from servohil.analysis import confounding

    rng = np.random.default_rng(3)
    n = 4000
    const = np.ones((n, 1))
    one_way = const * (1 + 1e-5 * rng.normal(size=(n, 1)))
    harmonic = np.sin(np.linspace(0, 60, n))[:, None]
    r0 = 2e-3 * const[:, 0] + 1e-6 * rng.normal(size=n)
    a = _finding("load_torque", const, r0, {"torque": 2e-3})
    b = _finding("asymmetric_friction", one_way, r0, {"fc_neg": 1.0, "fs_neg": 1.0})
    c = _finding("cogging", harmonic, r0, {"amplitude": [0.0]})
    rnd = SimpleNamespace(findings=[a, b, c], contexts={"y": SimpleNamespace(r=r0)})
    clash = confounding.rivals(rnd, a, floor=1e-7)
    assert [x["rival"] for x in clash] == ["asymmetric_friction"]
    s = confounding.statement("y", "load_torque", clash[0])
    assert s["message"].startswith("load_torque y and asymmetric_friction y explain the same "
                                   "residual; this run cannot separate them")
    assert "both directions" in s["excitation"]
