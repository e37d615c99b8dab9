"""`servohil run`: two processes on a fresh multicast bus, equivalent to `simulate --delay 1`."""

from __future__ import annotations

import json

import pytest
from support.cli import servohil

pytestmark = pytest.mark.subprocess


@pytest.mark.parametrize("reference", ["paper2", "circle"])
def test_lockstep_run_equals_simulate_with_delay_1(reference):
    """Same plant kernel, same law, same per-mille torque: the errors are identical."""
    common = ("--reference", reference, "--duration", "2", "--json")
    run = servohil("run", "--clock", "lockstep", *common)
    assert run.returncode == 0, run.stderr
    sim = servohil("simulate", "--delay", "1", *common)
    assert sim.returncode == 0, sim.stderr
    r, s = json.loads(run.stdout), json.loads(sim.stdout)
    assert r["axes"] == s["axes"]
    assert r["contour"] == s["contour"]
    assert r["timing"]["cycles"] == 2000
    assert r["bridged_tpdo"] == 0
    lost = r["frames"]["lost"]
    assert not any(lost["controller_to_emulator"].values())
    assert not any(lost["emulator_to_controller"].values())
    ctl, emu = r["frames"]["controller"], r["frames"]["emulator"]
    assert ctl["echo_filter"] and emu["echo_filter"]  # the kernel drops each side's own
    assert not {"sync", "rpdo1"} & set(ctl["ignored"]) and "echo" not in emu["received"]
    for node in r["emulator"]["nodes"].values():
        assert node["final_torque_permille"] == 0
        assert node["cia402"] == "Switch On Disabled"


@pytest.mark.realtime
def test_realtime_run_reports_timing():
    r = servohil("run", "--clock", "realtime", "--duration", "1", "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    t = out["timing"]
    assert t["clock"] == "realtime" and t["cycles"] == 1000
    for key in ("period_error_us", "compute_us"):
        assert set(t[key]) >= {"p50", "p99", "max"}
    assert 0 <= t["missed_cycles"] <= t["cycles"]
    assert len(t["missed_cycle_indices"]) == min(t["missed_cycles"], 1000)
    assert set(out["frames"]) >= {"controller", "emulator", "lost"}


@pytest.mark.parametrize("args, needle", [
    (("--reference", "nowhere"), "unknown reference"),
    (("--plant", "/nonexistent.toml"), "no such file"),
    (("--model", "/nonexistent.toml"), "no such file"),
    (("--fault", "nonsense=1"), "nonsense"),
    (("--clock", "sometimes"), "invalid choice"),
    (("--duration", "-1"), "must be > 0"),
])
def test_run_bad_input(args, needle):
    r = servohil("run", *args)
    assert r.returncode == 2
    assert needle in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert "Traceback" not in r.stderr
