"""Recordings of a run: every channel with a schema, the signals agree with the summary,
the frames of the two files match one for one, lockstep logs repeat, crash safety."""

from __future__ import annotations

import itertools
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros1.decoder import DecoderFactory
from support.cli import servohil

from servohil.protocol.bus import open_bus
from servohil.protocol.multicast import multicast_spec
from servohil.telemetry import reader

pytestmark = pytest.mark.subprocess

_runs = itertools.count()

CONTROLLER_CHANNELS = {
    "/can/tx": "servohil/CanFrame", "/can/rx": "servohil/CanFrame",
    "/controller/axis/x": "servohil/AxisCycle", "/controller/axis/y": "servohil/AxisCycle",
    "/controller/contour": "servohil/ContourCycle",
    "/controller/timing": "servohil/LoopTiming", "/controller/events": "servohil/Event"}
EMULATOR_CHANNELS = {
    "/can/tx": "servohil/CanFrame", "/can/rx": "servohil/CanFrame",
    "/emulator/truth/x": "servohil/AxisTruth", "/emulator/truth/y": "servohil/AxisTruth",
    "/emulator/effects/x": "servohil/EffectTorques_x", "/emulator/events": "servohil/Event"}




EFFECTS = """
[[axes.x.effects]]
type = "load_torque"
torque = 0.002

[[axes.x.effects]]
type = "cogging"
amplitude = [0.003]
harmonic = [6.0]
phase = [0.0]
"""


def _plant_with_effects(directory) -> str:
    """The shipped plant with a load and a cogging torque on X (ground truth per effect)."""
    from importlib import resources

    text = (resources.files("servohil") / "machines" / "plant.toml").read_text()
    path = directory / "plant_effects.toml"
    path.write_text(text + EFFECTS)
    return str(path)


def _lockstep_run(log_dir, duration="2") -> dict:
    r = servohil("run", "--clock", "lockstep", "--reference", "circle", "--duration", duration,
                 "--plant", _plant_with_effects(log_dir), "--log-dir", str(log_dir), "--json")
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    d = tmp_path_factory.mktemp("run")
    return d, _lockstep_run(d)


def test_run_prints_where_it_wrote(run):
    d, summary = run
    assert summary["log_dir"] == str(d)
    assert summary["recording"]["dropped"] == 0


@pytest.mark.parametrize("name, channels", [("controller.mcap", CONTROLLER_CHANNELS),
                                            ("emulator.mcap", EMULATOR_CHANNELS)])
def test_every_channel_has_a_schema_foxglove_decodes(run, name, channels):
    """mcap's own reader sees the channels; the ROS 1 decoder (Foxglove's) decodes them."""
    d, _ = run
    with open(d / name, "rb") as f:
        r = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = r.get_summary()
        topics = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
        for topic, schema_name in channels.items():
            assert topic in topics, topic
            s = topics[topic]
            assert (s.name, s.encoding) == (schema_name, "ros1msg") and s.data
            assert summary.statistics.channel_message_counts[
                next(c.id for c in summary.channels.values() if c.topic == topic)] > 0
        seen = {}
        for _schema, channel, _msg, decoded in r.iter_decoded_messages():
            seen.setdefault(channel.topic, decoded)
        assert set(channels) <= set(seen)
        metadata = {m.name for m in r.iter_metadata()}
    assert {"run", "machine", "summary", "recording"} <= metadata
    log = reader.read(d / name)
    assert log.finished and not log.truncated
    for topic in channels:  # our reader and the ROS 1 decoder agree on the first message
        first = seen[topic]
        row = log[topic].data[0]
        for field in log[topic].schema.fields:
            ours = row[field.name]
            theirs = getattr(first, field.name)
            if field.name == "data":
                assert list(ours) == list(theirs)
            elif isinstance(theirs, float) and np.isnan(theirs):
                assert np.isnan(ours)
            else:
                assert ours == theirs, (topic, field.name)


