"""The control law: LQ (eq. (6)-(8)), PTC (eq. (9)-(10)), LuGre DOB (eq. (11)-(16)), quantiser."""

import math

import numpy as np
import pytest
from scipy.linalg import solve_discrete_are

from servohil.controller import dob, references
from servohil.controller.law import AxisLaw, Settings, _quantize, default_dob
from servohil.controller.lq import NominalModel, lq_gain
from servohil.plant import friction
from servohil.simulation import run_axis


def test_lq_gain_is_stabilising_and_soft(model):
    amd, bmd = NominalModel.of(model.axis("x")).discrete(1e-3)
    f = lq_gain(amd, bmd)
    assert np.max(np.abs(np.linalg.eigvals(amd + bmd @ f))) < 1.0
    assert 0.01 < -f[0, 0] < 0.1  # "a few hundredths of N m/rad" (docs/design.md, control)


def _nominal_tracking(model, delay: int, perturb: float = 0.0):
    """The law against the exact discrete nominal plant (no friction), continuous measurement."""
    axis = model.axis("x")
    law = AxisLaw(axis, Settings(dob="none", delay=delay, quantize="none"))
    n = 6000
    tf = AxisLaw.frame_times(n, delay)
    pos, vel = references.get("paper1").at(tf)
    law.plan(pos[:, 0], vel[:, 0])
    x = np.array([pos[0, 0] + perturb, vel[0, 0]])
    law.reset(x[0])
    law.xhat[1] = x[1]
    # as if running already: the commands in flight are the feedforward's
    pending = [float(u) for u in law.u0[:delay]]
    law.pend[:delay] = pending
    states = np.empty((n, 2))
    for k in range(n):
        states[k] = x
        c = law.step(float(x[0]), k)
        pending.append(c)
        u = pending.pop(0)
        x = law.amd @ x + law.bmd * u
    return states, law, pos, vel


@pytest.mark.parametrize("delay", [0, 1])
def test_perfect_tracking_on_the_nominal_plant(model, delay):
    """PTC: the plant state equals [r, ṙ] at every frame instant (Tf = 2 Ts)."""
    states, law, pos, vel = _nominal_tracking(model, delay)
    frames = states[::2]
    want = np.column_stack([pos[: frames.shape[0], 0], vel[: frames.shape[0], 0]])
    assert np.max(np.abs(frames - want)) < 1e-12
    # between frame instants the state is the nominal model's x0
    assert np.max(np.abs(states - law.x0[: states.shape[0]])) < 1e-12


def test_feedback_removes_an_initial_error(model):
    states, law, _, _ = _nominal_tracking(model, 1, perturb=1e-3)
    err = np.abs(states[:, 0] - law.x0[: states.shape[0], 0])
    assert err[0] == pytest.approx(1e-3)
    assert err[-1] < 0.05 * err[0]


@pytest.mark.parametrize("disc", ["seed", "exact"])
@pytest.mark.parametrize("mode", ["sym", "asym"])
def test_polynomial_gain_matches_riccati_gain(model, mode, disc):
    """Stated tolerance: over ±2 rad/s, per velocity sign, the 4th-degree fit of each gain is
    within 12 % (K1), 3 % (K2), 4 % (K3) of that gain's peak, and the observer stays stable."""
    d = dob.design(model.axis("x"), mode, 1e-3, discretisation=disc)
    fit = d.poly_gain(d.grid)
    rel = np.max(np.abs(fit - d.table), axis=0) / np.max(np.abs(d.table), axis=0)
    assert np.all(rel <= [0.12, 0.03, 0.04]), rel
    c = np.array([[1.0, 0.0, 0.0]])
    for i, w in enumerate(d.grid[::8]):
        a = d.a_ld(w)
        assert np.max(np.abs(np.linalg.eigvals(a - np.outer(fit[8 * i], c)))) < 1.0


def test_riccati_gain_solves_eq16(model):
    d = dob.design(model.axis("x"), "asym", 1e-3)
    a = d.a_ld(0.7)
    c = np.array([[1.0, 0.0, 0.0]])
    p = solve_discrete_are(a.T, c.T, np.eye(3), np.array([[1e9]]))
    resid = a @ p @ a.T + np.eye(3) - p - a @ p @ c.T @ np.linalg.inv(
        1e9 + c @ p @ c.T) @ c @ p @ a.T
    assert np.max(np.abs(resid)) < 1e-6 * np.max(np.abs(p))
    k = a @ p @ c.T / (1e9 + p[0, 0])
    assert np.allclose(d.exact_gain(0.7), k.ravel())
    assert np.allclose(d.table[np.argmin(np.abs(d.grid - 0.7))], dob.riccati_gain(d.a_ld(0.7)))


