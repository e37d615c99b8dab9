"""The machine description: shipped defaults, round trip, and one-line errors for bad input."""

import pytest

from servohil.errors import ServohilError
from servohil.plant import machine


def test_shipped_descriptions(plant, model, model_sym):
    for m in (plant, model):
        for name in ("x", "y"):
            a = m.axis(name)
            assert a.friction.asymmetric
            assert (a.friction.fc_pos, a.friction.fs_pos) == (11.0, 15.0)
            assert (a.friction.fc_neg, a.friction.fs_neg) == (25.0, 27.0)
            assert a.encoder_counts == 250000
            assert a.total_inertia == pytest.approx(1.14e-5 + (0.002 / 6.283185307179586) ** 2
                                                    * 2.988)
    assert plant.axis("x").node_id == 1 and plant.axis("y").node_id == 2
    assert not model_sym.axis("x").friction.asymmetric


def test_round_trip_with_effects(plant):
    text = machine.dumps(plant) + ""
    text = text.replace("[axes.y]", '[[axes.x.effects]]\ntype = "cogging"\namplitude = [0.001]\n'
                        'harmonic = [4.0]\nphase = [0.5]\n\n[axes.y]', 1)
    first = machine.parse(text, "a.toml")
    second = machine.parse(machine.dumps(first), "b.toml")
    assert machine.dumps(first) == machine.dumps(second)
    assert second.axis("x").effects[0].values == {"amplitude": [0.001], "harmonic": [4.0],
                                                  "phase": [0.5]}


def _x_only(plant, replace: tuple[str, str] | None = None, append: str = "") -> str:
    text = machine.dumps(plant).split("[axes.y]")[0]
    if replace:
        assert replace[0] in text
        text = text.replace(replace[0], replace[1])
    return text + append


@pytest.mark.parametrize("edit, append, key, reason", [
    (("lead = 0.002", "lead = 0.002\nspeed = 3"), "", "axes.x.speed", "unknown key"),
    (("table_mass = 2.988\n", ""), "", "axes.x.table_mass", "missing"),
    (("table_mass = 2.988", "table_mass = -1.0"), "", "axes.x.table_mass", ">= 0"),
    (("inertia = 1.14e-05", 'inertia = "big"'), "", "axes.x.inertia", "expected a number"),
    (("encoder_counts = 250000", "encoder_counts = 2.5e5"), "", "axes.x.encoder_counts",
     "expected an integer"),
    (("fs_pos = 15.0", "fs_pos = 10.0"), "", "axes.x.friction.fs_pos", "must be >= fc_pos"),
    (("fs_neg = 27.0\n", ""), "", "axes.x.friction.fs_neg", "missing"),
    (("vs = 0.001", "vs = 0.0"), "", "axes.x.friction.vs", "> 0"),
    (("sigma1 = 95000.0", "sigma1 = -1.0"), "", "axes.x.friction.sigma1", ">= 0"),
    (("node_id = 1", "node_id = 300"), "", "axes.x.node_id", "1..127"),
    (None, '[[axes.x.effects]]\ntype = "warp_drive"\n', "axes.x.effects[0].type",
     "unknown effect"),
    (None, '[[axes.x.effects]]\ntype = "load_torque"\n', "axes.x.effects[0].torque", "missing"),
    (None, '[[axes.x.effects]]\ntype = "load_torque"\ntorque = "x"\n',
     "axes.x.effects[0].torque", "expected a number"),
    (None, '[[axes.x.effects]]\ntype = "torque_gain"\ngain = -0.5\n',
     "axes.x.effects[0].gain", "> 0"),
    (None, '[[axes.x.effects]]\ntype = "cogging"\namplitude = [1e-3, 2e-3]\nharmonic = [4.0]\n'
           'phase = [0.0, 0.0]\n', "axes.x.effects[0].harmonic", "entries"),
    (None, '[[axes.x.effects]]\ntype = "load_torque"\ntorque = 0.1\ncolour = 3\n',
     "axes.x.effects[0].colour", "unknown key"),
])
def test_bad_descriptions_name_file_key_and_reason(plant, edit, append, key, reason):
    text = _x_only(plant, edit, append)
    with pytest.raises(ServohilError) as exc:
        machine.parse(text, "bad.toml")
    msg = str(exc.value)
    assert msg.startswith(f"bad.toml: {key}: "), msg
    assert reason in msg
    assert "\n" not in msg


def test_bad_toml_syntax_and_structure():
    for text, key in (("[axes.x\nlead = 1", "TOML"), ("name = 3\n", "name"),
                      ("[axes.z]\nlead = 1\n", "axes.z"), ("title = 'x'\n", ".title"),
                      ("", "axes")):
        with pytest.raises(ServohilError) as exc:
            machine.parse(text, "f.toml")
        assert str(exc.value).startswith("f.toml: "), str(exc.value)
        assert key in str(exc.value)


def test_missing_file_and_directory(tmp_path):
    with pytest.raises(ServohilError, match="no such file"):
        machine.load(tmp_path / "nope.toml")
    with pytest.raises(ServohilError, match="is a directory"):
        machine.load(tmp_path)


def test_safety_limits_parse_round_trip_and_reject_nonsense(plant):
    base = _x_only(plant)
    ok = machine.parse(base + "\n[axes.x.safety]\nfollowing_error = 0.1\ntorque_limit = 0.5\n",
                       "s.toml")
    a = ok.axis("x")
    assert a.safety.following_error == 0.1 and a.torque_limit == 0.5
    assert machine.parse(machine.dumps(ok), "t.toml").axis("x").safety == a.safety
    assert plant.axis("x").torque_limit == plant.axis("x").max_torque  # default
    for extra, key, reason in (
        ("torque_limit = 5.0", "torque_limit", "<= max_torque"),
        ("following_error = 0.0", "following_error", "> 0"),
        ("position_min = 1.0\nposition_max = -1.0", "position_max", "> position_min"),
        ("speed = 3", "speed", "unknown key"),
    ):
        with pytest.raises(ServohilError) as exc:
            machine.parse(base + f"\n[axes.x.safety]\n{extra}\n", "bad.toml")
        assert str(exc.value).startswith(f"bad.toml: axes.x.safety.{key}: ")
        assert reason in str(exc.value)


def test_an_axis_eds_is_resolved_relative_to_the_toml_file(tmp_path):
    (tmp_path / "drives").mkdir()
    (tmp_path / "drives" / "x.eds").write_text("[1000]\n")
    text = machine.dumps(machine.load("plant")).replace(
        "[axes.x.friction]", 'eds = "drives/x.eds"\n\n[axes.x.friction]', 1)
    path = tmp_path / "plant.toml"
    path.write_text(text)
    loaded = machine.load(path)
    assert loaded.axes["x"].eds == (tmp_path / "drives" / "x.eds").resolve()
    assert loaded.axes["y"].eds is None
    again = machine.parse(machine.dumps(loaded))
    assert again.axes["x"].eds == loaded.axes["x"].eds  # dumps writes the absolute path


@pytest.mark.parametrize(("value", "reason"), [('"nope.eds"', "no such file"),
                                               ("3", "expected the path")])
def test_a_bad_axis_eds_is_one_line(tmp_path, value, reason):
    text = machine.dumps(machine.load("plant")).replace(
        "[axes.x.friction]", f"eds = {value}\n\n[axes.x.friction]", 1)
    path = tmp_path / "plant.toml"
    path.write_text(text)
    with pytest.raises(ServohilError, match=rf"axes\.x\.eds: {reason}"):
        machine.load(path)