def test_signals_in_the_log_agree_with_the_printed_summary(run):
    d, summary = run
    log = reader.read(d / "controller.mcap")
    assert log.meta("summary", "axes") == summary["axes"]
    for axis in ("x", "y"):
        a = log[f"/controller/axis/{axis}"]
        assert len(a) == summary["timing"]["cycles"]
        assert (a["cycle"] == np.arange(len(a))).all()
        e = a["error_counts"][a["measured"]]
        assert float(np.sqrt(np.mean(e**2))) == summary["axes"][axis]["rms_error_counts"]
        assert float(np.max(np.abs(e))) == summary["axes"][axis]["max_error_counts"]
        assert np.allclose(a["reference_counts"] - a["position_counts"], a["error_counts"])
    c = log["/controller/contour"]["contour_um"]
    assert float(np.sqrt(np.mean(c**2))) == pytest.approx(summary["contour"]["rms_um"], rel=1e-12)
    # the emulator's truth: the encoder reading it sent is what the controller logged
    emu = reader.read(d / "emulator.mcap")
    truth, x = emu["/emulator/truth/x"], log["/controller/axis/x"]
    s0 = int(x["sync_index"][0])
    assert (truth["position_counts"][s0:s0 + len(x)] == x["position_counts"]).all()
    assert (truth.log_time[s0:s0 + len(x)] == x.log_time).all()  # one lockstep timeline


def _frames(ch) -> list[tuple[int, bytes]]:
    return [(int(i), bytes(d[:n])) for i, n, d in zip(ch["id"], ch["dlc"], ch["data"],
                                                       strict=True)]


def test_frames_match_one_for_one_between_the_two_logs(run):
    """Every frame the controller sent, the emulator logged as received, in order, and
    the other way round except the emulator's first boot-ups, sent before the controller
    was on the bus."""
    d, summary = run
    ctl, emu = reader.read(d / "controller.mcap"), reader.read(d / "emulator.mcap")
    sent, heard = _frames(ctl["/can/tx"]), _frames(emu["/can/rx"])
    assert sent == heard
    esent, cheard = _frames(emu["/can/tx"]), _frames(ctl["/can/rx"])
    extra = len(esent) - len(cheard)
    assert esent[extra:] == cheard
    boot_ups = {(0x701, b"\x00"), (0x702, b"\x00")}
    assert set(esent[:extra]) <= boot_ups, esent[:extra]
    print(f"controller->emulator {len(sent)} frames, all received; emulator->controller "
          f"{len(esent)} frames, {len(cheard)} received, {extra} not: the boot-ups sent "
          "before the controller opened the bus")
    assert summary["frames"]["controller"]["sent"]["sync"] == sum(
        1 for i, _ in sent if i == 0x080)


def test_lockstep_logs_repeat(run, tmp_path):
    """Same inputs, same log content; only wall-clock timings and heartbeats (sent on a
    wall-clock period, as CiA 301 wants) differ."""
    d, _ = run
    _lockstep_run(tmp_path)
    for name, topics in (("controller.mcap", ["/controller/axis/x", "/controller/axis/y",
                                              "/controller/contour"]),
                         ("emulator.mcap", ["/emulator/truth/x", "/emulator/truth/y",
                                            "/emulator/effects/x"])):
        a, b = reader.read(d / name), reader.read(tmp_path / name)
        for topic in topics:
            assert a[topic].data.tobytes() == b[topic].data.tobytes(), topic
        for topic in ("/can/tx", "/can/rx"):
            fa = [f for f in _frames(a[topic]) if f[0] & 0x780 != 0x700]
            fb = [f for f in _frames(b[topic]) if f[0] & 0x780 != 0x700]
            assert fa == fb, (name, topic)
        start = a.meta("run", "start_ns")
        cyc = a[topics[0]]
        assert cyc.log_time[0] >= start
        assert (np.diff(cyc.log_time) % 1_000_000 == 0).all()  # simulated ms steps


def _start(*args: str, session: bool = False) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "servohil", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=session)


def _wait_enabled(listener, cycles: int) -> None:
    seen, end = 0, time.monotonic() + 90
    while seen < cycles and time.monotonic() < end:
        msg = listener.recv(timeout=1.0)
        if msg is not None and msg.arbitration_id == 0x181 and msg.data[0] & 0x6F == 0x27:
            seen += 1
    assert seen >= cycles, "the run never got going"


