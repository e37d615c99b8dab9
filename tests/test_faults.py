"""The fault matrix: each injected fault, the controller's reaction, the event in the log.

Lockstep two-process runs (`servohil run --fault ...`), so the injections land on the
same SYNCs every time.  Bridged faults finish the run; the others end it with a safe stop
(zero torque, quick stop, disable), a one-line reason and exit 1, within the stated
number of cycles after the injection.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

MATRIX = [
    # fault (at SYNC n: the enable phase's few SYNCs come first, so control cycle < n),
    # expected stop reason (None: bridged, the run completes), cycles the run may last
    ("loss=0.02", None, None),
    ("duplicate=0.05", None, None),
    ("corrupt=0.05", None, None),
    ("burst=500:20", "no TPDO for 10 cycles", (500, 512)),
    ("sync_loss=800", "no TPDO for 10 cycles", (800, 812)),
    ("reset=700", "unexpected boot-up", (685, 702)),
    ("fault=600", "left Operation Enabled (Fault", (585, 602)),
]


@pytest.mark.parametrize("fault, reason, window", MATRIX, ids=[m[0] for m in MATRIX])
def test_fault_matrix(fault, reason, window, tmp_path):
    r = subprocess.run([sys.executable, "-m", "servohil", "run", "--clock", "lockstep",
                        "--duration", "2", "--fault", fault, "--log-dir", str(tmp_path),
                        "--json"], capture_output=True, text=True, timeout=300)
    out = json.loads(r.stdout)
    events = [e for n in out["emulator"]["nodes"].values() for e in n["events"]
              if e[1] == "fault_injected"]
    assert events, "the injection is an event"
    for n in out["emulator"]["nodes"].values():
        assert n["final_torque_permille"] == 0  # nothing pushes after the run
    if reason is None:
        assert r.returncode == 0, r.stderr
        assert out["timing"]["cycles"] == 2000
        if fault.startswith("loss"):
            assert 0 < out["bridged_tpdo"] < 200  # each isolated loss bridged, counted
        if fault.startswith("corrupt"):
            assert sum(out["frames"]["controller"]["bad"].values()) > 0
        return
    assert r.returncode == 1
    assert reason in out["stop_reason"]
    assert len(r.stderr.strip().splitlines()) == 1 and reason in r.stderr
    assert window[0] <= out["timing"]["cycles"] <= window[1]
    assert (tmp_path / "controller.mcap").stat().st_size > 0
    assert (tmp_path / "emulator.mcap").stat().st_size > 0
