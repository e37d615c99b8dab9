"""Whole-process wall time of the everyday commands, against importing numpy and scipy.linalg.

Run: ``.venv/bin/python bench/startup.py [--repeat N] [--no-long] [--markdown]``.  Each
command runs as a fresh process (``python -m servohil``) with the
design cache in a temporary directory: *cold* runs start with it empty, *warm* ones after
a run filled it.  Each figure is the median of ``--repeat`` runs and also a ratio to
``python -c "import numpy, scipy.linalg"`` timed in the same run, so that loads and
machines compare.  The numba kernels' first-run compile is ``simulate --duration 1`` with
``NUMBA_CACHE_DIR`` an empty directory, minus the same run with numba's cache filled.
For ``run --clock lockstep --duration 1`` a listener on the run's own bus (read off the
children's command lines) also gives the command's start to the first SYNC and the last
SYNC to the command's exit, by the kernel's receive times.
Targets (warm): ``--help`` ≤ 0.3 s, ``simulate --duration 1`` ≤ 0.8 s, ``simulate
--duration 300`` ≤ 2 s, ``run --clock lockstep --duration 20`` (recording) ≤ 6 s, first
SYNC ≤ 1 s, last SYNC to exit ≤ 0.5 s.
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


def _run_bus(pid: int, timeout: float = 30.0) -> str | None:
    """The ``--bus`` spec on the command line of a child of ``pid`` (`servohil run`'s)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            with open(f"/proc/{pid}/task/{pid}/children") as f:
                children = f.read().split()
            for child in children:
                with open(f"/proc/{child}/cmdline", "rb") as f:
                    argv = f.read().decode().split("\0")
                if "--bus" in argv:
                    return argv[argv.index("--bus") + 1]
        except OSError:
            pass
        time.sleep(0.002)
    return None


def _sync_edges(argv: list[str], env: dict[str, str]) -> tuple[float, float, float]:
    """(whole wall, start to first SYNC, last SYNC to exit) of one `servohil run`."""
    from servohil.protocol.bus import open_bus

    w0, t0 = time.time(), time.perf_counter()
    run = subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                           text=True)
    spec = _run_bus(run.pid)
    if spec is None:
        run.kill()
        raise SystemExit(f"{' '.join(argv)}: no child with a --bus found")
    first = last = None
    with open_bus(spec) as listener:
        while run.poll() is None:
            msg = listener.recv(0.05)
            if msg is not None and msg.arbitration_id == 0x80:  # SYNC
                first = msg.timestamp if first is None else first
                last = msg.timestamp
        wall = time.perf_counter() - t0
        exit_wall = w0 + wall
        while (msg := listener.recv(0.0)) is not None:
            if msg.arbitration_id == 0x80:
                last = msg.timestamp
    if run.returncode != 0 or first is None or last is None:
        raise SystemExit(f"{' '.join(argv)} failed ({run.returncode}): "
                         f"{run.stderr.read().strip()[-500:] if run.stderr else ''}")
    return wall, first - w0, exit_wall - last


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
        edges = []
        for _ in range(repeat):
            shutil.rmtree(run1, ignore_errors=True)
            edges.append(_sync_edges([*exe, "run", "--clock", "lockstep", "--duration", "1",
                                      "--log-dir", run1], env))
        wall, first, after = (statistics.median(e) for e in zip(*edges, strict=True))
        rows["run --clock lockstep --duration 1"] = wall
        rows["run --clock lockstep --duration 1, start to first SYNC"] = first
        rows["run --clock lockstep --duration 1, last SYNC to exit"] = after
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