def _pair(tmp_path, clock="realtime", emulator_session=False):
    """Listener, emulator, controller; ``emulator_session``: the emulator (and its writer
    process) in a process group of their own, to be killed together.  The controller waits
    for the drives' boot-up as long as a loaded machine may take to start the emulator."""
    spec = multicast_spec(f"test-rec-{os.getpid()}-{next(_runs)}")
    listener = open_bus(spec)
    emulator = _start("emulate", "--bus", spec, "--clock", clock, "--log-dir",
                      str(tmp_path), "--json", session=emulator_session)
    time.sleep(0.5)
    controller = _start("control", "--bus", spec, "--clock", clock, "--duration", "60",
                        "--boot-timeout", "60", "--log-dir", str(tmp_path), "--json")
    return listener, emulator, controller


def _end(listener, *procs):
    for p in procs:
        if p.poll() is None:
            p.kill()
        p.communicate()
    listener.shutdown()


@pytest.fixture(params=[0, os.cpu_count() or 2], ids=lambda n: f"{n}-hogs")
def cpu_hogs(request):
    """``n`` busy processes at normal priority beside the run: every core loaded.  Each in
    a session of its own, as other work on the machine is: where the kernel groups the
    scheduling by session (autogroup), hogs in the test's own session share the
    controller's group, which then went without a core for longer than the drives' 200 ms
    heartbeat watch at times (a fault, not what this test is about)."""
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"],
                             start_new_session=True)
            for _ in range(request.param)]
    yield request.param
    for h in hogs:
        h.kill()
        h.wait()


