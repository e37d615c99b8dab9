"""`servohil run --eds`: lockstep runs with the emulator impersonating a drive from its EDS."""

import json
import subprocess
import sys

import pytest
from support.eds import GEAR_POLARITY, MODE_IN_RPDO, PDO1_INVALID

from servohil.protocol.od import EDS_PATH

pytestmark = pytest.mark.subprocess


def run(*args: str) -> dict:
    proc = subprocess.run([sys.executable, "-m", "servohil", "run", "--clock", "lockstep",
                           "--duration", "1", "--no-record", "--json", *args],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


def test_our_own_eds_given_explicitly_is_bit_identical_to_the_default():
    default, explicit = run(), run("--eds", str(EDS_PATH))
    for axis in ("x", "y"):
        assert default["axes"][axis] == explicit["axes"][axis]


def test_an_eds_that_cannot_be_used_is_one_line_before_anything_starts(tmp_path):
    bad = tmp_path / "bad.eds"
    bad.write_text("[6041]\nParameterName=Statusword\nDataType=0x0006\nAccessType=ro\n")
    proc = subprocess.run([sys.executable, "-m", "servohil", "run", "--eds", str(bad)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr.strip().splitlines() == [
        f"servohil: error: {bad}: no object 0x1000 (a CiA 402 drive has 0x1000, 0x6040 "
        "controlword and 0x6041 statusword)"]


def plant_file(tmp_path, **edits) -> str:
    """The shipped plant with axis keys replaced (both axes), as a TOML file."""
    from servohil.plant import machine

    text = machine.dumps(machine.load("plant"))
    for key, value in edits.items():
        text = "\n".join(f"{key} = {value}" if line.startswith(f"{key} = ") else line
                         for line in text.splitlines())
    path = tmp_path / "plant.toml"
    path.write_text(text + "\n")
    return str(path)


@pytest.mark.parametrize(("eds", "edits"), [
    (GEAR_POLARITY, {"rated_torque": 0.95}),  # its 0x6076 = 950 mN m
    (PDO1_INVALID, {"encoder_counts": 131072}),  # its 0x608F = 2^17
    (MODE_IN_RPDO, {"rated_torque": 2.39, "encoder_counts": 10000}),
], ids=["gear_polarity", "pdo1_invalid", "mode_in_rpdo"])
def test_a_foreign_drive_tracks_as_our_own_on_the_same_machine(tmp_path, eds, edits):
    """On a machine whose motor the foreign drive fits (its rated torque, its encoder),
    the run with the drive of the EDS (other mappings, transmission types, units,
    polarity, identity, PDO numbers) tracks to the RMS of our own drive on that machine,
    to the last digit: the dictionary changes nothing the loop sees."""
    plant = plant_file(tmp_path, **edits)
    ours = run("--plant", plant)
    theirs = run("--plant", plant, "--eds", str(eds))
    assert theirs["stop_reason"] is None and ours["stop_reason"] is None
    for axis in ("x", "y"):
        assert theirs["axes"][axis] == ours["axes"][axis]
    print(f"{eds.name} on {edits}: RMS {theirs['axes']['x']['rms_error_counts']:.3f} counts, "
          f"our drive {ours['axes']['x']['rms_error_counts']:.3f}")

