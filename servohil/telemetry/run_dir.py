"""A run's id, where its recordings go, and its progress board.

Apart from `common` (which needs numpy), so that `servohil run` can name its run and
start its children before it imports anything heavy.
"""

from __future__ import annotations

import os
import secrets
import tempfile
import time

LOG_ROOT_ENV = "SERVOHIL_LOG_ROOT"
"""Where `logs/` is (default: ./logs); tests point it at a temporary directory."""
CONTROLLER_FILE = "controller.mcap"
EMULATOR_FILE = "emulator.mcap"


def new_run_id() -> str:
    return time.strftime("%Y%m%d-%H%M%S-") + secrets.token_hex(3)


def default_directory(run_id: str) -> str:
    """logs/<run-id>/ under $SERVOHIL_LOG_ROOT (default ./logs)."""
    return os.path.join(os.environ.get(LOG_ROOT_ENV, "logs"), run_id)


def run_directory(log_dir: str | None, run_id: str) -> str:
    """``log_dir``, or the run's `default_directory`; created."""
    path = log_dir or default_directory(run_id)
    os.makedirs(path, exist_ok=True)
    return path


def board_path(run_id: str) -> str:
    """A file for a run's progress board in shared memory (/dev/shm where there is one)."""
    base = "/dev/shm" if os.path.isdir("/dev/shm") else tempfile.gettempdir()
    return os.path.join(base, f"servohil-{run_id}.board")