@pytest.mark.slow
def test_sigkill_leaves_a_log_readable_to_within_half_a_second(tmp_path, cpu_hogs):
    """SIGKILL the emulator together with its writer process (its process group), so
    nothing finishes the file; with a CPU hog on every core too, where a writer process
    at SCHED_IDLE would get no core (it is lifted while it falls behind).  Lockstep (a
    loaded machine cannot stall it into the SYNC watchdog's fault; the heartbeat watch is
    wall time all the same); a listener notes the wall time of every SYNC, so the loss is
    measured in wall time too.  The controller sees the drives fall silent and stops
    safely."""
    listener, emulator, controller = _pair(tmp_path, "lockstep", emulator_session=True)
    sync_wall: list[float] = []
    try:
        end = time.monotonic() + 180
        while len(sync_wall) < 4000 and time.monotonic() < end and controller.poll() is None:
            msg = listener.recv(timeout=1.0)
            if msg is not None and msg.arbitration_id == 0x080:
                sync_wall.append(time.time())
        if controller.poll() is not None:  # not what this test is about: say what it was
            raise AssertionError("the controller stopped before 4000 SYNCs: "
                                 + controller.communicate()[1].strip())
        assert len(sync_wall) >= 4000, "the run never got going"
        os.killpg(emulator.pid, signal.SIGKILL)
        killed_at = time.time()
        emulator.wait()
        out, err = controller.communicate(timeout=60)
        assert controller.returncode not in (0, None), err
    finally:
        _end(listener, controller, emulator)
    assert reader.read(tmp_path / "controller.mcap").finished  # stopped safely: finished
    path = tmp_path / "emulator.mcap"
    with open(path, "rb") as f, pytest.raises(Exception):  # noqa: B017 - mcap's own fails
        make_reader(f).get_summary()
    log = reader.read(path)
    assert not log.finished
    truth = log["/emulator/truth/x"]
    syncs_logged = int((log["/can/rx"]["id"] == 0x080).sum())
    # the last SYNC readable in the file, as the listener heard it: nothing readable means
    # everything since the first SYNC was lost
    last_kept = sync_wall[syncs_logged - 1] if syncs_logged else sync_wall[0]
    lost_s = killed_at - last_kept
    try:
        rec = json.loads(out)["recording"]
    except (ValueError, KeyError, TypeError):
        rec = {}
    print(f"SIGKILL with {cpu_hogs} CPU hogs: {len(truth)} cycles and {syncs_logged} SYNCs "
          f"readable; the last {lost_s:.3f} s before the kill lost; the controller's writer "
          f"lifted {rec.get('writer_boosts', '?')} times, at most "
          f"{rec.get('writer_behind_max_s', '?')} s behind")
    assert syncs_logged >= 1000 and len(truth) >= 1000
    assert lost_s <= 0.5
    r = servohil("recover", str(path), "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["files"][0]["was_finished"] is False
    assert (tmp_path / "emulator.mcap.unfinished").exists()
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
        assert summary.statistics.message_count == sum(len(c) for c in log.channels.values())
    fixed = reader.read(path)
    assert fixed.finished and len(fixed["/emulator/truth/x"]) == len(truth)


def test_sigint_finalises_the_log(tmp_path):
    listener, emulator, controller = _pair(tmp_path, "lockstep")
    try:
        _wait_enabled(listener, 500)
        controller.send_signal(signal.SIGINT)
        out, err = controller.communicate(timeout=60)
        assert controller.returncode == 130, err
        emulator.send_signal(signal.SIGTERM)
        emulator.communicate(timeout=30)
    finally:
        _end(listener, controller, emulator)
    log = reader.read(tmp_path / "controller.mcap")
    assert log.finished
    assert log.meta("summary", "stop_reason") == "interrupted by SIGINT"
    events = log["/controller/events"].data
    assert events[-1]["name"] == "stop" and "SIGINT" in events[-1]["detail"]
    assert json.loads(out)["recording"]["dropped"] == 0


def test_a_writer_that_falls_behind_is_flagged_until_it_catches_up(tmp_path):
    """`Recorder.lags`, which makes lockstep loops block instead of polling so that their
    SCHED_IDLE writer gets a core: set while the writer process is held (SIGSTOP) and
    batches pile up, clear once it has read them; nothing is lost."""
    from servohil.telemetry import schemas
    from servohil.telemetry.writer import LAG_BYTES, Recorder

    rec = Recorder(str(tmp_path / "lag.mcap"), "servohil test")
    cid = rec.channel("/controller/events", schemas.EVENT)
    rec.start()
    count = 4 * LAG_BYTES // 200
    os.kill(rec._pid, signal.SIGSTOP)
    try:
        for i in range(count):  # distinct payloads: pickle stores a repeated one once
            rec.put((cid, i, i, schemas.EVENT.encode(1, "lag", f"{i:0200d}")))
        rec.send()
        assert rec.lags
    finally:
        os.kill(rec._pid, signal.SIGCONT)
    deadline = time.monotonic() + 60
    while rec.lags and time.monotonic() < deadline:
        time.sleep(0.05)
        rec.send()  # what is left goes to the pipe; the flag is taken afresh
    assert not rec.lags
    stats = rec.close()
    assert stats["dropped"] == 0 and stats["messages"] == count


def test_a_closing_recorder_finishes_its_file_while_the_machine_is_busy(tmp_path):
    """The writer runs at SCHED_IDLE while the loop runs, so it gets no core while other
    work keeps both busy; `close` lifts it to the normal policy, or the file would wait
    for the other work to end (a lockstep run's emulator, under two CPU hogs, did not
    finish within the 10 s `servohil run` gives it)."""
    from servohil.telemetry import schemas
    from servohil.telemetry.writer import Recorder

    rec = Recorder(str(tmp_path / "busy.mcap"), "servohil test")
    cid = rec.channel("/controller/events", schemas.EVENT)
    rec.start()
    deadline = time.monotonic() + 30
    while os.sched_getscheduler(rec._pid) != os.SCHED_IDLE and time.monotonic() < deadline:
        time.sleep(0.01)  # the writer sets its own policy first thing: let it
    assert os.sched_getscheduler(rec._pid) == os.SCHED_IDLE
    count = 200_000  # ~0.5 s of the writer's CPU: at SCHED_IDLE's weight, minutes
    os.kill(rec._pid, signal.SIGSTOP)  # a backlog for the writer to work off while busy
    for i in range(count):
        rec.put((cid, i, i, schemas.EVENT.encode(1, "busy", f"{i:0100d}")))
    rec.send()
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"])
            for _ in range(os.cpu_count() or 2)]
    try:
        os.kill(rec._pid, signal.SIGCONT)
        stats = rec.close()
    finally:
        for h in hogs:
            h.kill()
            h.wait()
    assert stats["errors"] == [] and stats["messages"] == count
    assert reader.read(tmp_path / "busy.mcap").finished


