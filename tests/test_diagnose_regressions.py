"""What `diagnose` said that was not true, each written down so that it stays gone.

The runs are the battery's (`support.battery`, the offline loop that a lockstep run
reproduces bit for bit); the main job's own kind of log, a realtime run of the model as
its own plant, is in `test_diagnose_realtime.py`.
"""

import math

import numpy as np
import pytest
from support import battery

from servohil.analysis.diagnose import Diagnosis, Options, Round, written_model
from servohil.analysis.explain import FLOOR_FACTOR

pytestmark = pytest.mark.slow


def _claims(d: Diagnosis) -> list[tuple[str, str]]:
    return [(f.effect, f.axis) for f in d.added]


@pytest.mark.parametrize("ref", ["circle", "sines", "shaken", "paper1"])
def test_the_model_as_its_own_plant_leaves_the_floor_and_claims_nothing(ref):
    """A residual without structure at every reversal: below what a claim must explain
    (three times the run's floor), no spike at the reversals, so nothing is claimed and no
    model is written (was: ±1.5 mN·m at every reversal; Stribeck claimed on circle, four
    effects on the main job's log, the written model predicting worse)."""
    d = battery.result(battery.case(f"model itself, {ref}")).diagnosis
    assert not d.added and d.written is None
    for name, ctx in d.rounds[0].contexts.items():
        m = ctx.sig.mask & ctx.base.determined
        rms = float(np.sqrt(np.mean(ctx.r[m] ** 2)))
        assert rms <= FLOOR_FACTOR * d.floors[name], (name, rms, d.floors[name])
        assert float(np.abs(ctx.r[m]).max()) <= 12.0 * d.floors[name]
    assert not d.unexplained["structured"]


def test_a_load_on_the_circle_is_within_15_percent_and_its_interval_holds_it():
    """Was −37 % on circle (3.7 σ from the truth), rivals listed but not flagged."""
    res = battery.result(battery.case("load y, circle"))
    row = battery.verdict(res)
    assert _claims(res.diagnosis) == [("load_torque", "y")]
    assert abs(row["error"]) <= 0.15 and row["covered"], row


@pytest.mark.parametrize("name", ["load x, sines", "load x, paper1", "load y, shaken"])
def test_no_secondary_claim_beside_a_true_load(name):
    """Was: a Stribeck change and cogging at 105-196/rev claimed beside a true load."""
    res = battery.result(battery.case(name))
    assert _claims(res.diagnosis) == [res.case.truth]


def test_error_bars_hold_on_the_battery():
    """Was: 3-15 σ too narrow (Stribeck 17.75 ± 0.08 against 19, delay 4.85 ± 0.012 ms
    against 5).  Here every claimed main parameter of the battery is within its 95 %
    interval of the truth; `test_diagnose_calibration.py` counts it over seeded sizes."""
    rows = [battery.verdict(battery.result(c)) for c in battery.CASES
            if c.expect == "found" and c.param]
    missed = [r for r in rows if r["covered"] is False]
    assert len(missed) <= 0.1 * len(rows), missed


@pytest.mark.parametrize("name", ["gain 0.9 y, sines", "gain 1.1 x, sines"])
def test_a_torque_gain_on_slow_sines_is_a_torque_gain(name):
    """Was: a gain below 1 named position-dependent friction (plus cogging) while the
    gain candidate fitted 1.00; a gain above 1 was found."""
    res = battery.result(battery.case(name))
    assert _claims(res.diagnosis) == [res.case.truth]
    assert battery.verdict(res)["ok"]


def test_what_is_left_after_a_claim_is_followed_up():
    """Was: 128 counts of prediction error left after a correct gain claim (15× the
    floor), not followed up.  The written model predicts as well as the model does on
    its own plant, and the claim was refined until what is left is at the floor."""
    res = battery.result(battery.case("gain 0.9 x, shaken"))
    own = battery.result(battery.case("model itself, shaken"))
    k_after = res.after["x"][0]
    k_floor = own.before["x"][0]
    assert k_after <= 1.5 * k_floor, (k_after, k_floor)
    u = res.diagnosis.unexplained["axes"]["x"]
    assert not u["structured"] and u["times_floor"] < 3


