"""`servohil excite`: an identification reference within the model file's safety limits."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from servohil.analysis import excite
from servohil.commands.cli import main
from servohil.controller import references
from servohil.controller.dob import GAIN_RANGE
from servohil.plant import machine

TIGHT = """
[axes.x.safety]
position_min = -0.5
position_max = 2.0
torque_limit = 0.1
"""


def _tight(tmp_path):
    text = machine.load("model_sym").text
    path = tmp_path / "tight.toml"
    path.write_text(text.replace("[axes.y]", TIGHT + "\n[axes.y]", 1))
    return machine.load(path)


@pytest.mark.parametrize("which", ["shipped", "tight"])
def test_the_design_keeps_every_limit_and_asks_for_each_effect(tmp_path, which):
    model = machine.load("model_sym") if which == "shipped" else _tight(tmp_path)
    d = excite.design(model, 30)
    for i, name in enumerate(d.names):
        ax, lim, x = model.axis(name), d.limits[name], d.pos[:, i]
        assert x[0] == 0 and abs(x[-1]) < 1e-9  # from rest at 0, back to it
        eps = 1e-9  # rad: the moves' sums round
        assert ax.safety.position_min < lim.low <= x.min() + eps
        assert x.max() - eps <= lim.high < ax.safety.position_max
        v = np.gradient(x, d.t)
        assert np.abs(v).max() <= lim.velocity * 1.001 and lim.velocity <= GAIN_RANGE
        ff = excite.feedforward(ax, d.t, x)
        assert np.abs(ff).max() <= excite.TORQUE_SHARE * ax.torque_limit
        kinds = [s["segment"] for s in d.segments[name]]
        assert kinds.count("sweep") == len(excite.SPEED_STEPS)
        assert kinds.count("shake") == len(excite.SHAKE_HZ) and kinds.count("shake_on_move") == 2
        speeds = sorted(s["speed_rad_s"] for s in d.segments[name] if s["segment"] == "sweep")
        assert speeds[-1] / speeds[0] >= 99
        assert (v > 0.5 * lim.velocity).any() and (v < -0.5 * lim.velocity).any()
        slow = x[d.t < d.segments[name][0]["end_s"]]
        assert slow.max() > 0 > slow.min()  # the slowest speed too goes both ways
    assert d.to_json()["axes"][d.names[0]]["revolutions"] > 1


def test_the_csv_is_a_reference(tmp_path):
    model = machine.load("model_sym")
    d = excite.design(model, 20)
    path = tmp_path / "ref.csv"
    excite.write_csv(str(path), d)
    ref = references.get(str(path))
    pos, _vel = ref.at(d.t[::50])
    np.testing.assert_allclose(pos, d.pos[::50], atol=1e-9)


@pytest.mark.slow
def test_the_design_is_better_conditioned_than_the_seeds_reference(tmp_path, capsys):
    out = tmp_path / "ref.csv"
    assert main(["excite", "--model", "model_sym", "--duration", "20", "--out", str(out),
                 "--json"]) == 0
    j = json.loads(capsys.readouterr().out)
    assert j["reference"] == str(out) and out.is_file()
    model = machine.load("model_sym")
    seed = excite.information(model, references.get("paper1"), 20)
    for name in ("x", "y"):
        mine = j["information"][name]["condition"]
        assert math.isfinite(mine)
        assert mine < seed[name]["condition"] / 100, (mine, seed[name]["condition"])
    assert main(["excite", "--model", "model_sym", "--duration", "12", "--out", str(out),
                 "--no-information"]) == 0
    text = capsys.readouterr().out
    assert "x: travel" in text and "mN·m" in text and "information" not in text


@pytest.mark.parametrize("args, needle", [
    (("--duration", "5"), "needs at least 10 s"),
    (("--model", "{tight_torque}"), "leaves no torque beyond the friction"),
    (("--model", "{off_zero}"), "does not hold 0"),
    (("--out", "/nonexistent/dir/ref.csv"), "cannot write the reference"),
])
def test_bad_input_is_one_line(tmp_path, capsys, args, needle):
    text = machine.load("model_sym").text
    (tmp_path / "t.toml").write_text(text.replace(
        "[axes.y]", "[axes.x.safety]\ntorque_limit = 0.004\n\n[axes.y]", 1))
    (tmp_path / "z.toml").write_text(text.replace(
        "[axes.y]", "[axes.x.safety]\nposition_min = 0.5\nposition_max = 2.0\n\n[axes.y]", 1))
    argv = {"--model": "model_sym", "--duration": "20", "--out": str(tmp_path / "r.csv")}
    for k, v in zip(args[::2], args[1::2], strict=True):
        argv[k] = v.replace("{tight_torque}", str(tmp_path / "t.toml")).replace(
            "{off_zero}", str(tmp_path / "z.toml"))
    assert main(["excite", *[x for kv in argv.items() for x in kv], "--no-information"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err, err
