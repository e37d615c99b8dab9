"""Whole-process wall time of the everyday commands, against importing numpy and scipy.linalg.

Run: ``.venv/bin/python bench/startup.py [--repeat N] [--markdown]``.  Each command runs
as a fresh process (the console script next to this interpreter) with the observer-design
cache pointed at a temporary directory: *cold* runs start with that directory empty,
*warm* runs after one run filled it.  Every figure is also a ratio to
``python -c "import numpy, scipy.linalg"`` timed in the same run, so machines and loads
compare.  The first-run compile of the numba kernels is measured apart: ``simulate
--duration 1`` with ``NUMBA_CACHE_DIR`` an empty directory, minus the same run with
numba's cache filled.  Targets (warm): ``--help`` ≤ 0.3 s, ``simulate --duration 1``
≤ 0.8 s, ``simulate --duration 300`` ≤ 2 s, ``run --clock lockstep --duration 20`` ≤ 6 s
recording.  Prints the load average before and after; ``--markdown`` prints a table.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

CACHE_ENV = "SERVOHIL_CACHE_DIR"


def _servohil() -> list[str]:
    script = os.path.join(os.path.dirname(sys.executable), "servohil")
    return [script] if os.path.exists(script) else [sys.executable, "-m", "servohil"]


def _time(argv: list[str], env: dict[str, str], timeout: float = 600.0) -> float:
    t0 = time.perf_counter()
    r = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=timeout)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(argv)} failed ({r.returncode}): {r.stderr.strip()[-500:]}")
    return wall


def _median(argv, env, repeat, before=None) -> float:
    walls = []
    for _ in range(repeat):
        if before:
            before()
        walls.append(_time(argv, env))
    return statistics.median(walls)


def _empty(path: str):
    def clear() -> None:
        shutil.rmtree(path, ignore_errors=True)
        os.makedirs(path)
    return clear


def measure(repeat: int, long_runs: bool) -> dict:
    exe = _servohil()
    with tempfile.TemporaryDirectory() as tmp:
        cache = os.path.join(tmp, "cache")
        numba_cache = os.path.join(tmp, "numba")
        env = {**os.environ, CACHE_ENV: cache}
        logs = os.path.join(tmp, "logs")
        rows: list[tuple[str, float]] = []
        base = _median([sys.executable, "-c", "import numpy, scipy.linalg"], env, repeat)
        rows.append(("python -c 'import numpy, scipy.linalg'", base))
        rows.append(("servohil --help", _median([*exe, "--help"], env, repeat)))
        sim1 = [*exe, "simulate", "--duration", "1"]
        _time(sim1, env)  # numba's own cache filled (it lives beside the sources)
        rows.append(("simulate --duration 1, cold design cache",
                     _median(sim1, env, repeat, before=_empty(cache))))
        rows.append(("simulate --duration 1, warm", _median(sim1, env, repeat)))
        compile_env = {**env, "NUMBA_CACHE_DIR": numba_cache}
        cold_numba = _median(sim1, compile_env, 1, before=_empty(numba_cache))
        rows.append(("simulate --duration 1, numba cache empty", cold_numba))
        rows.append(("simulate --duration 300, warm",
                     _median([*exe, "simulate", "--duration", "300"], env, repeat)))
        run1 = [*exe, "run", "--clock", "lockstep", "--duration", "1", "--log-dir"]
        rows.append(("run --clock lockstep --duration 1",
                     _median([*run1, os.path.join(logs, "1")], env, repeat,
                             before=lambda: shutil.rmtree(os.path.join(logs, "1"), True))))
        if long_runs:
            run20 = [*exe, "run", "--clock", "lockstep", "--duration", "20", "--log-dir"]
            rows.append(("run --clock lockstep --duration 20, recording",
                         _median([*run20, os.path.join(logs, "20")], env, 1)))
    warm = dict(rows)["simulate --duration 1, warm"]
    return {"baseline_s": base, "rows": rows,
            "numba_first_compile_s": cold_numba - warm}


def _commit() -> str:
    r = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                       cwd=os.path.dirname(os.path.abspath(__file__)))
    return r.stdout.strip() or "unknown"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3, help="runs per figure (median)")
    ap.add_argument("--no-long", action="store_true", help="skip the 20 s lockstep run")
    ap.add_argument("--markdown", action="store_true", help="print a markdown table")
    args = ap.parse_args()
    load0 = os.getloadavg()
    out = measure(args.repeat, not args.no_long)
    load1 = os.getloadavg()
    base = out["baseline_s"]
    out.update(load_before=load0, load_after=load1, cpus=os.cpu_count(), commit=_commit())
    if args.markdown:
        print(f"### Start-up ({datetime.date.today()}, commit {out['commit']}, "
              f"{platform.machine()} {os.cpu_count()} cores, load average "
              f"{load0[0]:.2f} before, {load1[0]:.2f} after)\n")
        print("| command | wall s | × import numpy, scipy.linalg |")
        print("|---|---:|---:|")
        for name, s in out["rows"]:
            print(f"| `{name}` | {s:.2f} | {s / base:.1f} |")
        print(f"\nnumba first-run compile (empty NUMBA_CACHE_DIR, minus warm): "
              f"{out['numba_first_compile_s']:.2f} s; median of {args.repeat} runs each")
        return
    for name, s in out["rows"]:
        print(f"{name:50s} {s:7.2f} s  {s / base:6.1f}x")
    print(f"numba first-run compile: {out['numba_first_compile_s']:.2f} s")
    print(f"load average {load0[0]:.2f} before, {load1[0]:.2f} after")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
