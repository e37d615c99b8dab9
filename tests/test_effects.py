"""The effect catalogue: each effect's physics in the plant kernel, and its TOML form."""

from __future__ import annotations

import math

import numpy as np
import pytest

from servohil.errors import ServohilError
from servohil.plant import dynamics, machine
from servohil.plant import params as P
from servohil.plant.effects import CATALOGUE, EFFECTS

BASE = machine.dumps(machine.load("plant")).split("[axes.y]")[0]
FRICTIONLESS = BASE.replace("sigma0 = 27330000.0", "sigma0 = 0.0").replace(
    "sigma1 = 95000.0", "sigma1 = 0.0").replace("sigma2 = 1083.0", "sigma2 = 0.0").replace(
    "fc_pos = 11.0", "fc_pos = 0.0").replace("fs_pos = 15.0", "fs_pos = 0.0").replace(
    "fc_neg = 25.0", "fc_neg = 0.0").replace("fs_neg = 27.0", "fs_neg = 0.0")


def axis_with(effects: str, base: str = BASE):
    return machine.parse(base + effects, "test.toml").axis("x")


def run(axis, torques, nsub=10, dt=1e-3):
    p, tab = axis.kernel_params()
    state = dynamics.initial_state()
    out = []
    for u in torques:
        dynamics.advance(state, float(u), dt, nsub, p, tab)
        out.append(state.copy())
    return np.array(out), p, tab


def test_catalogue_has_twelve_effects_with_documented_parameters():
    assert set(CATALOGUE) == {"asymmetric_friction", "stribeck", "viscous", "cogging",
                              "position_friction", "load_torque", "inertia", "torque_gain",
                              "delay", "encoder_cyclic_error", "backlash", "compliance"}
    for cls in CATALOGUE.values():
        assert cls.doc and cls.__module__.startswith("servohil.plant.effects.")
        assert all(p.unit and p.doc for p in cls.params)


def test_friction_law_entries_live_in_the_friction_table():
    with pytest.raises(ServohilError, match=r"viscous is part of the LuGre law: set sigma2"):
        axis_with('[[axes.x.effects]]\ntype = "viscous"\nsigma2 = 5.0\n')
    f = machine.load("model_sym").axis("x").friction
    g = CATALOGUE["asymmetric_friction"]({"fc_neg": 25.0, "fs_neg": 27.0}).apply(f)
    assert g.asymmetric and (g.fc_neg, g.fs_neg) == (25.0, 27.0)
    assert CATALOGUE["viscous"]({"sigma2": 10.0}).apply(f).sigma2 == 10.0
    assert "viscous" not in EFFECTS


def test_inertia_adds_table_mass():
    a = axis_with('[[axes.x.effects]]\ntype = "inertia"\nadded_mass = 5.0\n')
    p, _ = a.kernel_params()
    assert p[P.JT] == pytest.approx(1.14e-5 + (0.002 / (2 * math.pi)) ** 2 * (2.988 + 5.0))
    with pytest.raises(ServohilError, match="table mass negative"):
        axis_with('[[axes.x.effects]]\ntype = "inertia"\nadded_mass = -3.0\n')


def test_delay_shifts_the_torque_by_whole_periods_exactly():
    torques = [0.0] * 5 + [0.006] * 200
    plain, _, _ = run(axis_with(""), torques)
    late, _, _ = run(axis_with('[[axes.x.effects]]\ntype = "delay"\ndelay = 0.003\n'), torques)
    assert np.array_equal(late[3:, :3], plain[:-3, :3])
    assert plain[-1, dynamics.OM] > 0.1  # it slid


def test_position_friction_scales_the_breakaway_level():
    a = axis_with('[[axes.x.effects]]\ntype = "position_friction"\nposition = [0.0, 0.001]\n'
                  'scale = [1.0, 2.0]\n')
    p, tab = a.kernel_params()
    r = p[P.R]
    assert dynamics.friction_scale(0.0, p, tab) == pytest.approx(1.0)
    assert dynamics.friction_scale(0.0005 / r, p, tab) == pytest.approx(1.5)
    assert dynamics.friction_scale(0.01 / r, p, tab) == pytest.approx(2.0)  # held
    assert dynamics.friction_scale(-0.01 / r, p, tab) == pytest.approx(1.0)
    # 1.3 R Fs+ breaks away where s = 1, holds where s = 2
    torque = 1.3 * r * 15.0
    for theta0, moves in ((-1.0, True), (0.01 / r, False)):
        state = dynamics.initial_state(theta0)
        for _ in range(300):
            dynamics.advance(state, torque, 1e-3, 10, p, tab)
        assert (state[dynamics.OM] > 0.1) == moves


