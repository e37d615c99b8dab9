"""Physics of one ball-screw axis: LuGre friction (eq. (2)-(5)), rigid dynamics, encoder."""

import itertools
import math

import numpy as np
import pytest

from servohil.plant import dynamics, friction, machine
from servohil.plant import params as P


@pytest.fixture(scope="module")
def pv(plant):
    return plant.axis("x").kernel_params()


def steady_force(v: float, p) -> float:
    """Friction after sliding at constant v for 50 bristle time constants (z relaxed)."""
    h = 50.0 / friction.bristle_rate_coefficient(v, p)
    z = 0.0
    for _ in range(100):
        z = friction.bristle_advance(z, v, h / 100, p)
    return friction.lugre_force(z, v, p)


@pytest.mark.parametrize("v", [1e-5, 3e-4, 1e-3, 5e-3, -1e-5, -3e-4, -1e-3, -5e-3])
def test_steady_sliding_force_is_g_plus_viscous(pv, v):
    p, _ = pv
    expected = math.copysign(friction.stribeck_g(v, p), v) + p[P.S2] * v
    assert steady_force(v, p) == pytest.approx(expected, rel=1e-9)


def test_asymmetric_levels(pv):
    p, _ = pv
    # far above vs: Coulomb level (plus the viscous part); just above 0: static level
    assert steady_force(0.05, p) - p[P.S2] * 0.05 == pytest.approx(11.0, rel=1e-6)
    assert steady_force(-0.05, p) + p[P.S2] * 0.05 == pytest.approx(-25.0, rel=1e-6)
    assert steady_force(1e-9, p) == pytest.approx(15.0, rel=1e-4)
    assert steady_force(-1e-9, p) == pytest.approx(-27.0, rel=1e-4)
    assert friction.stribeck_g(0.0, p) == pytest.approx((15.0 + 27.0) / 2)


def test_symmetric_model_levels(model_sym):
    p, _ = model_sym.axis("x").kernel_params()
    assert steady_force(-0.05, p) + p[P.S2] * 0.05 == pytest.approx(-11.0, rel=1e-6)
    assert steady_force(-1e-9, p) == pytest.approx(-15.0, rel=1e-4)


def test_friction_changes_sign_with_velocity(pv):
    p, _ = pv
    for v in (1e-6, 1e-4, 1e-2):
        assert steady_force(v, p) > 0 > steady_force(-v, p)


def test_presliding_is_a_spring_of_stiffness_sigma0(pv):
    """A tiny, slow displacement from rest: F ≈ σ0·x (bristles do not slide)."""
    p, _ = pv
    z, v, h = 0.0, 1e-7, 1e-4  # 0.1 µm/s
    x = 0.0
    for _ in range(100):  # 1 nm total
        z = friction.bristle_advance(z, v, h, p)
        x += v * h
    f = friction.lugre_force(z, v, p) - p[P.S1] * v - p[P.S2] * v  # damping parts ~1e-2 N
    # the bristles give way by a relative σ0·x/(2g) ≈ 0.09 % over 1 nm
    assert f / x == pytest.approx(p[P.S0], rel=3e-3)
    assert f / x < p[P.S0]


def test_axis_holds_below_breakaway_and_slides_above(pv):
    """Torque below R·Fs+ comes to rest on the bristles: σ0·z = T/R, θ of the spring's order."""
    p, cog = pv
    r = p[P.R]
    t_hold = 0.5 * r * 15.0
    x = dynamics.simulate_open_loop([0, 0, 0], np.full(500, t_hold), 1e-3, 10, p, cog)
    assert abs(x[-1, 1]) < 1e-6
    assert p[P.S0] * x[-1, 2] == pytest.approx(t_hold / r, rel=1e-3)
    spring = t_hold / (r * r * p[P.S0])
    assert spring <= x[-1, 0] < 2 * spring  # pre-sliding plus the model's small creep
    t_slide = 1.2 * r * 15.0
    x = dynamics.simulate_open_loop([0, 0, 0], np.full(500, t_slide), 1e-3, 10, p, cog)
    assert x[-1, 1] > 0.1
    # the negative direction needs more: 1.2·R·Fs+ does not break away against Fs- = 27 N
    x = dynamics.simulate_open_loop([0, 0, 0], np.full(500, -t_slide), 1e-3, 10, p, cog)
    assert abs(x[-1, 1]) < 1e-6


