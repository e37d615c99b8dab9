"""An axis nothing can be said about is said to be so, for its true reason.

Two reasons: too few of its cycles are fit for analysis at all (a log whose TPDOs were
mostly lost: the samples are missing, not the motion), or the axis did not move enough
for its bristle state to be known.  Either way nothing is claimed for it, the other axis
is analysed as usual, and no figure of an empty selection is made up (NaN, not 0) or
warned about by numpy.  An axis without a single position, or whose first ten seconds
(the floor's span) are missing, no longer stops the diagnosis (np.interp had no points).
"""

import json
import math
import warnings

import numpy as np
import pytest
from support import battery

from servohil.analysis.diagnose import diagnose
from servohil.commands.diagnose import finite, text

pytestmark = pytest.mark.slow


def _unobservable_any(d, axis: str) -> dict:
    entries = [u for u in d.to_json()["unobservable"] if u["axis"] == axis
               and u["effect"] == "any"]
    assert len(entries) == 1, d.to_json()["unobservable"]
    return entries[0]


def test_an_axis_whose_cycles_are_mostly_missing_is_named_for_them():
    meas = battery.measure(battery.case("model itself, sines"), duration=6.0)
    x = meas.axes["x"]
    lost = np.random.default_rng(7).random(x.counts.size) < 0.9
    x.counts[lost] = np.nan
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        d = diagnose(meas)
    assert not d.added
    u = _unobservable_any(d, "x")
    assert "did not move" not in u["message"]
    assert f"{int(lost.sum())} missing" in u["message"], u["message"]
    assert "fewer missing" in u["reveal"]
    left = d.to_json()["unexplained"]
    assert not left["axes"]["x"]["usable"] and left["axes"]["y"]["usable"]
    assert "missing" in left["axes"]["x"]["note"]
    figures = d.rounds[0].figures["x"]
    assert math.isnan(figures["window_simulation_rms_counts"])  # nothing compared: no 0.0
    json.dumps(finite(d.to_json()), allow_nan=False)  # what --json prints: NaN as null


def test_no_axis_to_analyse_is_not_called_a_residual_at_the_floor():
    meas = battery.measure(battery.case("model itself, sines"), duration=6.0)
    rng = np.random.default_rng(8)
    for a in meas.axes.values():
        a.counts[rng.random(a.counts.size) < 0.9] = np.nan
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        d = diagnose(meas)
    assert not d.added
    note = d.to_json()["unexplained"]["note"]
    assert "noise floor" not in note and "no axis could be analysed" in note
    printed = text(d.to_json())
    assert "did not move" not in printed and printed.count("cycles can be analysed") == 2


def test_a_parked_axis_is_said_not_to_have_moved():
    d = battery.result(battery.case("model itself, parked")).diagnosis
    u = _unobservable_any(d, "y")
    assert u["message"].startswith("axis y did not move enough"), u["message"]
    assert "both directions" in u["reveal"]


def test_an_axis_without_a_single_position_leaves_the_other_analysed():
    case = battery.case("load x + cogging y, sines")
    meas = battery.measure(case)
    meas.axes["x"].counts[:] = np.nan
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        d = diagnose(meas)
    assert [(f.effect, f.axis) for f in d.added] == [("cogging", "y")]
    assert "0 of its" in _unobservable_any(d, "x")["message"]
    assert math.isnan(d.floors["x"])


def test_a_gap_longer_than_the_floors_span_at_the_start_of_a_log():
    """The floor is measured from the axis' first position on: a log whose first ten
    seconds of x were lost still has a floor for x, and its load is found."""
    meas = battery.measure(battery.case("load x + cogging y, sines"), duration=16.0)
    gap = int(10.5 / meas.ts)
    meas.axes["x"].counts[:gap] = np.nan
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        d = diagnose(meas)
    assert math.isfinite(d.floors["x"]) and d.floors["x"] > 0
    assert {(f.effect, f.axis) for f in d.added} == {("load_torque", "x"), ("cogging", "y")}
