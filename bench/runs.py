"""`servohil run --json` as the benches start it: one helper, so every bench measures the
same command the README gives its users."""

from __future__ import annotations

import json
import subprocess
import sys


def servohil_run(clock: str, seconds: float, log_dir: str | None, *extra: str) -> dict:
    """The JSON summary of ``servohil run --clock CLOCK --duration SECONDS`` (recording into
    ``log_dir``, or ``--no-record``); exits with the command's error if it printed none."""
    cmd = [sys.executable, "-m", "servohil", "run", "--clock", clock, "--duration",
           str(seconds), "--json", *extra]
    cmd += ["--log-dir", log_dir] if log_dir else ["--no-record"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=seconds * 20 + 120)
    if not r.stdout.strip():
        raise SystemExit(f"servohil run --clock {clock} failed: {r.stderr.strip()}")
    return json.loads(r.stdout)