class _Translator:
    """A stateful translation as the loops' logs have: an `update`d scale, a count."""

    def __init__(self) -> None:
        self.scale = 1
        self.seen = 0

    def translate(self, item: tuple):
        from servohil.telemetry import schemas

        if item[1] == "bad":
            raise ValueError("a bad item")
        self.seen += 1
        n = item[1] * self.scale
        return [(item[0], n, n + 1, schemas.EVENT.encode(1, "e", str(n)))] * (1 + n % 2)


@pytest.mark.parametrize("polls", [0, 1, 3])
def test_a_recording_translated_in_the_loop_is_the_one_its_writer_process_makes(
        tmp_path, polls, monkeypatch):
    """``encode_here`` (lockstep: the loop translates while it polls, `idle`): the same
    messages in the same order with the same sequence numbers, `update`s taking effect
    where they were made, metadata, a bad item counted, the translator's counts; every
    kick sends, leaving the last few items `idle` had not reached for later batches.
    Items `append`ed (the frames' hook) go with those put, across every send."""
    from servohil.telemetry import schemas, writer
    from servohil.telemetry.writer import Recorder

    monkeypatch.setattr(writer, "KICK_PERIOD_S", 0.0)

    files = {}
    for here in (False, True):
        t = _Translator()
        path = tmp_path / f"{here}.mcap"
        rec = Recorder(str(path), "servohil test", t.translate, encode_here=here,
                       counts=lambda t=t: {"seen": t.seen})
        cid = rec.channel("/controller/events", schemas.EVENT)
        rec.start()
        left = []  # items put and not yet translated as a kick sent
        for i in range(3000):  # every other item appended without put's checks
            (rec.append if i % 2 else rec.put)((cid, "bad") if i == 700 else (cid, i))
            if i == 1000:
                rec.update(scale=3)
                rec.metadata("middle", {"at": i})
            for _ in range(polls * (i % 3)):
                rec.idle()
            if i % 50 == 0:
                rec.kick()
                left.append(len(rec._items))
        if here:
            assert 0 < max(left) <= writer.KICK_LEAVES
        stats = rec.close({"done": True})
        assert stats["dropped"] == 0 and stats["seen"] == 2999, stats
        assert stats["errors"] == ["ValueError: a bad item"], stats
        with open(path, "rb") as f:
            r = make_reader(f)
            files[here] = ([(m.channel_id, m.log_time, m.publish_time, m.sequence, m.data)
                            for _, _, m in r.iter_messages(log_time_order=False)],
                           {m.name: dict(m.metadata) for m in r.iter_metadata()})
    assert files[True][0] == files[False][0]
    assert len(files[True][0]) == stats["messages"]
    assert files[True][1] == files[False][1]
    assert json.loads(files[True][1]["recording"]["seen"]) == 2999


def test_items_only_appended_are_sent_by_idle_once_old(tmp_path, monkeypatch):
    """A phase where the loop only appends (frames, no put, no kick) and polls: `idle`
    translates them and sends the batch once it is `BATCH_AGE_S` old."""
    from servohil.telemetry import schemas, writer
    from servohil.telemetry.writer import Recorder

    monkeypatch.setattr(writer, "BATCH_AGE_S", 1e9)  # not old yet, however slow the host
    rec = Recorder(str(tmp_path / "a.mcap"), "servohil test", _Translator().translate,
                   encode_here=True)
    cid = rec.channel("/controller/events", schemas.EVENT)
    rec.start()
    for i in range(10):
        rec.append((cid, i))
    while rec.idle():
        pass
    assert rec._records.n > 0 and not rec._waiting  # translated, not yet old: kept
    monkeypatch.setattr(writer, "BATCH_AGE_S", 0.0)
    assert not rec.idle()
    assert rec._records.n == 0 and len(rec._waiting) == 1  # sent
    for i in range(10, 40):  # idle falling behind: still sent once old, all but the last few
        rec.append((cid, i))
    rec.idle()
    assert len(rec._waiting) == 2 and len(rec._items) <= writer.KICK_LEAVES
    assert rec.close(None)["messages"] == 60


