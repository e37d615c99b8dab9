"""Hidden effects through real logs: lockstep runs of the two processes, then diagnose.

- The battery (`test_diagnose_battery.py`) runs the offline loop; here a two-process
  lockstep run over the bus is shown to give the same measurement, counts and applied
  torques bit for bit, and so the same diagnosis.  That holds for a plant at rest until
  the first cycle, as the offline loop starts it: a load torque or a cogging already
  moves a lockstep plant during the drives' enable phase (a few counts of a different
  start), which the run with two hidden effects below meets on a real log.
- Two hidden effects at once on a real log: both claimed, in one round (the axes are
  independent), the error falling.
- The seed's story: the symmetric model against the asymmetric truth, diagnosed from a
  lockstep log, the written model (its DOB asymmetric) run again on paper1: the
  tracking error falls at least tenfold.
"""

from __future__ import annotations

import json
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
from support import battery
from support.cli import servohil

from servohil.analysis.logs import measurement_from_log
from servohil.commands.cli import main
from servohil.plant import machine

pytestmark = [pytest.mark.subprocess, pytest.mark.slow]

DURATION = 5.0
SEED_STORY_S = 15.0  # paper1: the symmetric DOB's error builds after the 7.5 s reversal
TWO = battery.Case("load x + cogging y, sines", "sines", battery.LOAD_X + battery.COG_Y,
                   ("load_torque", "x"), "torque", 0.002, also=(("cogging", "y"),),
                   duration=DURATION)
# effects that exert no torque at rest: the plant is at rest through the drives' enable
# phase, as the offline loop starts it (a load or a cogging moves it there already)
AT_REST = battery.Case("gain 0.9 x, shaken", "shaken", battery.effect(
    "x", 'type = "torque_gain"\ngain = 0.9'), ("torque_gain", "x"), "gain", 0.9,
    duration=DURATION)


def lockstep(tmp: Path, case: battery.Case) -> Path:
    """The run directory of a lockstep run of a battery case's plant and model."""
    model = machine.load(case.model)
    (tmp / "plant.toml").write_text(battery.plant_text(case, model))
    make, default = battery.REFERENCES[case.reference]
    duration = case.duration or default
    ref = make(duration)
    np.savetxt(tmp / "ref.csv", np.column_stack([ref.t, ref.xy]), delimiter=",")
    out = tmp / "run"
    r = servohil("run", "--clock", "lockstep", "--plant", tmp / "plant.toml", "--model",
                 case.model, "--reference", tmp / "ref.csv", "--duration", duration,
                 "--log-dir", out)
    assert r.returncode == 0, r.stderr
    return out


def tracking(model) -> dict:
    """Per-axis tracking errors of a lockstep run of the truth on paper1 (no log)."""
    r = servohil("run", "--clock", "lockstep", "--reference", "paper1", "--duration",
                 SEED_STORY_S, "--model", model, "--no-record", "--json")
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


SEED_CASE = battery.case("asymmetric, sines")  # 8 s: x moves negative for 5 of them


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The module's lockstep runs, two at a time, started on first use."""
    with ThreadPoolExecutor(max_workers=2) as pool:
        futures = {"two": pool.submit(lockstep, tmp_path_factory.mktemp("two"), TWO),
                   "at rest": pool.submit(lockstep, tmp_path_factory.mktemp("rest"), AT_REST),
                   "seed": pool.submit(lockstep, tmp_path_factory.mktemp("seed"), SEED_CASE),
                   "paper1 model_sym": pool.submit(tracking, "model_sym")}
        yield lambda name: futures[name].result()
        for f in futures.values():
            f.cancel()


def diagnose_json(capsys, *argv) -> dict:
    rc = main(["diagnose", *map(str, argv), "--json"])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    return json.loads(cap.out)


def test_a_lockstep_log_is_the_offline_loop_bit_for_bit(runs, capsys):
    """What the battery analyses is what a lockstep run over the bus records, and so is
    its diagnosis (for a plant at rest before the first cycle: see AT_REST)."""
    logged = measurement_from_log(runs("at rest"), machine.load("model"))
    offline = battery.measure(AT_REST)
    assert set(logged.axes) == set(offline.axes) == {"x", "y"}
    for name in ("x", "y"):
        a, b = logged.axes[name], offline.axes[name]
        n = b.counts.size
        assert a.counts.size == n
        assert np.array_equal(a.counts, b.counts)
        assert np.array_equal(a.applied, b.applied)
    j = diagnose_json(capsys, runs("at rest"), "--model", "model")
    d = battery.run(AT_REST).diagnosis
    assert j["claims"] == [f"{f.effect} ({f.axis})" for f in d.added] == ["torque_gain (x)"]
    assert j["findings"][0]["params"] == d.added[0].params


def test_two_hidden_effects_on_a_real_log(runs, capsys):
    j = diagnose_json(capsys, runs("two"), "--model", "model")
    assert set(j["claims"]) == {"load_torque (x)", "cogging (y)"}, j["claims"]
    w = [s["torque_rms_mnm"] for s in j["waterfall"]]
    assert w[-1] ** 2 < 0.01 * w[0] ** 2, w
    assert j["waterfall"][1]["added"] in ("load_torque (x), cogging (y)",
                                          "cogging (y), load_torque (x)")


def test_seed_story_symmetric_model_diagnosed_then_tracking_falls_10x(runs, tmp_path, capsys):
    """Symmetric model vs the asymmetric truth: diagnose names asymmetric_friction on both
    axes with Fc-/Fs- near 25/27 N; the written model's run (asymmetric DOB, its default
    when the model has fc_neg/fs_neg) tracks the seed's paper1 at least 10x better."""
    written = tmp_path / "found.toml"
    j = diagnose_json(capsys, runs("seed"), "--model", "model_sym", "--write-model", written)
    found = {f["axis"]: f["params"] for f in j["findings"]
             if f["effect"] == "asymmetric_friction" and f["claimed"]}
    assert set(found) == {"x", "y"}, j["claims"]
    assert set(j["claims"]) == {"asymmetric_friction (x)", "asymmetric_friction (y)"}
    for p in found.values():
        assert p["fc_neg"] == pytest.approx(25.0, rel=0.15)
        assert p["fs_neg"] == pytest.approx(27.0, rel=0.15)
    m = machine.load(written)
    assert all(m.axis(n).friction.fs_neg is not None for n in ("x", "y"))
    sym, asym = runs("paper1 model_sym"), tracking(written)
    assert set(sym["settings"]["dob"].values()) == {"sym"}
    assert set(asym["settings"]["dob"].values()) == {"asym"}
    for n in ("x", "y"):
        before = sym["axes"][n]["rms_error_counts"]
        after = asym["axes"][n]["rms_error_counts"]
        assert after * 10 <= before, (n, before, after)
