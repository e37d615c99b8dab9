"""Every servohil process runs its BLAS/OpenMP pools at one thread unless the user says."""

import json
import os
import subprocess
import sys

import pytest

from servohil import threadlimit


def test_environment_defaults_and_the_users_word():
    env = {"OMP_NUM_THREADS": "4"}
    threadlimit.limit_environment(env)
    assert env["OMP_NUM_THREADS"] == "4"  # the user's own setting stays
    assert all(env[name] == "1" for name in threadlimit.POOL_VARIABLES if name != "OMP_NUM_THREADS")
    env = {threadlimit.THREADS_ENV: "3"}
    threadlimit.limit_environment(env)
    assert all(env[name] == "3" for name in threadlimit.POOL_VARIABLES)
    for bad in ("0", "-2", "many"):
        assert threadlimit.threads({threadlimit.THREADS_ENV: bad}) == 1


def _run(env: dict) -> dict:
    r = subprocess.run([sys.executable, "-m", "servohil", "run", "--clock", "lockstep",
                        "--duration", "0.2", "--no-record", "--json"],
                       capture_output=True, text=True, timeout=300, env=env)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def _clean_env() -> dict:
    return {k: v for k, v in os.environ.items()
            if k not in threadlimit.POOL_VARIABLES and k != threadlimit.THREADS_ENV}


@pytest.mark.subprocess
@pytest.mark.parametrize("extra, expected", [({}, 1), ({"OPENBLAS_NUM_THREADS": "2"}, 2),
                                             ({threadlimit.THREADS_ENV: "2"}, 2)])
def test_the_limit_holds_in_the_emulator_and_the_controller_of_a_run(extra, expected):
    """With no pool variable set by the user, `servohil run`'s two processes report every
    loaded pool at one thread; a user's OPENBLAS_NUM_THREADS or SERVOHIL_THREADS wins."""
    s = _run({**_clean_env(), **extra})
    for pools in (s["threadpools"], s["emulator"]["threadpools"]):
        blas = [p for p in pools if p["api"] == "openblas"]
        assert blas, pools  # numpy's OpenBLAS is loaded in both
        assert {p["threads"] for p in blas} == {expected}, pools