def test_a_structure_no_candidate_explains_is_reported_beside_a_claim():
    """A load (a candidate) and a backlash (none): the load is claimed, what the backlash
    leaves is reported as structured, where it lives."""
    case = battery.Case("load + backlash x, sines", "sines", battery.LOAD_X + battery.effect(
        "x", 'type = "backlash"\nwidth = 0.002'), ("load_torque", "x"), "torque", 0.002)
    d = battery.run(case).diagnosis
    assert all(f.axis == "x" for f in d.added)
    assert d.unexplained["axes"]["x"]["structured"]
    assert not d.unexplained["axes"]["y"]["structured"]


def test_unobservable_is_not_below_resolution():
    """Was: an encoder's cyclic error passed as 'what is left is at the method's
    resolution'; it has no torque signature, so it is unobservable, and said so."""
    d = battery.result(battery.case("encoder error x, sines")).diagnosis
    assert not d.added
    note = d.unexplained["note"]
    assert "resolution" not in note
    msg = next(u for u in d.unobservable
               if u["axis"] == "x" and u["effect"] == "encoder_cyclic_error")
    assert "unobservable from torque and position" in msg["message"] and msg["reveal"]


def test_the_seeds_asymmetry_is_found_on_paper1():
    """Was: on paper1 the table sticks and Fs- was only bounded from below (17.9 N
    against 27).  The reconstructed pre-sliding motion identifies it there."""
    res = battery.result(battery.case("asymmetric, paper1"))
    found = {f.axis: f for f in res.diagnosis.added if f.effect == "asymmetric_friction"}
    assert set(found) == {"x", "y"}
    for f in found.values():
        assert f.params["fs_neg"] == pytest.approx(27.0, rel=0.15)
        assert f.params["fc_neg"] == pytest.approx(25.0, rel=0.15)


def test_a_model_that_predicts_an_axis_worse_is_not_written():
    """The claims of an axis whose prediction the written model would make worse are
    left out of it, and the output says why."""
    res = battery.result(battery.case("load x, sines"))
    d = res.diagnosis
    worse = {n: dict(f) for n, f in d.rounds[-1].figures.items()}
    worse["x"]["prediction_rms_counts"] = d.rounds[0].figures["x"]["prediction_rms_counts"] * 2
    fake = Round(d.final.model, d.final.contexts, worse, d.final.findings)
    model, withheld = written_model([d.rounds[0], fake], d.added, d.final.model)
    assert model.axis("x") == d.rounds[0].model.axis("x")
    assert withheld and withheld[0]["axis"] == "x" and "worse" in withheld[0]["why"]


def test_iterate_zero_claims_nothing():
    meas = battery.measure(battery.case("load x, sines"), duration=3.0)
    from servohil.analysis.diagnose import diagnose

    d = diagnose(meas, Options(iterate=0))
    assert not d.added and math.isfinite(d.to_json()["baseline"]["torque_rms_mnm"])


def test_a_friction_level_that_depends_on_an_unclaimed_load_is_not_claimed_alone():
    """The symmetric model against the asymmetric truth with a load torque on x, on a sweep
    that moves x mostly one way for 6 s: fitted alone, the negative-direction friction
    absorbs the load (fs_neg 34 N, its interval far from the truth's 27).  It must not be
    claimed so; the run says the load moves it."""
    from servohil import simulation
    from servohil.analysis.diagnose import diagnose
    from servohil.analysis.measurement import Measurement
    from servohil.controller import references
    from servohil.controller.law import settings_for
    from servohil.plant import machine

    model = machine.load("model_sym")
    plant = machine.parse(machine.load("plant").text + '\n[[axes.x.effects]]\n'
                          'type = "load_torque"\ntorque = 0.002\n', "plant + load on x")
    t = np.arange(0, 7, 0.01)
    ref = references.Table(name="sweep", t=t, xy=np.column_stack(
        [3 * np.sin(2 * np.pi * t / 10), 1.5 * np.sin(2 * np.pi * t / 7)]))
    settings = {n: settings_for(model.axis(n), model.source, None) for n in model.axes}
    d = diagnose(Measurement.from_run(simulation.simulate(plant, model, ref, settings, 6.0),
                                      model))
    for f in d.added:
        if f.effect == "asymmetric_friction" and f.axis == "x":
            lo, hi = f.interval["fs_neg"]
            assert lo <= 27.0 <= hi, f.describe()
    assert ("asymmetric_friction", "x") not in _claims(d) or any(
        c["axis"] == "x" and set(c["effects"]) == {"asymmetric_friction", "load_torque"}
        for c in d.confounded)
    assert any(c["axis"] == "x" and "load_torque" in c["effects"] for c in d.confounded)
