"""The fault matrix: each injected fault, the controller's reaction, the event in the log.

Lockstep two-process runs (`servohil run --fault ...`), so the injections land on the
same SYNCs every time.  Bridged faults finish the run; the others end it with a safe stop
(zero torque, quick stop, disable), a one-line reason and exit 1, within the stated
number of cycles after the injection.  Latency and reordering leave a lockstep run as it
was: the controller waits for both TPDOs of a cycle and takes them by COB-ID, so the
trajectory is the unfaulted run's to the bit.  A bad --fault spec is one line, exit 2.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from servohil.telemetry import reader

pytestmark = [pytest.mark.subprocess, pytest.mark.slow]

MATRIX = [
    # fault (at SYNC n: the enable phase's few SYNCs come first, so control cycle < n),
    # expected stop reason (None: bridged, the run completes), cycles the run may last
    ("loss=0.005", None, None),  # each loss waited for (lockstep: 0.5 s), then bridged
    ("duplicate=0.05", None, None),
    ("corrupt=0.05", None, None),
    ("latency=300:200", None, None),  # every TPDO 100..500 µs late
    ("reorder=0.2", None, None),
    ("burst=500:20", "no TPDO for 10 cycles", (500, 512)),
    ("sync_loss=800", "no TPDO for 10 cycles", (800, 812)),
    ("reset=700", "unexpected boot-up", (685, 702)),
    ("fault=600", "left Operation Enabled (Fault, statusword 0x0238); node 1 reports error "
     "code 0x603F = 0x2310 (continuous over current)", (585, 602)),
]


UNAFFECTED = ("latency", "reorder")
"""Faults after which a lockstep run is the unfaulted one, bit for bit."""


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "servohil", "run", "--clock", "lockstep",
                           "--duration", "2", "--json", *args],
                          capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def unfaulted() -> dict:
    r = _run("--no-record")
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def _trajectory(out: dict) -> tuple:
    nodes = out["emulator"]["nodes"]
    return (out["axes"], out["contour"],
            {k: (n["theta_rad"], n["omega_rad_s"], n["position_counts"]) for k, n in nodes.items()})


def _left_behind(bus: str) -> list[str]:
    """Processes still on the run's bus (its spec is in their command lines)."""
    found = []
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                cmd = f.read().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if bus in cmd:
            found.append(f"{pid}: {cmd}")
    return found


@pytest.mark.parametrize("fault, reason, window", MATRIX, ids=[m[0] for m in MATRIX])
def test_fault_matrix(fault, reason, window, tmp_path, request):
    r = _run("--fault", fault, "--log-dir", str(tmp_path))
    out = json.loads(r.stdout)
    assert not _left_behind(out["bus"])
    events = [e for n in out["emulator"]["nodes"].values() for e in n["events"]
              if e[1] == "fault_injected"]
    assert events, "the injection is an event"
    emu, ctl = (reader.read(tmp_path / f) for f in ("emulator.mcap", "controller.mcap"))
    assert emu.finished and ctl.finished
    logged = [d for d in emu["/emulator/events"].data if d["name"] == "fault_injected"]
    assert len(logged) == len(events)  # the log holds every injection
    stop = ctl["/controller/events"].data[-1]
    assert stop["name"] == "stop"
    print(f"\nMATRIX | {fault} | {reason or 'bridged, run completes'} | exit {r.returncode}, "
          f"{out['timing']['cycles']} cycles, bridged {out['bridged_tpdo']}, late "
          f"{out['late_tpdo']}, {len(logged)} fault events logged, stop: {stop['detail']}")
    for n in out["emulator"]["nodes"].values():
        assert n["final_torque_permille"] == 0  # nothing pushes after the run
    if reason is None:
        assert r.returncode == 0, r.stderr
        assert out["timing"]["cycles"] == 2000
        if fault.startswith("loss"):
            assert 0 < out["bridged_tpdo"] < 200  # each isolated loss bridged, counted
        if fault.startswith("corrupt"):
            assert sum(out["frames"]["controller"]["bad"].values()) > 0
        if fault.startswith(UNAFFECTED):
            assert out["bridged_tpdo"] == 0 and out["late_tpdo"] == 0
            assert _trajectory(out) == _trajectory(request.getfixturevalue("unfaulted"))
        if fault.startswith("latency"):  # every TPDO held, at least the least delay
            assert out["frames"]["emulator"]["sent"]["tpdo_delayed"] == 2 * out["emulator"]["syncs"]
            assert out["emulator"]["tpdo_latency_us"]["mean"] >= 100
            assert all(len([e for e in n["events"] if e[1] == "fault_injected"]) == 1
                       for n in out["emulator"]["nodes"].values())
        if fault.startswith("reorder"):
            assert out["frames"]["emulator"]["sent"]["tpdo_reordered"] == len(events) > 100
        return
    assert r.returncode == 1
    assert reason in out["stop_reason"]
    assert len(r.stderr.strip().splitlines()) == 1 and reason in r.stderr
    assert window[0] <= out["timing"]["cycles"] <= window[1]
    assert reason in stop["detail"]


@pytest.mark.parametrize("command", ["run", "emulate"])
@pytest.mark.parametrize("spec, needle", [
    ("latency=-300", "latency must be MEAN_US[:JITTER_US]"),
    ("latency=300:x", "latency must be MEAN_US[:JITTER_US]"),
    ("latency=2e6", "together <= 1000000"),
    ("reorder=2", "reorder must be a probability 0..1"),
    ("jitter=5", "expected KEY=VALUE with KEY one of"),
])
def test_bad_fault_spec_is_one_line_exit_2(command, spec, needle):
    r = subprocess.run([sys.executable, "-m", "servohil", command, "--fault", spec,
                        "--no-record"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert r.stdout == ""
    assert len(r.stderr.strip().splitlines()) == 1 and needle in r.stderr, r.stderr
    assert "Traceback" not in r.stderr


def test_max_missing_sets_how_long_a_loss_is_bridged():
    """A 5-SYNC burst is bridged by default (10) and ends the run with --max-missing 3."""
    bridged = _run("--fault", "burst=500:5", "--no-record")
    assert bridged.returncode == 0, bridged.stderr
    assert json.loads(bridged.stdout)["bridged_tpdo"] == 10  # 5 SYNCs, two drives
    stopped = _run("--fault", "burst=500:5", "--max-missing", "3", "--no-record")
    assert stopped.returncode == 1
    assert "no TPDO for 3 cycles in a row" in stopped.stderr.strip().splitlines()[-1]