def test_an_xy_log_of_no_cycles_opens(tmp_path):
    """A reference of no samples (`--duration` under one period): the contour path is
    empty and the log still opens and closes."""
    import argparse

    from servohil.plant import machine
    from servohil.telemetry.common import TimeBase
    from servohil.telemetry.controller_log import ControllerLog

    for n in (0, 1):
        log = ControllerLog(str(tmp_path / f"c{n}.mcap"), "r", argparse.Namespace(),
                            machine.load("model"), ["x", "y"], np.zeros((n, 2)),
                            TimeBase(True, 1e-3))
        assert log.close(None)["dropped"] == 0


def test_a_block_packs_the_bytes_of_its_messages_one_by_one():
    """`Messages.add_block` (numpy, for a contour batch) against `add` of each message:
    the same records, counts, time range and sequence numbers, also where they wrap."""
    from servohil.telemetry import schemas
    from servohil.telemetry.mcap_file import Block, Messages

    rng = np.random.default_rng(5)
    n = 37
    payloads = np.empty(n, schemas.CONTOUR.dtype)
    payloads["cycle"] = rng.integers(0, 2**32, n)
    payloads["contour_um"] = rng.normal(size=n)
    payloads["contour_counts"] = np.where(rng.random(n) < 0.2, np.nan, rng.normal(size=n))
    log_times = 1_700_000_000_000_000_000 + rng.permutation(n).astype(np.int64) * 1_000_000
    for first in (5, 2**32 - 10):
        one, block = Messages(), Messages()
        one.add(2, 99, b"\x01\x02", 98, 4)
        block.add(2, 99, b"\x01\x02", 98, 4)
        pack = schemas.CONTOUR.struct.pack
        for i in range(n):
            one.add(7, int(log_times[i]), pack(*payloads[i].tolist()), int(log_times[i]),
                    (first + i) & 0xFFFFFFFF)
        block.add_block(Block(7, log_times, payloads), first)
        assert bytes(block.data) == bytes(one.data)
        assert (block.counts, block.n, block.t_start, block.t_end) == (
            one.counts, one.n, one.t_start, one.t_end)


def test_messages_added_by_the_loop_come_after_the_items_put_before_them(tmp_path):
    """`Recorder.add` (the emulator packs its own messages) keeps the order of the loop's
    calls with `put` items, whatever `idle` had translated: sequence numbers are file
    order, and a kick in between loses nothing."""
    from servohil.telemetry import schemas
    from servohil.telemetry.writer import Recorder

    t = _Translator()
    path = tmp_path / "added.mcap"
    rec = Recorder(str(path), "servohil test", t.translate, encode_here=True)
    cid = rec.channel("/controller/events", schemas.EVENT)
    rec.start()
    expected = []
    for i in range(600):
        rec.put((cid, 2 * i))  # an even n: one message each
        expected.append(("e", str(2 * i)))
        if i % 3 == 0:
            rec.idle()
        rec.add(cid, 5, schemas.EVENT.encode(2, "added", str(i)), 5)
        expected.append(("added", str(i)))
        if i % 50 == 0:
            rec.kick()
    stats = rec.close(None)
    assert stats["dropped"] == 0 and stats["messages"] == len(expected), stats
    with open(path, "rb") as f:
        got = [(m.sequence, schemas.EVENT.decode(m.data))
               for _, _, m in make_reader(f).iter_messages(log_time_order=False)]
    assert [s for s, _ in got] == list(range(len(expected)))
    assert [(d["name"], d["detail"]) for _, d in got] == expected


def test_the_versions_a_recording_notes_are_the_installed_distributions():
    """A loaded module's ``__version__`` stands in for its distribution's lookup."""
    from importlib import metadata

    import can  # noqa: F401 - loaded, as in a recording process
    import numpy  # noqa: F401

    from servohil.telemetry.common import PACKAGES, versions

    got = versions()
    for name in PACKAGES:
        try:
            assert got[name] == metadata.version(name), name
        except metadata.PackageNotFoundError:
            assert got[name] == "not installed"


