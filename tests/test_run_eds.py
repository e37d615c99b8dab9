"""`servohil run --eds`: lockstep runs with the emulator impersonating a drive from its EDS."""

import json
import subprocess
import sys

import pytest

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
