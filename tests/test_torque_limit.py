"""`servohil control --torque-limit NM`: a first run's cap on every axis' torque command.

It only lowers the model file's [axes.<name>.safety] torque_limit (whose default is
max_torque); the dry run reports the limit an enabled run would command within, and
a run against canopen LocalNode drives never sends more.
"""

from __future__ import annotations

import json
import math

import pytest
from support.canopen_drive import CanopenDrive
from support.control_runs import control_args

from servohil.commands import cli, control
from servohil.plant import machine

QUANTUM_NM = 0.64e-3  # one per mille of the EDS's rated torque 0x6076 = 640 mN m


def test_the_cap_lowers_the_model_file_limit_never_raises_it():
    model = machine.load("model")
    assert control.capped(model, None) is model
    low = control.capped(model, 0.1)
    assert {a.torque_limit for a in low.axes.values()} == {0.1}
    text = machine.dumps(model).replace(
        "[axes.y]", "[axes.x.safety]\ntorque_limit = 0.05\n\n[axes.y]", 1)
    tight = control.capped(machine.parse(text, source="tight"), 1.0)
    assert tight.axis("x").torque_limit == 0.05  # the file's lower limit stands
    assert tight.axis("y").torque_limit == 1.0  # below max_torque 1.9


@pytest.mark.parametrize("extra, limit_nm", [((), 1.9), (("--torque-limit", "0.1"), 0.1)])
def test_dry_run_reports_the_torque_limit(glue_bus, capsys, extra, limit_nm):
    network, channel = glue_bus
    drives = [CanopenDrive(network, 1), CanopenDrive(network, 2)]
    assert control.main(control_args(channel, "--dry-run", *extra)) == 0
    out = json.loads(capsys.readouterr().out)
    for d in out["drives"]:
        assert d["torque_limit_nm"] == limit_nm
        assert d["torque_limit_permille"] == math.floor(limit_nm / QUANTUM_NM + 1e-9)
    assert all(d.torques == [] for d in drives)


def test_a_run_never_commands_more_than_the_cap(glue_bus, capsys):
    """The control law feeds forward the model's friction, 3.5-8.6 mN m: above the cap."""
    network, channel = glue_bus
    drives = [CanopenDrive(network, 1), CanopenDrive(network, 2)]
    rc = control.main(control_args(channel, "--duration", "0.5", "--torque-limit", "0.002"))
    out = json.loads(capsys.readouterr().out)
    assert rc in (0, 1)  # a following-error stop is fine; the torque is what is checked
    assert out["settings"]["torque_limit_nm"] == {"x": 0.002, "y": 0.002}
    cap = math.floor(0.002 / QUANTUM_NM)  # 3 per mille, below the friction feedforward
    for d in drives:
        assert d.torques and max(abs(t) for t in d.torques) <= cap
    assert max(abs(t) for d in drives for t in d.torques) == cap  # it did clamp


def test_a_bad_torque_limit_is_one_line(capsys):
    assert cli.main(["control", "--torque-limit", "-1", "--dry-run"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("servohil: error: ") and "--torque-limit" in err
    assert len(err.strip().splitlines()) == 1