def test_dob_modes(model, model_sym):
    assert default_dob(model.axis("x")) == "asym"
    assert default_dob(model_sym.axis("x")) == "sym"
    with pytest.raises(ValueError, match="fc_neg"):
        dob.design(model_sym.axis("x"), "asym", 1e-3)
    sym = dob.design(model.axis("x"), "sym", 1e-3)
    # the symmetric design uses the positive levels for both signs: gains mirror
    assert np.allclose(sym.table, sym.table[::-1])
    asym = dob.design(model.axis("x"), "asym", 1e-3)
    assert not np.allclose(asym.table, asym.table[::-1])


def test_friction_estimate_tracks_true_friction(plant, model):
    """Exact model, delay 0, continuous torque: F̂ follows the plant's friction to < 0.5 N RMS
    while it swings between +15 and −27 N."""
    s = Settings(dob="asym", delay=0, quantize="none")
    r = run_axis(plant.axis("x"), model.axis("x"), s, np.arange(30000) * 1e-3,
                 references.get("paper1").at, 0)
    p, _ = plant.axis("x").kernel_params()
    f_true = np.array([friction.lugre_force(z, w * p[0], p)
                       for z, w in zip(r.data["z"], r.data["omega"], strict=True)])
    assert f_true.min() < -25 and f_true.max() > 14
    assert np.sqrt(np.mean((r.data["fhat"] - f_true) ** 2)) < 0.5


def test_shaped_quantiser_keeps_the_mean_and_round_does_not():
    q, tmax = 0.64e-3, 1.9
    c = 0.3 * q + 2e-3  # a command between two levels
    err = np.zeros(1)
    shaped = [_quantize(c, q, True, err, tmax) for _ in range(1000)]
    plain = [_quantize(c, q, False, err, tmax) for _ in range(1000)]
    for v in shaped + plain:
        assert abs(v / q - round(v / q)) < 1e-9  # on the bus's grid
    assert abs(np.sum(shaped) - 1000 * c) <= q  # error feedback: the sum is exact to one step
    assert abs(np.mean(plain) - c) == pytest.approx(abs(round(c / q) * q - c))
    assert _quantize(5.0, q, True, np.zeros(1), tmax) <= tmax


def test_settings_are_checked():
    with pytest.raises(ValueError):
        Settings(dob="maybe")
    with pytest.raises(ValueError):
        Settings(quantize="coarse")
    with pytest.raises(ValueError):
        Settings(delay=-1)


def test_delay_means_the_command_is_for_a_later_cycle(model):
    """With delay 1 the law plans for k+1: the first command already holds u0(1)."""
    axis = model.axis("x")
    law = AxisLaw(axis, Settings(dob="none", delay=1, quantize="none"))
    tf = AxisLaw.frame_times(10, 1)
    pos, vel = references.get("paper1").at(tf)
    law.plan(pos[:, 0], vel[:, 0])
    law.reset(0.0)
    law.xhat[1] = vel[0, 0]
    x1 = law.amd @ np.array([0.0, vel[0, 0]])  # the state at k=1 under zero torque in [0, 1)
    c = law.step(0.0, 0)
    expected = law.u0[1] + law.flq @ (x1 - law.x0[1])
    assert c == pytest.approx(expected, rel=1e-12)
    assert math.isfinite(c)


def test_references():
    t = np.array([0.0, 7.5, 15.0])
    pos, vel = references.get("paper1").at(t)
    assert pos[:, 0] == pytest.approx([0.0, math.pi / 10, 0.0], abs=1e-15)
    assert vel[0, 0] == pytest.approx(math.pi / 10 * math.pi / 15)
    pos, _ = references.get("paper2").at(t)
    assert pos[1, 1] == pytest.approx(math.pi / 100)
    pos, vel = references.get("circle").at(np.linspace(0, 30, 301))
    radius = np.hypot(pos[:, 0], pos[:, 1] - math.pi / 10)
    assert radius == pytest.approx(np.full(301, math.pi / 10))
    assert pos[0] == pytest.approx([0.0, 0.0])
