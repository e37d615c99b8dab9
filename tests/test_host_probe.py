"""A realtime test that fails on a machine that cannot keep 1 kHz is reported as skipped
with what the host probe measured; any other failure stays a failure (`support.host`)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from support import host

TESTS = Path(__file__).parent

PROBE = '''
import pytest

@pytest.mark.realtime
def test_realtime_failing():
    assert False, "late"

def test_not_realtime_failing():
    assert False, "wrong"

@pytest.mark.realtime
def test_realtime_passing():
    pass

@pytest.mark.realtime
def test_realtime_whose_run_was_starved():
    from support import host
    host.ran({"timing": {"cycles": 15000, "missed_cycles": 600},
              "frames": {"emulator": {"sent": {"tpdo_withheld_late": 410}}}})
    assert False, "residual above the floor"

@pytest.mark.realtime
def test_realtime_whose_run_missed_without_late_answers():
    from support import host
    host.ran({"timing": {"cycles": 15000, "missed_cycles": 600}, "frames": {}})
    assert False, "missed cycles of its own"
'''


def _probe_run(tmp_path: Path, probe: tuple[float, float]) -> str:
    (tmp_path / "test_probe.py").write_text(PROBE)
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTEST")}
    r = subprocess.run(
        [sys.executable, "-m", "pytest", "-p", "conftest", "-p", "no:cacheprovider", "-rA",
         "-q", "-o", "markers=realtime", str(tmp_path / "test_probe.py")],
        capture_output=True, text=True, cwd=tmp_path, timeout=120,
        env={**env, "PYTHONPATH": str(TESTS), host.PROBE_ENV: json.dumps(probe)})
    assert r.returncode == 1, r.stdout
    return r.stdout


def test_on_a_host_that_cannot_keep_time_only_the_realtime_failure_is_skipped(tmp_path):
    out = _probe_run(tmp_path, (0.021, 0.0027))
    assert "1 failed, 1 passed, 3 skipped" in out, out
    assert "FAILED test_probe.py::test_not_realtime_failing" in out
    assert "a bare 1 kHz loop missed 2.1% of 1000 cycles (limit 0.3%), the latest 2.7 ms" \
        in out, out


def test_on_a_host_that_keeps_time_a_failure_is_a_failure(tmp_path):
    """... unless the test's own run said the machine did not keep time then."""
    out = _probe_run(tmp_path, (0.001, 0.0006))
    assert "3 failed, 1 passed, 1 skipped" in out, out
    assert "FAILED test_probe.py::test_realtime_failing" in out
    assert "FAILED test_probe.py::test_realtime_whose_run_missed_without_late_answers" in out
    assert ("did not keep 1 kHz during the test's run: it missed 4.0% of its cycles (limit "
            "0.3%) and its emulator withheld 410 TPDOs") in out, out


def test_the_probe_runs_its_loops():
    share, worst = host.missed_cycles(20)
    assert 0.0 <= share <= 1.0 and worst >= 0.0
