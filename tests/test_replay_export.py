"""replay (rerun, bus, through a model) and export (csv, candump, asc) of a recorded run,
and what they say about files that are not recordings."""

from __future__ import annotations

import csv
import json
import os
import socket
import threading

import can
import numpy as np
import pytest
from mcap.reader import make_reader
from rerun.chunk import RrdReader
from support.cli import servohil

from servohil.protocol.bus import open_bus
from servohil.protocol.multicast import multicast_spec
from servohil.telemetry import reader
from servohil.telemetry.export import frames

pytestmark = pytest.mark.subprocess


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    d = tmp_path_factory.mktemp("run")
    r = servohil("run", "--clock", "lockstep", "--reference", "circle", "--duration", "3",
                 "--log-dir", str(d), "--json")
    assert r.returncode == 0, r.stderr
    return d


def test_replay_rerun_save_reads_back(run, tmp_path):
    rrd = tmp_path / "run.rrd"
    r = servohil("replay", str(run), "--rerun-save", str(rrd), "--json")
    assert r.returncode == 0, r.stderr
    rows: dict[str, int] = {}
    timelines = set()
    for chunk in RrdReader(rrd).stream():
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
        timelines |= set(chunk.timeline_names)
    assert "time" in timelines
    cycles = len(reader.read(run / "controller.mcap")["/controller/axis/x"])
    for a in ("x", "y"):
        for e in ("position/reference", "position/measured", "error_counts", "torque_nm",
                  "friction/estimate_n", "friction/true_n"):
            assert rows[f"/axes/{a}/{e}"] >= cycles, e
    for e in ("/contour/error_um", "/timing/period_us", "/timing/compute_us"):
        assert rows[e] == cycles
    assert rows["/xy/measured"] == cycles // 10
    assert rows["/xy/reference"] == 1
    assert RrdReader(rrd).blueprints(), "a blueprint lays the views out"


