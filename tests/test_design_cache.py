"""The controller design: the doubling Riccati solution against scipy's, and its disk cache."""

import multiprocessing
from dataclasses import fields, replace

import numpy as np
import pytest
from scipy.linalg import solve_discrete_are

from servohil.controller import design_cache, dob, law, riccati
from servohil.controller.law import Settings


@pytest.fixture
def cache_dir(tmp_path, monkeypatch):
    monkeypatch.setenv(design_cache.CACHE_ENV, str(tmp_path))
    return tmp_path


def _assert_same_bits(a: law.AxisDesign, b: law.AxisDesign) -> None:
    for name in ("amd", "bmd", "flq"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), name
    for f in fields(dob.DobDesign):
        x, y = getattr(a.dob, f.name), getattr(b.dob, f.name)
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and x.shape == y.shape, f.name
            assert x.tobytes() == y.tobytes(), f.name
            assert x.flags.c_contiguous and y.flags.c_contiguous, f.name
        else:
            assert type(x) is type(y) and x == y, f.name


def _forbid_design(monkeypatch):
    """From now on a design must come from the cache's file (not even the process's memory)."""
    def fail(*_args):
        raise AssertionError("designed afresh: the cache missed")
    monkeypatch.setattr(law, "_design_arrays", fail)
    design_cache._recent.clear()


@pytest.mark.parametrize("disc", ["seed", "exact"])
@pytest.mark.parametrize("mode", ["sym", "asym"])
def test_doubling_gain_equals_scipy_within_tolerance(model, mode, disc):
    """Stated tolerance: every gain within 1e-7 of its peak over the grid of the QZ solution."""
    d = dob.design(model.axis("x"), mode, 1e-3, discretisation=disc)
    c = np.array([[1.0], [0.0], [0.0]])
    for i in range(0, d.grid.size, 40):
        a = d.a_ld(d.grid[i])
        p = solve_discrete_are(a.T, c, np.eye(3), np.array([[dob.R_LD]]))
        k = (a @ p @ c).ravel() / (dob.R_LD + p[0, 0])
        assert np.all(np.abs(d.table[i] - k) <= 1e-7 * np.max(np.abs(d.table), axis=0)), i


def test_doubling_solves_the_riccati_equation():
    """Residual of X = AᵀXA − AᵀXB(R + BᵀXB)⁻¹BᵀXA + Q for a stack, LQ and filter forms."""
    rng = np.random.default_rng(1)
    a = rng.normal(size=(20, 3, 3))
    b = rng.normal(size=(3, 1))
    q, r = np.eye(3), np.array([[2.0]])
    x = riccati.solve_dare(a, b, q, r)
    for ai, xi in zip(a, x, strict=True):
        s = r + b.T @ xi @ b
        res = ai.T @ xi @ ai - ai.T @ xi @ b @ np.linalg.solve(s, b.T @ xi @ ai) + q - xi
        assert np.max(np.abs(res)) <= 1e-10 * np.max(np.abs(xi))
        assert np.allclose(xi, solve_discrete_are(ai, b, q, r), rtol=1e-9, atol=0)


def test_doubling_that_cannot_converge_raises():
    """A marginal mode that the input cannot reach: no stabilising solution."""
    a = np.array([[[2.0, 0.0], [0.0, 1.0]]])
    with pytest.raises(riccati.RiccatiError):
        riccati.solve_dare(a, np.array([[1.0], [0.0]]), np.eye(2), np.eye(1))


def test_cached_design_equals_a_fresh_one_bit_for_bit(model, cache_dir, monkeypatch):
    axis, s = model.axis("x"), Settings()
    fresh = law.design(axis, s)
    assert len(list(cache_dir.glob("axis-design-*.npz"))) == 1
    _forbid_design(monkeypatch)
    _assert_same_bits(fresh, law.design(axis, s))
    monkeypatch.undo()
    monkeypatch.setattr(design_cache, "_enabled", True)  # restored after the test
    design_cache.disable()
    (cache_dir / "elsewhere").mkdir()
    monkeypatch.setenv(design_cache.CACHE_ENV, str(cache_dir / "elsewhere"))
    _assert_same_bits(fresh, law.design(axis, s))  # --no-cache designs afresh, writes nothing
    assert not list((cache_dir / "elsewhere").iterdir())


def test_a_changed_parameter_or_setting_misses_the_cache(model, cache_dir):
    axis = model.axis("x")
    law.design(axis, Settings())
    changed = replace(axis, friction=replace(axis.friction, fc_neg=axis.friction.fc_neg * 1.2))
    for a, s in ((changed, Settings()), (axis, Settings(exact_gain=True)),
                 (axis, Settings(discretisation="seed")), (axis, Settings(dob="sym")),
                 (replace(axis, inertia=axis.inertia * 1.01), Settings()),
                 (axis, Settings(ts=2e-3))):
        before = set(cache_dir.glob("*.npz"))
        law.design(a, s)
        assert len(set(cache_dir.glob("*.npz")) - before) == 1, (a, s)
    # settings the design does not read share the entry
    before = set(cache_dir.glob("*.npz"))
    law.design(axis, Settings(delay=0, quantize="none"))
    assert set(cache_dir.glob("*.npz")) == before


def test_a_corrupt_entry_is_ignored_and_rewritten(model, cache_dir, monkeypatch):
    axis, s = model.axis("x"), Settings()
    fresh = law.design(axis, s)
    (entry,) = cache_dir.glob("*.npz")
    for garbage in (b"", b"PK\x03\x04 not a zip", entry.read_bytes()[:2000]):
        entry.write_bytes(garbage)
        _assert_same_bits(fresh, law.design(axis, s))
        _forbid_design(monkeypatch)
        _assert_same_bits(fresh, law.design(axis, s))  # rewritten whole
        monkeypatch.undo()
        monkeypatch.setenv(design_cache.CACHE_ENV, str(cache_dir))
    assert not list(cache_dir.glob(".*tmp"))


def test_an_unwritable_cache_only_costs_the_design(model, tmp_path, monkeypatch):
    blocker = tmp_path / "file"
    blocker.write_text("")
    monkeypatch.setenv(design_cache.CACHE_ENV, str(blocker / "cache"))
    law.design(model.axis("x"), Settings(dob="sym"))


def _design_in_child(cache: str) -> bytes:
    import os

    os.environ[design_cache.CACHE_ENV] = cache
    from servohil.plant import machine

    d = law.design(machine.load("model").axis("x"), Settings())
    return d.dob.table.tobytes() + d.dob.poly.tobytes()


@pytest.mark.subprocess
def test_concurrent_runs_share_one_entry(cache_dir):
    """Processes designing the same axis at once all get the same bits and leave one entry."""
    ctx = multiprocessing.get_context("spawn")
    with ctx.Pool(3) as pool:
        results = pool.map(_design_in_child, [str(cache_dir)] * 6)
    assert len(set(results)) == 1
    assert len(list(cache_dir.glob("*.npz"))) == 1
    assert not list(cache_dir.glob(".*"))
