"""`servohil import`: a run recorded by another master (a CAN log, or a CSV of signals).

The round trip: a lockstep run of the two processes (the plant with a load torque on x
that the model lacks), its controller's frames exported to candump, ASC and BLF by
`servohil export` and python-can, imported again with the drive's EDS or a mapping
given on the command line: the same cycles, bit for bit, and so the same findings as
the run's own MCAP.
"""

from __future__ import annotations

import json

import can
import numpy as np
import pytest
from support.cli import servohil

from servohil.analysis.diagnose import diagnose
from servohil.analysis.logs import measurement_from_log
from servohil.commands.cli import main
from servohil.plant import machine
from servohil.protocol.od import EDS_PATH
from servohil.telemetry import reader

EDS = str(EDS_PATH)

@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A lockstep run over the bus with a load torque on x that the model lacks."""
    tmp = tmp_path_factory.mktemp("import")
    t = np.arange(0, 5, 0.01)
    ref = tmp / "ref.csv"
    np.savetxt(ref, np.column_stack([t, 3 * np.sin(2 * np.pi * t / 4),
                                     1.5 * np.sin(2 * np.pi * t / 3)]), delimiter=",")
    plant = tmp / "plant.toml"
    plant.write_text(machine.load("model").text
                     + '\n[[axes.x.effects]]\ntype = "load_torque"\ntorque = 0.002\n')
    out = tmp / "run"
    r = servohil("run", "--clock", "lockstep", "--plant", plant, "--model", "model",
                 "--reference", ref, "--duration", "4", "--log-dir", out)
    assert r.returncode == 0, r.stderr
    return tmp, out


def _findings(path):
    d = diagnose(measurement_from_log(path, machine.load("model"))).to_json()
    d.pop("settings")
    d.pop("seconds")
    return d


@pytest.fixture(scope="module")
def mcap_findings(run):
    return _findings(run[1])


def _same_cycles(a, b):
    ma, mb = measurement_from_log(a), measurement_from_log(b)
    assert ma.ts == mb.ts and set(ma.axes) == set(mb.axes)
    for n in ma.axes:
        np.testing.assert_array_equal(ma.axes[n].counts, mb.axes[n].counts)
        np.testing.assert_array_equal(ma.axes[n].command, mb.axes[n].command)


@pytest.mark.subprocess
@pytest.mark.slow
def test_candump_round_trip_gives_the_findings_of_the_mcap(run, mcap_findings):
    tmp, out = run
    r = servohil("export", out, "--format", "candump", "--out", tmp / "run.log")
    assert r.returncode == 0, r.stderr
    r = servohil("import", tmp / "run.log", "--eds", EDS, "--model", "model",
                 "--out", tmp / "imp", "--json")
    assert r.returncode == 0, r.stderr
    j = json.loads(r.stdout)
    assert j["cycles"] == 4000 and j["period_s"] == 1e-3
    assert j["stats"]["rated_torque_from_x"] == "the drive's SDO answer in the log"
    _same_cycles(out, tmp / "imp")
    got = _findings(tmp / "imp")
    assert got == mcap_findings
    claimed = [f for f in got["findings"] if f["significant"]]
    assert claimed and claimed[0]["effect"] == "load_torque" and claimed[0]["axis"] == "x"
    log = reader.read(tmp / "imp" / "controller.mcap")
    assert log.meta("run", "clock") == "imported"
    assert len(log["/can/tx"]) + len(log["/can/rx"]) == j["stats"]["frames"]


@pytest.mark.subprocess
@pytest.mark.slow
def test_asc_and_blf_and_a_mapping_on_the_command_line(run, mcap_findings):
    tmp, out = run
    r = servohil("export", out, "--format", "asc", "--out", tmp / "run.asc")
    assert r.returncode == 0, r.stderr
    with can.LogReader(tmp / "run.asc") as src, can.BLFWriter(tmp / "run.blf") as dst:
        for m in src:
            dst.on_message_received(m)
    mapping = ["--tpdo", "0x181:0x6041,0x6064,0x6077", "--tpdo", "0x182:0x6041,0x6064,0x6077",
               "--rpdo", "0x201:0x6040,0x6071", "--rpdo", "0x202:0x6040,0x6071"]
    for src, args in (("run.asc", ["--eds", EDS]), ("run.blf", mapping)):
        r = servohil("import", tmp / src, *args, "--model", "model", "--out", tmp / src[4:])
        assert r.returncode == 0, r.stderr
        assert "4000 control cycles of 1 ms" in r.stdout
        _same_cycles(out, tmp / src[4:])
    assert _findings(tmp / "blf") == mcap_findings


@pytest.mark.subprocess
@pytest.mark.slow
def test_a_csv_of_signals(run, tmp_path, capsys):
    _tmp, out = run
    m = measurement_from_log(out)
    n = m.n
    cols = {"t": np.arange(n) * 1e-3}
    for name, a in m.axes.items():
        cols[f"{name}_counts"] = a.counts
        cols[f"{name}_torque_nm"] = a.command
    csv = tmp_path / "signals.csv"
    np.savetxt(csv, np.column_stack(list(cols.values())), delimiter=",",
               header=",".join(cols), comments="", fmt="%.17g")
    assert main(["import", str(csv), "--model", "model", "--out", str(tmp_path / "c")]) == 0
    assert "(RMS change 0 mN·m)" in capsys.readouterr().out  # on the per-mille grid
    _same_cycles(out, tmp_path / "c")


def _frames(layout_t, layout_r, n=300, node=1):
    """A synthetic CST run: SYNC, TPDO (statusword 0x0637 = Operation Enabled), RPDO."""
    msgs, t = [], 1.7e9
    for k in range(n):
        t += 1e-3
        msgs.append(can.Message(timestamp=t, arbitration_id=0x80, data=b"",
                                is_extended_id=False))
        pos, torque = 1000 * k - 50_000, (-1) ** k * (k % 50)
        msgs.append(can.Message(timestamp=t + 1e-4, arbitration_id=0x180 + node,
                                data=layout_t(0x0637, pos), is_extended_id=False))
        if k != 100:  # one RPDO lost: the drive holds the torque
            msgs.append(can.Message(timestamp=t + 2e-4, arbitration_id=0x200 + node,
                                    data=layout_r(0x000F, torque), is_extended_id=False))
    return msgs


def _one_axis(tmp_path):
    text = machine.load("model").text
    path = tmp_path / "one.toml"
    path.write_text(text[:text.index("[axes.y]")])
    return path


def test_a_dcf_that_remaps_the_pdos(tmp_path):
    """ParameterValue (a DCF) over DefaultValue; position first, then the statusword."""
    import struct

    eds = EDS_PATH.read_text()
    eds = eds.replace("[1A00sub1]", "[1A00sub1]\nParameterValue=0x60640020", 1)
    eds = eds.replace("[1A00sub2]", "[1A00sub2]\nParameterValue=0x60410010", 1)
    eds = eds.replace("[1A00sub0]", "[1A00sub0]\nParameterValue=2", 1)
    eds = eds.replace("[1600sub1]", "[1600sub1]\nParameterValue=0x60710010", 1)
    eds = eds.replace("[1600sub2]", "[1600sub2]\nParameterValue=0x60400010", 1)
    dcf = tmp_path / "drive.dcf"
    dcf.write_text(eds)
    log = tmp_path / "other.log"
    with can.CanutilsLogWriter(log) as w:
        for m in _frames(lambda sw, p: struct.pack("<iH", p, sw),
                         lambda cw, tq: struct.pack("<hH", tq, cw)):
            w.on_message_received(m)
    model = _one_axis(tmp_path)
    assert main(["import", str(log), "--eds", str(dcf), "--model", str(model),
                 "--out", str(tmp_path / "o")]) == 0
    m = measurement_from_log(tmp_path / "o")
    a = m.axes["x"]
    assert a.counts.size == 300
    np.testing.assert_array_equal(a.counts, 1000 * np.arange(300) - 50_000)
    q = 0.64e-3
    want = np.array([(-1) ** k * (k % 50) for k in range(300)], float)
    want[100] = want[99]
    np.testing.assert_allclose(a.command, want * q)


@pytest.mark.parametrize("args, needle", [
    (["nowhere.log"], "nowhere.log: no such file"),
    (["{tmp}/x.txt"], "No read support for unknown log format"),
    (["{tmp}/garbage.log", "--eds", EDS], "cannot read frame 1"),
    (["{tmp}/nosync.log", "--eds", EDS], "no SYNC (COB-ID 0x080)"),
    (["{tmp}/ok.log"], "say how the PDOs are mapped"),
    (["{tmp}/ok.log", "--tpdo", "0x181:0x6041"], "no TPDO with the position actual"),
    (["{tmp}/ok.log", "--tpdo", "zz:0x6064"], "the COB-ID 'zz' is not a number"),
    (["{tmp}/ok.log", "--tpdo", "0x181:0x6064;"], "is not INDEX[.SUB][:BITS]"),
    (["{tmp}/ok.log", "--tpdo", "0x181:0x2345", "--rpdo", "0x201:0x6071"],
     "0x2345.0 is not in"),
    (["{tmp}/ok.log", "--tpdo", "0x181:0x6064:16", "--rpdo", "0x201:0x6071"],
     "is INTEGER32, not 16 bits"),
    (["{tmp}/ok.log", "--eds", "{tmp}/x.txt"], "not a valid EDS"),
    (["{tmp}/ok.log", "--eds", EDS, "--tpdo", "0x181:0x6041,0x6064,0x6077"],
     "control cycles"),
    (["{tmp}/bad.csv"], "no column x_torque_nm"),
])
def test_bad_input_is_one_line(tmp_path, capsys, args, needle):
    (tmp_path / "x.txt").write_text("hello\n")
    (tmp_path / "garbage.log").write_text("this is not candump\n")
    (tmp_path / "bad.csv").write_text("t,x_counts\n0,1\n0.001,2\n0.002,3\n")
    with can.CanutilsLogWriter(tmp_path / "nosync.log") as w:
        w.on_message_received(can.Message(timestamp=1.7e9, arbitration_id=0x181, data=b"1"))
    import struct
    with can.CanutilsLogWriter(tmp_path / "ok.log") as w:  # statusword says Switch On Disabled
        for m in _frames(lambda sw, p: struct.pack("<HiH", 0x0040, p, 0),
                         lambda cw, tq: struct.pack("<Hh", cw, tq), n=10):
            w.on_message_received(m)
    model = _one_axis(tmp_path)
    argv = ["import", *[a.replace("{tmp}", str(tmp_path)) for a in args], "--model",
            str(model), "--out", str(tmp_path / "o")]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err, err
