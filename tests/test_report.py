"""`diagnose --report`: what a reader sees, checked in the page's text and files."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from servohil import simulation
from servohil.analysis import report
from servohil.analysis.diagnose import diagnose
from servohil.analysis.measurement import Measurement
from servohil.controller import references
from servohil.controller.law import settings_for
from servohil.plant import machine


@pytest.fixture(scope="module")
def diagnosis():
    """The offline loop of a load torque on x that the model lacks, on a ±3 rad sweep."""
    model = machine.load("model")
    plant = machine.parse(model.text + '\n[[axes.x.effects]]\ntype = "load_torque"\n'
                          'torque = 0.002\n', "plant with a load")
    t = np.arange(0, 6, 0.01)
    ref = references.Table(name="sweep", t=t, xy=np.column_stack(
        [3 * np.sin(2 * np.pi * t / 10), 1.5 * np.sin(2 * np.pi * t / 7)]))
    settings = {n: settings_for(model.axis(n), model.source, None) for n in model.axes}
    run = simulation.simulate(plant, model, ref, settings, 5)
    return diagnose(Measurement.from_run(run, model))


@pytest.mark.slow
def test_the_page(diagnosis, tmp_path):
    assert diagnosis.added and diagnosis.added[0].effect == "load_torque"
    out = tmp_path / "rep"
    report.write(diagnosis, str(out), rounds=[{"round": 0, "model": "model", "claims": [
        "load_torque (x)"], "axes": {"x": {"rms_error_counts": 12.5},
                                     "y": {"rms_error_counts": 3.25}}}])
    page = (out / "index.html").read_text()
    assert not re.search(r"\d\.\d{9,}", page)  # no raw 17-digit floats
    # parameters in the units one reads: the 2 mN·m load as mN·m, to the digits σ supports
    m = re.search(r"torque = (\d\.\d{4}) ± (0\.\d{4}) mN·m", page)
    assert m and abs(float(m[1]) - 2.0) < 3 * float(m[2]), m
    assert " N m" not in page
    for n in ("x", "y"):  # the waterfall and what is left, per axis
        assert f"torque residual {n} [mN·m RMS]" in page
        assert f"10-step prediction {n} [counts RMS]" in page
    assert "95 % interval" in page and "held-out reduction" in page
    for section in ("Identification rounds", "Claims", "Waterfall", "What is left",
                    "What this run cannot separate or see", "Axis x", "Axis y"):
        assert f">{section}<" in page, section
    left = page[page.index(">What is left<"):page.index(">Candidates not claimed<")]
    assert "<table>" in left and "{" not in left  # a table, not a JSON dump
    pngs = {p.name for p in out.glob("*.png")}
    assert {"waterfall.png", "residual_x.png", "residual_y.png", "trajectory_x.png"} <= pngs
    assert any(n.startswith("claim_") and n.endswith("_load_torque_x.png") for n in pngs)
    for cap in re.findall(r"<figcaption>(.*?)</figcaption>", page):
        assert cap.startswith(("axis ", "the torque residual and the 10-step prediction")), cap


def test_numbers_and_angles():
    assert report.number(26.7312, 0.68) == "26.73"
    assert report.number(0.0020123, 1.2e-5) == "0.002012"
    assert report.number(1083.0, None) == "1083"
    th = np.array([0.0, 0.1, -0.1, 2 * math.pi - 0.1, 3 * math.pi, 100.0])
    w = report.wrap_angle(th)
    assert (w > -math.pi).all() and (w <= math.pi).all()
    np.testing.assert_allclose(np.cos(w), np.cos(th))
    np.testing.assert_allclose(w[:4], [0.0, 0.1, -0.1, -0.1], atol=1e-12)
    # the motor-angle panel spans (−π, π] only for a motor that turned a revolution
    assert report._turns(np.linspace(-1, 6, 50)) and not report._turns(np.linspace(-0.3, 0.3, 50))


def test_parameters_in_the_units_a_reader_uses():
    pf = {"effect": "position_friction", "axis": "x",
          "params": {"position": [-0.001, 0.0, 0.001], "scale": [0.8, 1.05, 1.3]},
          "uncertainty": {"position": [0.0, 0.0, 0.0], "scale": [0.0012, 0.0011, 0.0093]},
          "main": {"name": "scale[2]", "value": 1.3, "sigma": 0.0093,
                   "interval_95": [1.2818, 1.3182]}}
    assert report.parameters(pf) == ("position = [-1.000, 0.000, 1.000] mm; "
                                     "scale = [0.8000, 1.0500, 1.3000]")
    assert report.claim_summary(pf) == ("position_friction (x) scale at 1.000 mm = 1.3000, "
                                        "95 % [1.2818, 1.3182]")
    gain = {"effect": "torque_gain", "axis": "y", "params": {"gain": 0.9}, "uncertainty":
            {"gain": 0.0011}, "main": {"name": "gain", "value": 0.9, "sigma": 0.0011,
                                       "interval_95": [0.8978, 0.9022]}}
    assert report.claim_summary(gain) == "torque_gain (y) gain = 0.9000, 95 % [0.8978, 0.9022]"
    asym = {"effect": "asymmetric_friction", "axis": "x", "not_determined": ["fc_neg"],
            "params": {"fc_neg": 23.02, "fs_neg": 27.02},
            "uncertainty": {"fc_neg": None, "fs_neg": 0.087},
            "main": {"name": "fs_neg", "value": 27.02, "sigma": 0.087, "interval_95": None}}
    assert report.parameters(asym) == ("fc_neg = 23.02 N (not determined by this run); "
                                       "fs_neg = 27.020 ± 0.087 N")
    assert report.claim_summary(asym) == ("asymmetric_friction (x) fs_neg = 27.020 N, "
                                          "95 % [26.849, 27.191] N")
    delay = {"effect": "delay", "axis": "x", "params": {"delay": 0.00485},
             "uncertainty": {"delay": 0.00012}, "main": {"name": "delay", "value": 0.00485,
                                                         "sigma": 0.00012}}
    assert report.parameters(delay) == "delay = 4.85 ± 0.12 ms"
    assert report.counts(36496.2) == "36\u2009496" and report.counts(0.68712) == "0.687"
    assert report.counts(1.0) == "1.00" and report.counts(None) == "?"
    assert report.number(-0.2, 12.0) == "0" and report.number(-0.004, 0.3) == "0.00"
    assert report.number(-0.2, 0.1) == "-0.20"
