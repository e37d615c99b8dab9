"""`servohil identify`: run, diagnose, write the model, run again under it.

The seed's story: the symmetric model (`model_sym`) controlling the asymmetric truth
(`plant`).  The rounds run through the offline loop (`--in-process`), which gives the
counts and commands of a lockstep run over the bus bit for bit, and so its findings:
`test_lockstep_rounds_over_the_bus_equal_the_in_process_rounds` shows it on two rounds.
"""

from __future__ import annotations

import json

import pytest
from support.cli import servohil

from servohil.commands.cli import main
from servohil.plant import machine


def _identify(capsys, *argv) -> dict:
    assert main(["identify", *map(str, argv), "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def _rounds(j: dict) -> list:
    """What a round found and how well it tracked, without where its files are."""
    return [{"claims": r["claims"], "axes": r["axes"],
             "findings": [{k: v for k, v in f.items() if k != "note"} for f in r["findings"]]}
            for r in j["rounds"]]


@pytest.mark.slow
def test_the_seeds_story_on_paper1_falls_tenfold_within_four_rounds(tmp_path, capsys):
    """`model_sym` against `plant` on the seed's 30 s paper1: the rounds, their files and
    the JSON; the negative-direction friction found in round 0, nothing false after it,
    and the RMS tracking error of the last round run at most a tenth of round 0's."""
    out = tmp_path / "id"
    j = _identify(capsys, "--plant", "plant", "--model", "model_sym", "--reference", "paper1",
                  "--duration", "30", "--rounds", "4", "--out", out, "--in-process")
    assert set(j) >= {"rounds", "model", "fall", "report", "stopped"}
    rounds = j["rounds"]
    assert 2 <= len(rounds) <= 5 and [r["round"] for r in rounds] == list(range(len(rounds)))
    assert (out / "round0" / "model.toml").read_text() == machine.load("model_sym").text
    assert j["model"] == str(out / "model.toml")
    assert (out / "report" / "index.html").is_file()
    assert j["report"] == rounds[-1]["report"] == str(out / "report")
    for r in rounds[:-1]:  # each earlier round's report beside its model, linked from all
        assert r["report"] == str(out / f"round{r['round']}" / "report")
        page = (out / f"round{r['round']}" / "report" / "index.html").read_text()
        assert f"<h1>identify {out}: round {r['round']}, " in page
    assert "<a href='../round0/report/index.html'>0</a>" in (out / "report" / "index.html"
                                                            ).read_text()
    for r in rounds:
        assert set(r["axes"]) == {"x", "y"}
        assert all(f["significant"] for f in r["findings"])
        assert r["claims"] == [f"{f['effect']} ({f['axis']})" for f in r["findings"]]
    assert sorted(rounds[0]["claims"]) == ["asymmetric_friction (x)", "asymmetric_friction (y)"]
    for f in rounds[0]["findings"]:
        lo, hi = f["main"]["interval_95"]
        assert f["main"]["name"] == "fs_neg" and lo <= 27.0 <= hi  # the truth's 27 N
    assert rounds[1]["model"] == str(out / "round1" / "model.toml")
    assert "servohil: asymmetric_friction (x) claimed" in (out / "round1" / "model.toml"
                                                            ).read_text()
    assert all(not r["claims"] for r in rounds[1:])  # nothing false once it is found
    assert j["stopped"] == "round 1 claimed nothing"
    final = machine.load(j["model"])
    for n in ("x", "y"):
        f = final.axis(n).friction
        assert f.fs_neg == pytest.approx(27.0, rel=0.02)
        first, last = (rounds[k]["axes"][n]["rms_error_counts"] for k in (0, -1))
        assert first / last >= 10, (n, first, last)
        assert j["fall"][n] == pytest.approx(first / last)


@pytest.mark.slow
def test_the_seeds_story_on_the_circle_claims_nothing_false(tmp_path, capsys):
    """`model_sym` against `plant` on 30 s of the circle: the negative-direction friction
    in round 0; after it, what is left on y (the Fc- the circle cannot determine) is
    named as inseparable candidates, never claimed as one of them (it was once a torque
    gain of 0.9989 against the plant's 1)."""
    j = _identify(capsys, "--plant", "plant", "--model", "model_sym", "--reference", "circle",
                  "--duration", "30", "--rounds", "4", "--out", tmp_path / "id", "--in-process")
    rounds = j["rounds"]
    print([(r["claims"], {n: round(a["rms_error_counts"], 1) for n, a in r["axes"].items()})
           for r in rounds])
    assert sorted(rounds[0]["claims"]) == ["asymmetric_friction (x)", "asymmetric_friction (y)"]
    assert all(not r["claims"] for r in rounds[1:])
    for n in ("x", "y"):
        assert rounds[0]["axes"][n]["rms_error_counts"] / \
            rounds[-1]["axes"][n]["rms_error_counts"] >= 10


@pytest.mark.subprocess
@pytest.mark.slow
def test_lockstep_rounds_over_the_bus_equal_the_in_process_rounds(tmp_path, capsys):
    common = ("--plant", "plant", "--model", "model_sym", "--reference", "paper1",
              "--duration", "5", "--rounds", "1")
    bus = _identify(capsys, *common, "--out", tmp_path / "bus")
    one = _identify(capsys, *common, "--out", tmp_path / "one", "--in-process")
    assert (tmp_path / "bus" / "round0" / "controller.mcap").is_file()
    assert _rounds(bus) == _rounds(one)
    a, b = machine.load(bus["model"]), machine.load(one["model"])
    assert a.axes == b.axes  # the same model written, whatever the notes say


@pytest.mark.parametrize("args, needle", [
    (("--model", "model_sym", "--out", "{tmp}/o", "--bus", "socketcan:can0", "--plant", "plant"),
     "takes neither --plant nor --in-process"),
    (("--model", "model_sym", "--out", "{tmp}/o", "--torque-limit", "0.1"),
     "--torque-limit is for a real machine"),
    (("--model", "model_sym", "--out", "{tmp}/o", "--reference", "nowhere"),
     "unknown reference"),
    (("--model", "nowhere.toml", "--out", "{tmp}/o"), "no such file"),
    (("--model", "model_sym", "--out", "{tmp}/o", "--rounds", "0"), "--rounds"),
])
def test_bad_input_is_one_line(tmp_path, capsys, args, needle):
    argv = [a.replace("{tmp}", str(tmp_path)) for a in args]
    assert main(["identify", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err, err


@pytest.mark.subprocess
def test_help_names_every_option():
    r = servohil("identify", "--help")
    assert r.returncode == 0
    for opt in ("--plant", "--model", "--reference", "--duration", "--rounds", "--out", "--bus",
                "--in-process", "--json"):
        assert opt in r.stdout


@pytest.mark.subprocess
@pytest.mark.slow
def test_the_offline_loop_is_a_lockstep_run_past_the_seeds_first_reversal():
    """`--in-process` rests on this: `model_sym` against `plant` on paper1 for 11 s, where
    the table sticks after the 7.5 s reversal and a command one torque quantum off (the
    angle one ulp off, cycles earlier) would show in the errors (it did at cycle 9 966)."""
    common = ("--plant", "plant", "--model", "model_sym", "--reference", "paper1",
              "--duration", "11", "--json")
    run = servohil("run", "--clock", "lockstep", "--no-record", *common)
    assert run.returncode == 0, run.stderr
    sim = servohil("simulate", "--delay", "1", *common)
    assert sim.returncode == 0, sim.stderr
    assert json.loads(run.stdout)["axes"] == json.loads(sim.stdout)["axes"]
