"""`--write-model`: the input file edited (comments, units, name, order kept), notes added."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from servohil.analysis.model_writer import NOTE, rounded, write_text
from servohil.plant import machine
from servohil.plant.effects import Cogging, LoadTorque

LOG = "logs/id/controller.mcap"
ASYM = {"effect": "asymmetric_friction", "axis": "x",
        "params": {"fc_neg": 25.12, "fs_neg": 27.23},
        "uncertainty": {"fc_neg": 0.3, "fs_neg": 0.4},
        "interval_95": {"fc_neg": [24.5, 25.7], "fs_neg": [26.4, 28.0]},
        "main": {"name": "fs_neg", "value": 27.23, "sigma": 0.4}}
LOAD = {"effect": "load_torque", "axis": "x", "params": {"torque": 0.002},
        "uncertainty": {"torque": 1e-5},
        "main": {"name": "torque", "value": 0.002, "sigma": 1e-5,
                 "interval_95": [0.00198, 0.00202]}}


def _found(base: machine.Machine) -> machine.Machine:
    ax = base.axis("x")
    new = replace(ax, friction=replace(ax.friction, fc_neg=25.123456789, fs_neg=27.2345678),
                  effects=(*ax.effects, LoadTorque({"torque": 0.00201234567}),
                           Cogging({"amplitude": [1e-3], "harmonic": [6.0], "phase": [0.3]})))
    return replace(base, axes={**base.axes, "x": new})


def _same(a: machine.Machine, b: machine.Machine) -> None:
    for name in a.axes:
        pa, ta = a.axis(name).kernel_params()
        pb, tb = b.axis(name).kernel_params()
        np.testing.assert_allclose(pa, pb, rtol=1e-5)
        np.testing.assert_allclose(ta, tb, rtol=1e-5, atol=1e-12)


def test_the_file_is_edited_not_regenerated():
    base = machine.load("model_sym")
    text = write_text(base, _found(base), [ASYM, LOAD], LOG)
    old_lines = base.text.splitlines()
    # every line of the input is still there, comments and all, except none changed
    assert [ln for ln in old_lines if ln not in text.splitlines()] == []
    assert 'name = "seed XY table (symmetric model)"' in text
    assert text.startswith(old_lines[0])  # the leading comment
    fs = next(ln for ln in text.splitlines() if ln.startswith("fs_neg"))
    assert fs.startswith("fs_neg = 27.2346 ")  # six significant digits
    assert f"[N]; {NOTE} asymmetric_friction (x) claimed from {LOG}, 95 % [26.4, 28]" in fs
    assert fs.index("#") == 25  # the column the file's comments use
    load = text[text.index("[[axes.x.effects]]"):]
    assert load.splitlines()[1] == f"# {NOTE} load_torque (x) claimed from {LOG}, " \
                                   "95 % [0.00198, 0.00202]"
    assert "torque = 0.00201235      # [N m]" in load
    assert "harmonic = [6.0]         # [cycles/rev]" in load
    # the effects of x come before [axes.y], one blank line apart
    assert text.index("[[axes.x.effects]]") < text.index("[axes.y]")
    assert "\n\n\n" not in text and text.endswith("\n") and not text.endswith("\n\n")
    _same(machine.parse(text, "written"), _found(base))


def test_a_second_round_replaces_its_own_note_and_says_what_it_replaces():
    base = machine.load("model_sym")
    first = machine.parse(write_text(base, _found(base), [ASYM, LOAD], LOG), "round1.toml")
    ax = first.axis("x")
    second = replace(first, axes={**first.axes, "x": replace(
        ax, friction=replace(ax.friction, fs_neg=28.0))})
    claim = {"effect": "asymmetric_friction", "axis": "x", "params": {"fs_neg": 28.0},
             "uncertainty": {"fs_neg": 0.2}}
    text = write_text(first, second, [claim], "round2.mcap")
    fs = next(ln for ln in text.splitlines() if ln.startswith("fs_neg"))
    assert fs.count(NOTE) == 1
    assert fs.endswith("claimed from round2.mcap, 95 % [27.61, 28.39], was 27.23")
    fc = next(ln for ln in text.splitlines() if ln.startswith("fc_neg"))
    assert LOG in fc  # untouched keys keep the older note
    _same(machine.parse(text, "round2.toml"), second)


def test_an_effect_of_a_kind_the_file_has_is_updated_in_place(tmp_path):
    text = machine.load("plant").text.replace(
        "[axes.y]", '[[axes.x.effects]]\ntype = "load_torque"\ntorque = 0.001   # [N m] '
        'cable drag\n\n[axes.y]', 1)
    base = machine.parse(text, "with_load.toml")
    ax = base.axis("x")
    new = replace(base, axes={**base.axes, "x": replace(
        ax, effects=(LoadTorque({"torque": 0.0025}),))})
    out = write_text(base, new, [LOAD], LOG)
    assert out.count("[[axes.x.effects]]") == 1
    line = next(ln for ln in out.splitlines() if ln.startswith("torque"))
    assert line.startswith("torque = 0.0025") and "cable drag; " in line
    assert line.endswith(", was 0.001")
    _same(machine.parse(out, "w"), new)


@pytest.mark.parametrize("v, want", [(26.731234567, 26.7312), (1.0, 1.0), (3, 3),
                                     ([1.23456789e-4, 2.0], [1.23457e-4, 2.0]), (0.0, 0.0)])
def test_rounded(v, want):
    assert rounded(v) == want


def test_a_value_the_log_did_not_determine_says_so():
    base = machine.load("model_sym")
    loose = {**ASYM, "not_determined": ["fc_neg"], "interval_95": {"fs_neg": [26.4, 28.0]}}
    lines = write_text(base, _found(base), [loose], LOG).splitlines()
    fc = next(ln for ln in lines if ln.startswith("fc_neg"))
    assert fc.endswith(f"{NOTE} asymmetric_friction (x) claimed from {LOG}, moved with "
                       "fs_neg, not determined by the log"), fc
    fs = next(ln for ln in lines if ln.startswith("fs_neg"))
    assert fs.endswith("95 % [26.4, 28]"), fs