def test_encoder_cyclic_error_changes_the_reading_not_the_motion():
    a = axis_with('[[axes.x.effects]]\ntype = "encoder_cyclic_error"\namplitude = [1e-4]\n'
                  'harmonic = [1.0]\nphase = [0.3]\n')
    p, tab = a.kernel_params()
    state = dynamics.initial_state(0.7)
    reading = dynamics.read_encoder(state, p, tab)
    assert reading == math.floor((0.7 + 1e-4 * math.sin(0.7 + 0.3)) * 250000 / (2 * math.pi))
    assert reading != dynamics.encoder_counts(0.7, p)
    plain, _, _ = run(axis_with(""), [0.006] * 50)
    with_err, _, _ = run(a, [0.006] * 50)
    assert np.array_equal(plain[:, :3], with_err[:, :3])


def test_compliance_resonates_at_sqrt_k_over_reduced_inertia():
    k, share = 200.0, 0.3
    a = axis_with(f'[[axes.x.effects]]\ntype = "compliance"\nstiffness = {k}\ndamping = 0.0\n'
                  f'load_share = {share}\n', FRICTIONLESS)
    p, tab = a.kernel_params()
    jt = p[P.JT]
    j_red = share * (1 - share) * jt
    state = dynamics.initial_state()
    dt = 1e-5
    twist = []
    dynamics.advance(state, 0.05, dt, 1, p, tab)  # a 10 µs kick on the motor
    for _ in range(4000):
        dynamics.advance(state, 0.0, dt, 1, p, tab)
        twist.append(state[dynamics.TH] - state[dynamics.TH_L])
    twist = np.array(twist)
    crossings = np.flatnonzero(np.diff(np.sign(twist)) != 0)
    period = 2 * np.mean(np.diff(crossings)) * dt
    assert 2 * math.pi / period == pytest.approx(math.sqrt(k / j_red), rel=0.01)
    # momentum is shared: both sides move on together after the kick
    assert state[dynamics.OM] == pytest.approx(0.05 * dt / jt, rel=0.05, abs=0.3)


def test_compliance_static_twist_under_load_is_torque_over_stiffness():
    k = 100.0
    a = axis_with(f'[[axes.x.effects]]\ntype = "compliance"\nstiffness = {k}\ndamping = 0.05\n'
                  'load_share = 0.2\n')  # real friction holds the table
    states, _, _ = run(a, [0.003] * 500)  # below breakaway (R Fs+ = 4.8 mN m)
    twist = states[-1, dynamics.TH] - states[-1, dynamics.TH_L]
    assert twist == pytest.approx(0.003 / k, rel=0.02)


def test_backlash_lets_the_motor_turn_through_the_dead_band():
    """Below breakaway the table only deflects its bristles; the motor travels half the play
    further before the contact closes."""
    width = 2e-3
    a = axis_with(f'[[axes.x.effects]]\ntype = "backlash"\nwidth = {width}\n')
    states, _, _ = run(a, [0.002] * 300)
    plain, _, _ = run(axis_with(""), [0.002] * 300)
    motor, table = states[-1, dynamics.TH], states[-1, dynamics.TH_L]
    rigid = plain[-1, dynamics.TH]
    assert rigid < table < 2 * rigid  # pre-sliding only (the closing contact adds creep)
    assert motor - table == pytest.approx(width / 2 + 0.002 / 50.0, rel=0.05)  # play + contact
    assert abs(states[-1, dynamics.OM_L]) < 1e-6  # at rest again after the impact


def test_effects_reach_the_closed_loop(plant, model):
    """A hidden load torque in the plant (not in the model) makes tracking worse."""
    from servohil import simulation
    from servohil.controller import references
    from servohil.controller.law import Settings

    text = machine.dumps(plant).replace("[axes.y]", '[[axes.x.effects]]\ntype = "load_torque"\n'
                                        'torque = 0.002\n\n[axes.y]', 1)
    hidden = machine.parse(text, "hidden.toml")
    s = Settings(quantize="none")
    base = simulation.simulate(plant, model, references.get("paper2"), {"x": s, "y": s}, 5.0)
    worse = simulation.simulate(hidden, model, references.get("paper2"), {"x": s, "y": s}, 5.0)
    b, w = base.summary()["axes"], worse.summary()["axes"]
    assert w["x"]["rms_error_counts"] > 3 * b["x"]["rms_error_counts"]
    assert w["y"]["rms_error_counts"] == b["y"]["rms_error_counts"]