def test_what_the_translator_holds_back_is_written_when_the_recording_process_dies(
        tmp_path):
    """A translator that batches (the controller's cycles) gives up what it holds at its
    ``end_item``: put by `close`, and taken by the writer process itself when the process
    that recorded died without closing (the log then ends "abandoned", nothing held lost)."""
    from servohil.telemetry import schemas
    from servohil.telemetry.writer import Recorder

    path = tmp_path / "held.mcap"
    pid = os.fork()
    if pid == 0:  # the recording process: puts 50 items, sends them, dies
        code = 1
        try:
            held: list[int] = []
            cid = [0]

            def translate(item):
                if item[0] == "end":
                    out = [(cid[0], n, n, schemas.EVENT.encode(1, "held", str(n))) for n in held]
                    held.clear()
                    return out
                held.append(item[1])
                return []

            rec = Recorder(str(path), "servohil test", translate, end_item=("end",))
            cid[0] = rec.channel("/controller/events", schemas.EVENT)
            rec.start()
            for i in range(50):
                rec.put(("cycle", i))
            rec.send()
            code = 0
        finally:
            os._exit(code)
    assert os.waitpid(pid, 0)[1] == 0
    end = time.monotonic() + 60
    log = None
    while time.monotonic() < end:  # the writer process (its child) finishes the file
        try:
            log = reader.read(path)
            if log.finished:
                break
        except reader.LogError:
            pass
        time.sleep(0.1)
    assert log is not None and log.finished
    assert log.meta("recording", "ended") == "abandoned"
    assert [d["detail"] for d in log["/controller/events"].data] == [str(n) for n in range(50)]


def test_cycles_translated_in_batches_are_those_translated_one_at_a_time(monkeypatch):
    """`ControllerLog` packs its cycles in batches of `CYCLE_BATCH` by numpy: the same
    messages, per channel, as batches of one, across batch ends, bridged cycles, a cycle
    past the reference's end and scaling set by `update` in the middle; and the same
    whether the batch reads the loop's record (lockstep) or the rows' values copied for a
    writer process."""
    import argparse

    from servohil.controller.record import Record
    from servohil.plant import machine
    from servohil.telemetry import controller_log
    from servohil.telemetry.common import TimeBase
    from servohil.telemetry.mcap_file import Messages

    rng = np.random.default_rng(3)
    n = 1130
    ref = rng.normal(size=(n - 5, 2))
    rec = Record(n=n, axes=("x", "y"))
    current = Record(n=n, axes=("x", "y"), kept=1)  # for a writer process: copied at once
    copied = []
    for k in range(n):
        for r in (rec, current):
            r.syncs[k % r.kept] = k + 7
        t = 100.0 + k * 1e-3 + rng.random() * 1e-5, 100.0 + k * 1e-3, rng.random() * 1e-4
        axes = [(rng.random() < 0.05, rng.integers(-3000, 3000), rng.normal(size=5),
                 rng.integers(-2**30, 2**30), rng.integers(0, 2**16)) for _ in range(2)]
        for r in (rec, current):
            r.sync_time[k], r.scheduled[k], r.compute_s[k] = t
            for i, (bridged, permille, out, counts, sw) in enumerate(axes):
                r.bridged[k, i], r.command_permille[k, i] = bridged, permille
                r.law_out[k % r.kept, i] = out
                if not bridged:  # the loop writes no position of a bridged cycle
                    r.counts[k, i], r.statusword[k, i] = counts, sw
        copied.append(("cycle", k, *controller_log._row(current, k)))
    assert rec.bridged.any()
    forms = {"record": [("cycle", k, rec) for k in range(n)], "copied": copied}
    model = machine.load("model")
    time_bases = {lockstep: TimeBase(lockstep, 1e-3, start_ns=1_700_000_000_000_000_000)
                  for lockstep in (False, True)}
    got = {}
    batches = (1, controller_log.CYCLE_BATCH, controller_log.CYCLE_BATCH_HERE)
    for batch in batches:
        monkeypatch.setattr(controller_log, "CYCLE_BATCH", batch)
        monkeypatch.setattr(controller_log, "CYCLE_BATCH_HERE", batch)
        for form, items in forms.items():
            for lockstep in (False, True):
                log = controller_log.ControllerLog(os.devnull, "r", argparse.Namespace(), model,
                                                   ["x", "y"], ref, time_bases[lockstep])
                msgs = Messages()
                for k, item in enumerate(items):
                    if k == 250:  # what `drives` sends through `update`
                        log.rec._set({"cpr": [-250_000, 131_072], "quantum": [0.00064, -0.001]})
                    msgs.add_all(log._translate(item), 0)
                msgs.add_all(log._translate(("end",)), 0)
                log.close(None)
                got[batch, form, lockstep] = _per_channel(bytes(msgs.data))
    for lockstep in (False, True):
        one = got[1, "copied", lockstep]
        for batch in batches:
            for form in forms:
                assert got[batch, form, lockstep] == one
        assert sorted(len(v) for v in one.values()) == [n] * 4


