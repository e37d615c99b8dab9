"""The command line imports only what the chosen subcommand needs."""

import json
import subprocess
import sys

import pytest

pytestmark = pytest.mark.subprocess

HEAVY = ("numpy", "scipy", "numba", "can", "rerun", "mcap", "matplotlib")

_PROBE = """
import json, runpy, sys
sys.argv = ["servohil", *json.loads(sys.argv[1])]
try:
    runpy.run_module("servohil", run_name="__main__")
except SystemExit:
    pass
print(json.dumps(sorted(sys.modules)), file=sys.stderr)
"""


def _modules(*args: str) -> set[str]:
    r = subprocess.run([sys.executable, "-c", _PROBE, json.dumps(args)], capture_output=True,
                       text=True, timeout=300)
    return set(json.loads(r.stderr.strip().splitlines()[-1]))


def _top_modules(*args: str) -> set[str]:
    return {m.partition(".")[0] for m in _modules(*args)}


@pytest.mark.parametrize("args, absent", [
    (("--help",), HEAVY),
    (("run", "--help"), HEAVY),
    (("simulate", "--help"), ("can", "rerun", "mcap", "matplotlib")),
    (("simulate", "--duration", "0.05", "--json"), ("can", "rerun", "mcap", "matplotlib")),
])
def test_a_subcommand_loads_only_what_it_needs(args, absent):
    loaded = _top_modules(*args)
    assert "servohil" in loaded
    assert not loaded & set(absent), sorted(loaded & set(absent))


_SPAWN_PROBE = """
import json, runpy, subprocess, sys
sys.argv = ["servohil", "run", "--clock", "lockstep", "--duration", "1", "--no-record"]
class Spawned(BaseException): pass
def popen(*args, **kwargs):
    print(json.dumps(sorted(sys.modules)), file=sys.stderr)
    raise Spawned
subprocess.Popen = popen
try:
    runpy.run_module("servohil", run_name="__main__")
except Spawned:
    pass
"""


def test_run_starts_its_children_before_it_loads_anything_heavy():
    """The children's start (imports, numba, the design) is most of a run's start-up: the
    supervisor starts them first and checks the inputs while they load."""
    r = subprocess.run([sys.executable, "-c", _SPAWN_PROBE], capture_output=True, text=True,
                       timeout=300)
    loaded = {m.partition(".")[0] for m in json.loads(r.stderr.strip().splitlines()[-1])}
    assert "servohil" in loaded
    assert not loaded & set(HEAVY), sorted(loaded & set(HEAVY))


def test_simulate_loads_no_scipy_linalg_with_a_cached_design():
    """numba's BLAS probe finds ``scipy.linalg.cython_blas`` (`servohil.numba_start`) and
    the design comes from its cache: scipy.linalg and the rest of scipy stay unloaded."""
    args = ("simulate", "--duration", "0.05", "--json")
    _modules(*args)  # the design into the cache
    loaded = _modules(*args)
    assert "scipy.linalg.cython_blas" in loaded
    assert not {m for m in loaded
                if m.startswith(("scipy.linalg.", "scipy.spatial", "scipy.interpolate",
                                 "scipy.optimize", "scipy.sparse", "scipy.special",
                                 "scipy.stats")) and m != "scipy.linalg.cython_blas"}
    assert "scipy.linalg" not in loaded


def test_numba_finds_its_blas_and_scipy_linalg_is_the_same_module_after():
    """The preloaded extension passes numba's probe; a later ``import scipy.linalg`` (a
    fresh design) works and shares it."""
    code = ("import sys; import servohil.numba_start as s; import numba.np.arraymath as a; "
            "assert a._HAVE_BLAS; m = sys.modules['scipy.linalg.cython_blas']; "
            "from scipy.linalg import cython_blas; assert cython_blas is m; "
            "from scipy.linalg import solve_discrete_are, expm; import numpy as np; "
            "print(float(expm(np.eye(2))[0, 0]))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    assert abs(float(r.stdout) - 2.718281828459045) < 1e-12