def test_replay_bus_round_trip(run):
    """The controller's frames, replayed onto a bus, arrive as recorded: same IDs, data
    and order; the spacing of the arrivals within 1 ms (median) and 10 ms (p99) of the
    recorded one: a shared machine's scheduler, not the replay, sets the tail."""
    spec = multicast_spec(f"test-replay-{os.getpid()}")
    listener = open_bus(spec)
    # room for seconds of frames: this thread may be starved while the replay sends
    with socket.fromfd(listener.fileno(), socket.AF_INET6, socket.SOCK_DGRAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
    recorded = frames(reader.read(run / "controller.mcap"), "tx")
    got: list[can.Message] = []
    replayed = threading.Event()

    def listen():  # until every frame came, or the replay has ended and no more come
        while len(got) < len(recorded):
            msg = listener.recv(timeout=1.0)
            if msg is not None:
                got.append(msg)
            elif replayed.is_set():
                return

    t = threading.Thread(target=listen)
    t.start()
    try:
        r = servohil("replay", str(run), "--bus", spec, "--json")
    finally:
        replayed.set()
        t.join(60)
        listener.shutdown()
    assert r.returncode == 0, r.stderr
    assert len(got) == len(recorded)
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == [
        (m.arbitration_id, bytes(m.data)) for m in recorded]
    rec_t = np.array([m.timestamp for m in recorded]) - recorded[0].timestamp
    got_t = np.array([m.timestamp for m in got])
    # spacing: against the recording shifted by the median offset, so that the first
    # frame's own latency (a listener thread slow to wake) is not charged to every frame
    offset = got_t - rec_t
    err_ms = np.abs(offset - np.median(offset)) * 1e3
    print(f"replay --bus: {len(got)} frames over {rec_t[-1]:.2f} s, spacing error p50 "
          f"{np.percentile(err_ms, 50):.3f} ms, p99 {np.percentile(err_ms, 99):.3f} ms, "
          f"max {err_ms.max():.3f} ms")
    assert np.percentile(err_ms, 50) <= 1.0 and np.percentile(err_ms, 99) <= 10.0


def test_replay_through_a_model_prints_the_fit_figures_of_diagnose(run):
    """One model-vs-measurement path: `replay --through-model` prints the compare lines of
    `diagnose` for the same log and model, to the digit; the true plant predicts the
    motion better than the symmetric model."""
    def compare_block(text: str) -> list[str]:
        lines = text.splitlines()
        i = lines.index("compare (model driven by the recorded torque):")
        j = next((k for k in range(i + 1, len(lines)) if not lines[k].startswith(" ")),
                 len(lines))
        return lines[i:j]
    blocks, axes = {}, {}
    for model in ("plant", "model_sym"):
        r = servohil("replay", str(run), "--through-model", model)
        assert r.returncode == 0, r.stderr
        d = servohil("diagnose", str(run), "--model", model, "--no-progress")
        assert d.returncode == 0, d.stderr
        blocks[model] = compare_block(r.stdout)
        assert blocks[model] == compare_block(d.stdout)
        r = servohil("replay", str(run), "--through-model", model, "--json")
        axes[model] = json.loads(r.stdout)["through_model"]["axes"]
    assert blocks["plant"] != blocks["model_sym"]
    for a in ("x", "y"):
        assert axes["plant"][a]["prediction_rms_counts"] < axes["model_sym"][a][
            "prediction_rms_counts"]


def test_export_candump_is_read_back_by_can_logreader(run, tmp_path):
    out = tmp_path / "run.log"
    r = servohil("export", str(run), "--format", "candump", "--out", str(out))
    assert r.returncode == 0, r.stderr
    recorded = frames(reader.read(run / "controller.mcap"))
    back = list(can.LogReader(str(out)))
    assert len(back) == len(recorded)
    for a, b in zip(recorded, back, strict=True):
        assert (a.arbitration_id, bytes(a.data), a.dlc, a.is_rx, a.is_extended_id) == (
            b.arbitration_id, bytes(b.data), b.dlc, b.is_rx, b.is_extended_id)
        assert abs(a.timestamp - b.timestamp) < 1e-6


def test_export_asc_and_csv(run, tmp_path):
    r = servohil("export", str(run), "--format", "asc", "--out", str(tmp_path / "run.asc"))
    assert r.returncode == 0, r.stderr
    recorded = frames(reader.read(run / "controller.mcap"))
    back = list(can.LogReader(str(tmp_path / "run.asc")))
    assert [(m.arbitration_id, bytes(m.data), m.is_rx) for m in back] == [
        (m.arbitration_id, bytes(m.data), m.is_rx) for m in recorded]
    r = servohil("export", str(run), "--format", "csv", "--out", str(tmp_path / "run.csv"))
    assert r.returncode == 0, r.stderr
    with open(tmp_path / "run.csv") as f:
        rows = list(csv.DictReader(f))
    x = reader.read(run / "controller.mcap")["/controller/axis/x"]
    assert len(rows) == len(x)
    assert [float(r["axis.x.error_counts"]) for r in rows] == x["error_counts"].tolist()


@pytest.mark.parametrize("command", [("export", "--format", "csv", "--out", "OUT.csv"),
                                     ("replay", "--rerun-save", "OUT.rrd")])
def test_bad_files_get_one_line(run, tmp_path, command):
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    text = tmp_path / "notes.mcap"
    text.write_text("not a recording\n")
    for path, needle in ((empty, "empty file"), (text, "not an MCAP file"),
                         (tmp_path / "missing", "no such file")):
        r = servohil(command[0], str(path), *(str(tmp_path / a) if a.startswith("OUT") else a
                                              for a in command[1:]))
        assert r.returncode == 2, r.stderr
        assert needle in r.stderr and len(r.stderr.strip().splitlines()) == 1
        assert "Traceback" not in r.stderr
    data = (run / "controller.mcap").read_bytes()
    with open(run / "controller.mcap", "rb") as f:  # cut inside the last chunk, as a kill
        last = max(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: last.chunk_start_offset + last.chunk_length // 2])
    r = servohil(command[0], str(cut), *(str(tmp_path / a) if a.startswith("OUT") else a
                                          for a in command[1:]))
    assert r.returncode == 0, r.stderr
    assert "unfinished" in r.stderr
    assert len(reader.read(cut)["/controller/axis/x"]) > 0
