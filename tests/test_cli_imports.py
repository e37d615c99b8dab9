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
    (("run", "--help"), ("scipy", "numba", "rerun", "matplotlib")),
    (("simulate", "--help"), ("can", "rerun", "mcap", "matplotlib")),
    (("simulate", "--duration", "0.05", "--json"), ("can", "rerun", "mcap", "matplotlib")),
])
def test_a_subcommand_loads_only_what_it_needs(args, absent):
    loaded = _top_modules(*args)
    assert "servohil" in loaded
    assert not loaded & set(absent), sorted(loaded & set(absent))


def test_simulate_loads_no_scipy_beyond_what_numba_does():
    """numba loads scipy.linalg (for its BLAS); nothing of simulate's needs the rest."""
    assert not {m for m in _modules("simulate", "--duration", "0.05", "--json")
                if m.startswith(("scipy.spatial", "scipy.interpolate", "scipy.optimize",
                                 "scipy.sparse", "scipy.special", "scipy.stats"))}
