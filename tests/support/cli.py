"""`servohil` as a child process, the way a user runs it."""

from __future__ import annotations

import subprocess
import sys


def servohil(*args: object, timeout: float = 600) -> subprocess.CompletedProcess:
    """Run ``python -m servohil ARGS`` to its end; stdout and stderr captured as text."""
    return subprocess.run([sys.executable, "-m", "servohil", *map(str, args)],
                          capture_output=True, text=True, timeout=timeout)
