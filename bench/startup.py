"""Whole-process wall time of the everyday commands, against importing numpy and scipy.linalg.

Run: ``.venv/bin/python bench/startup.py [--repeat N] [--no-long] [--markdown]``.  Each
command runs as a fresh process (``python -m servohil``) with the
design cache in a temporary directory: *cold* runs start with it empty, *warm* ones after
a run filled it.  Each figure is the median of ``--repeat`` runs and also a ratio to
``python -c "import numpy, scipy.linalg"`` timed in the same run, so that loads and
machines compare.  The numba kernels' first-run compile is ``simulate --duration 1`` with
``NUMBA_CACHE_DIR`` an empty directory, minus the same run with numba's cache filled.
Targets (warm): ``--help`` ≤ 0.3 s, ``simulate --duration 1`` ≤ 0.8 s, ``simulate
--duration 300`` ≤ 2 s, ``run --clock lockstep --duration 20`` (recording) ≤ 6 s.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

import benchdoc

CACHE_ENV = "SERVOHIL_CACHE_DIR"  # servohil.controller.design_cache.CACHE_ENV, not imported
BASELINE = "python -c 'import numpy, scipy.linalg'"


def _servohil() -> list[str]:
    return [sys.executable, "-m", "servohil"]  # as bench/runs.py starts it


def _time(argv: list[str], env: dict[str, str]) -> float:
    t0 = time.perf_counter()
    r = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=900)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(argv)} failed ({r.returncode}): {r.stderr.strip()[-500:]}")
    return wall


def _median(argv, env, repeat: int, before=None) -> float:
    walls = []
    for _ in range(repeat):
        if before:
            before()
        walls.append(_time(argv, env))
    return statistics.median(walls)


def _emptied(path: str):
    def empty() -> None:
        shutil.rmtree(path, ignore_errors=True)
        os.makedirs(path)
    return empty


def measure(repeat: int, long_runs: bool) -> dict:
    exe = _servohil()
    rows: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as tmp:
        cache, numba_cache = os.path.join(tmp, "cache"), os.path.join(tmp, "numba")
        logs = os.path.join(tmp, "logs")
        env = {**os.environ, CACHE_ENV: cache}
        rows[BASELINE] = _median([sys.executable, "-c", "import numpy, scipy.linalg"], env,
                                 repeat)
        rows["servohil --help"] = _median([*exe, "--help"], env, repeat)
        sim1 = [*exe, "simulate", "--duration", "1"]
        _time(sim1, env)  # numba's own cache filled (it lives beside the sources)
        rows["simulate --duration 1, cold (empty design cache)"] = _median(
            sim1, env, repeat, before=_emptied(cache))
        rows["simulate --duration 1, warm"] = _median(sim1, env, repeat)
        rows["simulate --duration 1, numba cache empty"] = _median(
            sim1, {**env, "NUMBA_CACHE_DIR": numba_cache}, 1, before=_emptied(numba_cache))
        rows["simulate --duration 300, warm"] = _median([*exe, "simulate", "--duration", "300"],
                                                        env, repeat)
        run1 = os.path.join(logs, "1")
        rows["run --clock lockstep --duration 1"] = _median(
            [*exe, "run", "--clock", "lockstep", "--duration", "1", "--log-dir", run1], env,
            repeat, before=lambda: shutil.rmtree(run1, ignore_errors=True))
        if long_runs:
            rows["run --clock lockstep --duration 20, recording"] = _median(
                [*exe, "run", "--clock", "lockstep", "--duration", "20", "--log-dir",
                 os.path.join(logs, "20")], env, 1)
    compile_s = (rows["simulate --duration 1, numba cache empty"]
                 - rows["simulate --duration 1, warm"])
    return {"rows": rows, "numba_first_compile_s": compile_s}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3, help="runs per figure (median)")
    ap.add_argument("--no-long", action="store_true", help="skip the 20 s lockstep run")
    benchdoc.add_arguments(ap)
    args = ap.parse_args()
    load0 = os.getloadavg()[0]
    out = measure(args.repeat, not args.no_long)
    out["load_average"] = [load0, os.getloadavg()[0]]
    base = out["rows"][BASELINE]
    sec = benchdoc.Section(
        "Start-up: whole-process wall time of the everyday commands",
        f"Each command a fresh process, median of {args.repeat}; the design cache in a "
        "temporary directory (cold: emptied before each run); the ratio is to "
        f"`{BASELINE}` timed in the same run.")
    sec.table(["command", "wall s", "× import numpy, scipy.linalg"],
              [[f"`{name}`", f"{s:.2f}", f"{s / base:.1f}"] for name, s in out["rows"].items()])
    sec.line(f"numba's first-run compile of the kernels (empty NUMBA_CACHE_DIR, minus warm): "
             f"{out['numba_first_compile_s']:.1f} s")
    sec.line(f"load average {load0:.2f} at the start, {out['load_average'][1]:.2f} at the end")
    sec.emit(args, out)


if __name__ == "__main__":
    main()