def _max_error(nsub, torques, ref, p, cog):
    x = dynamics.simulate_open_loop([0, 0, 0], torques, 1e-3, nsub, p, cog)
    return np.max(np.abs(x[:, 0] - ref[:, 0]))


@pytest.mark.parametrize("amplitude, offset", [(0.006, -0.002), (0.0062, 0.0)])
def test_integration_converges_second_order(pv, amplitude, offset):
    """Stick-slip with reversals: error vs a 2048-sub-step solution falls ~4x per halving."""
    p, cog = pv
    t = np.arange(2000) * 1e-3
    torques = amplitude * np.sin(2 * np.pi * t) + offset
    ref = dynamics.simulate_open_loop([0, 0, 0], torques, 1e-3, 2048, p, cog)
    errs = [_max_error(n, torques, ref, p, cog) for n in (10, 20, 40, 80)]
    ratios = [a / b for a, b in itertools.pairwise(errs)]
    assert all(3.3 < r < 5.0 for r in ratios), (errs, ratios)


def test_default_substeps_accurate_in_operating_range(pv):
    """At the default 10 sub-steps, slow stick-slip is within 0.05 counts of the reference."""
    p, cog = pv
    t = np.arange(2000) * 1e-3
    torques = 0.006 * np.sin(2 * np.pi * t) - 0.002
    ref = dynamics.simulate_open_loop([0, 0, 0], torques, 1e-3, 2048, p, cog)
    err_counts = _max_error(10, torques, ref, p, cog) * p[P.CPR] / (2 * np.pi)
    assert err_counts < 0.05


def test_stiff_bristle_state_stays_bounded_at_high_speed(pv):
    """At 10 rad/s σ0|v|/g ≈ 8e3 1/s; one sub-step per ms must still give |z| ≤ g/σ0."""
    p, cog = pv
    x = dynamics.simulate_open_loop([0, 10.0, 0], np.zeros(50), 1e-3, 1, p, cog)
    assert np.all(np.abs(x[:, 2]) <= 27.0 / p[P.S0] * (1 + 1e-9))


def test_encoder_is_floor_of_counts(pv):
    p, _ = pv
    q = 2 * math.pi / 250000
    assert dynamics.encoder_counts(0.0, p) == 0
    assert dynamics.encoder_counts(0.99 * q, p) == 0
    assert dynamics.encoder_counts(1.01 * q, p) == 1
    assert dynamics.encoder_counts(-0.01 * q, p) == -1
    assert dynamics.encoder_counts(3 * 2 * math.pi + 0.5 * q, p) == 750000  # multi-turn


def _axis_with(effects: str):
    text = machine.dumps(machine.load("plant")).split("[axes.y]")[0] + effects
    return machine.parse(text, "test").axis("x")


def test_load_torque_and_gain_and_cogging_enter_the_dynamics():
    base = _axis_with("")
    p0, c0 = base.kernel_params()
    a0, _ = dynamics.accel(0.3, 0.0, 0.0, 1e-3, p0, c0)
    load = _axis_with('[[axes.x.effects]]\ntype = "load_torque"\ntorque = 0.002\n')
    p1, c1 = load.kernel_params()
    assert dynamics.accel(0.3, 0.0, 0.0, 1e-3, p1, c1)[0] == pytest.approx(
        a0 + 0.002 / base.total_inertia)
    gain = _axis_with('[[axes.x.effects]]\ntype = "torque_gain"\ngain = 0.9\n')
    p2, c2 = gain.kernel_params()
    assert dynamics.accel(0.3, 0.0, 0.0, 1e-3, p2, c2)[0] == pytest.approx(
        0.9e-3 / base.total_inertia)
    cog = _axis_with('[[axes.x.effects]]\ntype = "cogging"\namplitude = [0.001, 0.0005]\n'
                     'harmonic = [4.0, 8.0]\nphase = [0.0, 1.0]\n')
    p3, c3 = cog.kernel_params()
    expected = 0.001 * math.sin(4 * 0.3) + 0.0005 * math.sin(8 * 0.3 + 1.0)
    assert dynamics.external_torque(0.3, p3, c3) == pytest.approx(expected)
