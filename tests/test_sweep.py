"""`servohil sweep`: the specification, the engine (local pool and Dask), the table."""

import json
import subprocess
import sys

import pytest
from support.tasks import square_or_fail

from servohil.commands import sweep as command
from servohil.errors import ServohilError
from servohil.sweep import engine, offline, table

SPEC = """
name = "small"
seed = 11
samples = 2

[fixed]
reference = "paper2"
duration = 0.3

[grid]
dob = ["none", "asym"]
quantize = ["shaped", "bogus"]

[random]
"plant.*.friction.fc_neg" = { relative = 0.1 }
"plant.x.effects.load_torque.torque" = { uniform = [0.0, 0.001] }
"""


def _spec(text: str = SPEC):
    return command.from_text(text, "test.toml")


def _csv(rows, s) -> str:
    return "\n".join(
        ",".join(table._cell(r.get(n)) for n in table.columns(s.varied, offline.METRICS))
        for r in rows)


def test_runs_are_the_grid_times_the_draws_each_fixed_by_its_seed():
    s = _spec()
    runs = s.runs()
    assert len(runs) == 2 * 2 * 2
    assert [r.index for r in runs] == list(range(8))
    assert len({r.seed for r in runs}) == 8
    assert runs == _spec().runs()  # deterministic
    assert [(r.values["dob"], r.values["quantize"]) for r in runs[::2]] == [
        ("none", "shaped"), ("none", "bogus"), ("asym", "shaped"), ("asym", "bogus")]
    for r in runs:
        assert 22.5 <= r.values["plant.*.friction.fc_neg"] <= 27.5
        assert 0.0 <= r.values["plant.x.effects.load_torque.torque"] <= 0.001
    other = _spec(SPEC.replace("seed = 11", "seed = 12")).runs()
    assert [r.values for r in other] != [r.values for r in runs]


@pytest.mark.parametrize("change, needle", [
    (("seed = 11", "seed = -1"), "seed: expected an integer >= 0"),
    (('dob = ["none", "asym"]', 'dob = []'), "grid.dob: expected a non-empty list"),
    (('dob = ["none", "asym"]', 'frobs = [1]'), "grid.frobs: unknown name"),
    (("{ relative = 0.1 }", "{ relative = 2 }"), "relative needs a spread"),
    (("{ relative = 0.1 }", "{ gauss = 1 }"), "expected one of {uniform"),
    (("{ uniform = [0.0, 0.001] }", "{ uniform = [1.0, 0.0] }"), "needs low <= high"),
    (('"plant.x.effects', '"plant.z.effects'), "the plant has no axis 'z'"),
    (("[random]", '[random]\ndob = { choice = ["sym"] }'), "random.dob: also in [grid]"),
    (("samples = 2", "samples = 2\nwhat = 1"), "unknown key(s) ['what']"),
    (("[fixed]", "[fixed]\nplant = 3"), "fixed.plant: expected a file name"),
    (("[grid]", '[grid]\nmodel = ["model"]'), "grid.model: one model file per sweep"),
])
def test_bad_specifications_are_one_line(change, needle):
    with pytest.raises(ServohilError) as err:
        _spec(SPEC.replace(*change))
    assert needle in str(err.value)
    assert "\n" not in str(err.value)


def test_the_engine_accounts_for_every_task():
    """An exception is that task's error; a worker that dies is replaced and the task that
    killed it (twice) is the only one given up."""
    out = engine.run_all(square_or_fail, list(range(8)), workers=2)
    assert [o.index for o in out] == list(range(8))
    assert [o.value for o in out] == [0, 1, 4, None, 16, None, 36, 49]
    assert out[3].error == "ValueError: three is not welcome"
    assert out[5].error == "the worker process died running it (exit code 9)"
    assert all(o.error is None for i, o in enumerate(out) if i not in (3, 5))


@pytest.mark.slow
def test_a_small_sweep_on_a_dask_cluster_gives_the_local_table():
    distributed = pytest.importorskip("distributed")
    s = _spec()
    local = command.sweep(s, workers=2)
    with distributed.LocalCluster(n_workers=2, processes=True, threads_per_worker=1,
                                  dashboard_address=None) as cluster:
        remote = command.sweep(s, scheduler=cluster.scheduler_address)
    assert _csv(remote, s) == _csv(local, s)
    failed = [r for r in local if r["error"]]
    assert [r["run"] for r in failed] == [2, 3, 6, 7]  # quantize = "bogus"
    assert all("quantize must be one of" in r["error"] for r in failed)
    ok = [r for r in local if not r["error"]]
    assert all(r["x_rms_counts"] > 0 and r["contour_rms_um"] >= 0 for r in ok)
    # the asymmetric observer tracks the asymmetric plant better than none at all
    by = {r["dob"]: r["x_rms_counts"] for r in ok}
    assert by["asym"] < by["none"]


@pytest.mark.subprocess
def test_the_command_writes_the_table_the_plot_and_the_summary(tmp_path):
    path = tmp_path / "spec.toml"
    path.write_text(SPEC.replace("samples = 2", "samples = 1"))
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "servohil", "sweep", str(path), "--out", str(out),
                        "--workers", "2", "--json"], capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    assert summary["runs"] == 4 and summary["failed"] == 2
    lines = (out / "runs.csv").read_text().splitlines()
    assert lines[0].startswith("run,seed,controller,dob,quantize,plant.*.friction.fc_neg,")
    assert len(lines) == 5
    assert (out / "summary.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert json.loads((out / "summary.json").read_text())["runs"] == 4
    if "parquet" in summary["files"]:
        pq = pytest.importorskip("pyarrow.parquet")
        assert pq.read_table(out / "runs.parquet").num_rows == 4
    bad = subprocess.run([sys.executable, "-m", "servohil", "sweep", str(tmp_path / "no.toml")],
                         capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1


@pytest.mark.slow
@pytest.mark.subprocess
def test_many_logs_diagnosed_through_the_engine(tmp_path):
    """A directory of runs: each log diagnosed on the pool, an unreadable one its own error,
    the claimed effects counted over the rest."""
    from servohil.sweep import logs

    for name in ("a", "b"):
        r = subprocess.run([sys.executable, "-m", "servohil", "run", "--clock", "lockstep",
                            "--duration", "2", "--reference", "paper2", "--log-dir",
                            str(tmp_path / name)], capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, r.stderr
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "controller.mcap").write_bytes(b"not an mcap")
    found = logs.run_logs(tmp_path)
    assert [p.name for p in found] == ["a", "b", "c"]
    out = logs.diagnose_all(found, workers=2)
    assert [o.error is None for o in out] == [True, True, False]
    counts = logs.claimed_counts(out)
    assert counts["logs"] == 3 and counts["diagnosed"] == 2 and list(counts["failed"]) == [2]
    assert all(c["logs"] <= 2 for c in counts["claimed"])
    assert out[0].value["settings"]["log"].endswith("controller.mcap")