def _per_channel(records: bytes) -> dict[int, list[tuple[int, int, bytes]]]:
    """Message records (as `Messages` packs them) by channel: (log, publish time, data)."""
    import struct

    out: dict[int, list] = {}
    i = 0
    while i < len(records):
        _op, length, channel, _seq, log_time, publish_time = struct.unpack_from(
            "<BQHIQQ", records, i)
        data = records[i + 31:i + 9 + length]
        out.setdefault(channel, []).append((log_time, publish_time, data))
        i += 9 + length
    return out


def test_a_frame_translates_alike_as_the_message_and_as_its_record():
    """The controller log takes a frame as the can.Message itself (lockstep, translated in
    the loop's process) or as its `FrameRecord` (sent to a writer process): the same
    messages and derived events either way, for TPDOs that change the state and those
    that do not, NMT, heartbeats, EMCY, a short TPDO, echoes and odd frames."""
    import argparse

    import can

    from servohil.plant import machine
    from servohil.protocol import frames
    from servohil.protocol.od import OdValues, load_od
    from servohil.protocol.pdo import TPDO1, PdoLayout
    from servohil.telemetry import schemas
    from servohil.telemetry.common import TimeBase, frame_record
    from servohil.telemetry.controller_log import ControllerLog

    layout = PdoLayout.from_values(OdValues(load_od(), node_id=1), TPDO1)

    def tpdo(sw: int, pos: int) -> can.Message:
        return can.Message(arbitration_id=layout.cob_id, is_extended_id=False,
                           data=sw.to_bytes(2, "little") + pos.to_bytes(4, "little", signed=True)
                           + bytes(2), timestamp=1_797_000_000.5)

    sent = [("rx", tpdo(0x0250, 5)), ("rx", tpdo(0x0250, 6)), ("rx", tpdo(0x0237, 7)),
            ("rx", tpdo(0x0237, 8)), ("tx", frames.encode_nmt(frames.NmtCommand.START, 0)),
            ("tx", frames.encode_sync()), ("rx", frames.encode_heartbeat(1, frames.NmtState(5))),
            ("rx", can.Message(arbitration_id=0x081, is_extended_id=False,
                               data=bytes([0x10, 0x82, 1, 0, 0, 0, 0, 0]))),
            ("rx", can.Message(arbitration_id=layout.cob_id, is_extended_id=False,
                               data=bytes(3))),
            ("rx", can.Message(arbitration_id=0x201, is_extended_id=False, data=bytes(4))),
            ("rx", can.Message(arbitration_id=0x1234567, is_extended_id=True,
                               data=bytes(range(8)))),
            ("rx", can.Message(arbitration_id=layout.cob_id, is_extended_id=False,
                               is_remote_frame=True, dlc=8))]
    model = machine.load("model")
    tb = TimeBase(False, 1e-3)
    got = []
    for as_record in (False, True):
        log = ControllerLog(os.devnull, "r", argparse.Namespace(), model, ["x", "y"],
                            np.zeros((10, 2)), tb)
        log.rec._set({"tpdo": {layout.cob_id: (1, layout)}, "echo_ids": frozenset({0x201})})
        out = []
        for i, (direction, m) in enumerate(sent):
            frame = frame_record(m) if as_record else m
            out.append(list(log._translate((direction, 1.0 + i * 1e-3, i, frame))))
        got.append((out, log.echoes))
        log.close(None)
    assert got[0] == got[1]
    events = [schemas.EVENT.decode(m[3]) for ms in got[0][0] for m in ms[1:]]
    assert [(e["name"], e["detail"]) for e in events] == [
        ("cia402", "? -> Switch On Disabled"), ("cia402", "Switch On Disabled -> "
                                                          "Operation Enabled"),
        ("nmt_command", "start"), ("nmt", "? -> operational"), ("emcy", "0x8210")]
    assert got[0][1] == 1  # the echo
