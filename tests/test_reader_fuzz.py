"""Property-based tests of the MCAP reader and of the commands that open a log with it.

Whatever the bytes (random, a real log cut short, bytes flipped, garbage appended,
another program's MCAP), `reader.read` returns a `Log` or raises `LogError` (a
ServohilError: one line on the command line), and `servohil export` / `replay` end in
exit 0 or a one-line error, never a traceback.  A log cut short keeps every chunk
that is whole before the cut (counted independently, with mcap's own parser).
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.records import Channel, Chunk, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from servohil.commands import cli
from servohil.telemetry import reader
from servohil.telemetry.mcap_file import McapFile
from servohil.telemetry.reader import MAGIC, LogError

pytestmark = pytest.mark.subprocess

FUZZ = settings(max_examples=40, deadline=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture])
CHUNK_MESSAGES = 150  # per chunk of the uncompressed copy: a few dozen chunks
OURS = ["controller", "emulator", "plain"]  # the project's own logs
ANY = [*OURS, "foreign", "unchunked"]


class _Files(dict):
    """name -> bytes, with a short repr (hypothesis prints the fixtures of a failure)."""

    def __repr__(self) -> str:
        return f"<logs {', '.join(f'{k}: {len(v)} B' for k, v in self.items())}>"


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> dict[str, bytes]:
    """A real run's two logs (lockstep, zstd chunks), an uncompressed copy of the
    controller's (as a realtime run writes them) and another program's MCAP."""
    d = tmp_path_factory.mktemp("fuzz-run")
    r = subprocess.run([sys.executable, "-m", "servohil", "run", "--clock", "lockstep",
                        "--reference", "circle", "--duration", "0.3", "--log-dir", str(d),
                        "--json"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    out = _Files({"controller": (d / "controller.mcap").read_bytes(),
                  "emulator": (d / "emulator.mcap").read_bytes()})
    _uncompressed_copy(d / "controller.mcap", d / "plain.mcap")
    out["plain"] = (d / "plain.mcap").read_bytes()
    _foreign(d / "foreign.mcap")
    out["foreign"] = (d / "foreign.mcap").read_bytes()
    _foreign(d / "unchunked.mcap", chunked=False)
    out["unchunked"] = (d / "unchunked.mcap").read_bytes()
    return out


def _uncompressed_copy(src: Path, dst: Path) -> None:
    """``src`` rewritten by the project's writer with uncompressed, smaller chunks."""
    schemas, channels = {}, {}
    with open(src, "rb") as f:
        records = list(StreamReader(f).records)
    with open(dst, "wb") as f:
        out = McapFile(f, "fuzz copy", compress=False)
        n = 0
        for rec in records:
            if isinstance(rec, Schema) and rec.id not in schemas:
                schemas[rec.id] = out.register_schema(rec.name, rec.encoding, rec.data)
            elif isinstance(rec, Channel) and rec.id not in channels:
                channels[rec.id] = out.register_channel(rec.topic, rec.message_encoding,
                                                        schemas[rec.schema_id])
            elif isinstance(rec, Message):
                out.add_message(channels[rec.channel_id], rec.log_time, rec.data,
                                rec.publish_time, rec.sequence)
                n += 1
                if n % CHUNK_MESSAGES == 0:
                    out.flush()
            elif isinstance(rec, Metadata):
                out.add_metadata(rec.name, dict(rec.metadata))
        out.finish()


def _foreign(path: Path, chunked: bool = True) -> None:
    """Another program's MCAP: JSON channels (an unknown topic, and /can/tx), a ros1msg
    /controller/axis/x of another layout, a schema numpy refuses, and messages that do
    not fit their schema; in lz4 chunks, or not chunked at all."""
    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.LZ4, use_chunking=chunked)
        w.start(profile="", library="another program")
        js = w.register_schema("Thing", "jsonschema", b'{"type": "object"}')
        weird = w.register_channel("/weird/topic", "json", js)
        can = w.register_channel("/can/tx", "json", js)
        axis = w.register_channel("/controller/axis/x", "ros1", w.register_schema(
            "other/Axis", "ros1msg", b"uint32 cycle\nfloat64 position\n"))
        dup = w.register_channel("/dup", "ros1", w.register_schema(
            "other/Dup", "ros1msg", b"uint8 a\nuint8 a\n"))
        text = w.register_channel("/text", "ros1", w.register_schema(
            "other/Text", "ros1msg", b"string s\nint32[] v\n"))
        for i in range(50):
            w.add_message(weird, i, json.dumps({"i": i}).encode(), i)
            w.add_message(can, i, json.dumps({"id": 0x181, "data": [i]}).encode(), i)
            w.add_message(axis, i, bytes(12) if i % 7 else b"\x00", i)  # some too short
            w.add_message(dup, i, b"\x01\x02", i)
            w.add_message(text, i, b"\x02\x00\x00\x00hi\xff\xff\xff\xff" if i % 5 == 0
                          else b"\x02\x00\x00\x00hi\x01\x00\x00\x00\x07\x00\x00\x00", i)
        w.finish()


def _read(tmp_path: Path, data: bytes) -> reader.Log | None:
    """``data`` through the reader: a Log, or None after a LogError; nothing else."""
    path = tmp_path / "case.mcap"
    path.write_bytes(data)
    try:
        log = reader.read(path)
    except LogError as exc:
        assert "\n" not in str(exc)
        return None
    assert all("\n" not in p for p in log.problems)
    for ch in log.channels.values():  # every channel is whole: times, data, fields
        assert len(ch.log_time) == len(ch.publish_time) == len(ch.data)
        for f in ch.schema.fields:
            assert len(ch[f.name]) == len(ch)
    return log


def _chunk_counts(data: bytes) -> list[tuple[int, Counter]]:
    """(end offset, messages per topic) of each chunk, by mcap's own parser."""
    import io

    out, topics = [], {}
    stream = io.BytesIO(data)
    for rec in StreamReader(stream, emit_chunks=True).records:
        if isinstance(rec, Channel):
            topics[rec.id] = rec.topic
        if isinstance(rec, Chunk):
            count: Counter = Counter()
            for r in breakup_chunk(rec):
                if isinstance(r, Channel):
                    topics[r.id] = r.topic
                elif isinstance(r, Message):
                    count[topics[r.channel_id]] += 1
            out.append((stream.tell(), count))
    return out


@FUZZ
@given(data=st.binary(max_size=4096), magic=st.booleans())
def test_random_bytes(tmp_path, data, magic):
    _read(tmp_path, (MAGIC if magic else b"") + data)


@FUZZ
@given(st.data())
def test_a_log_cut_anywhere_yields_every_whole_chunk(tmp_path, logs, data):
    name = data.draw(st.sampled_from(OURS))
    full = logs[name]
    cut = data.draw(st.integers(0, len(full)))
    log = _read(tmp_path, full[:cut])
    if cut < len(MAGIC):
        assert log is None  # empty, or no magic
        return
    assert log is not None
    whole: Counter = Counter()
    for end, count in _chunk_counts(full):
        if end <= cut:
            whole += count
    complete = reader.read(_write(tmp_path / "full.mcap", full))
    for topic, n in whole.items():
        if reader.our_schema(topic) is None and not topic.startswith("/emulator/effects/"):
            continue
        got = log[topic]
        assert len(got) >= n, f"{name} cut at {cut}: {topic} {len(got)} < {n}"
        assert set(got.sequence.tolist()) <= set(complete[topic].sequence.tolist())
    assert log.finished == (cut >= len(full) - len(MAGIC))  # the footer is whole
    assert not (log.finished and log.truncated)


def _write(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


@FUZZ
@given(st.data())
def test_a_log_with_bytes_flipped(tmp_path, logs, data):
    full = bytearray(logs[data.draw(st.sampled_from(ANY))])
    for _ in range(data.draw(st.integers(1, 8))):
        full[data.draw(st.integers(0, len(full) - 1))] = data.draw(st.integers(0, 255))
    _read(tmp_path, bytes(full))


@FUZZ
@given(st.data())
def test_a_log_with_a_run_of_random_bytes(tmp_path, logs, data):
    """Random bytes over a stretch: record lengths, opcodes, chunk headers, schema text."""
    full = bytearray(logs[data.draw(st.sampled_from(ANY))])
    start = data.draw(st.integers(len(MAGIC), len(full) - 1))
    junk = data.draw(st.binary(min_size=1, max_size=64))
    full[start:start + len(junk)] = junk
    _read(tmp_path, bytes(full))


@FUZZ
@given(st.data())
def test_garbage_after_a_finished_log_changes_nothing(tmp_path, logs, data):
    name = data.draw(st.sampled_from(OURS))
    full = logs[name]
    log = _read(tmp_path, full + data.draw(st.binary(min_size=1, max_size=256)))
    complete = reader.read(_write(tmp_path / "full.mcap", full))
    assert log is not None and log.finished and not log.truncated
    assert {t: len(c) for t, c in log.channels.items()} == \
        {t: len(c) for t, c in complete.channels.items()}


@pytest.mark.parametrize("name", ["foreign", "unchunked"])
def test_another_programs_mcap(tmp_path, logs, name):
    log = _read(tmp_path, logs[name])
    assert log is not None and log.finished and log.library == "another program"
    assert set(log.channels) == {"/text"}  # the rest is not ros1msg, or not ours
    assert len(log["/text"]) == 40  # every fifth message does not fit; left out
    with pytest.raises(LogError, match="no field 'nope'"):
        log["/text"]["nope"]
    text = "\n".join(log.problems)
    for needle in ("/weird/topic: schema encoding not read here",
                   "/can/tx: schema encoding not read here",
                   "/controller/axis/x: schema other/Axis lacks",
                   "/dup: schema other/Dup: ValueError: field 'a' occurs more than once",
                   "/text: 10 message(s) that do not fit schema other/Text"):
        assert needle in text, text


COMMANDS = [("export", "--format", "csv", "--out", "OUT"),
            ("export", "--format", "candump", "--out", "OUT"),
            ("replay", "--through-model", "model", "--horizon", "5")]


def _command(tmp_path: Path, data: bytes, command: tuple[str, ...], capsys) -> str:
    """One command on ``data``: exit 0, or 2 with a one-line error; never an exception.
    Returns what it wrote on stderr."""
    path = _write(tmp_path / "case.mcap", data)
    argv = [command[0], str(path), *(str(tmp_path / "out") if a == "OUT" else a
                                     for a in command[1:])]
    capsys.readouterr()
    rc = cli.main(argv)
    err = capsys.readouterr().err
    assert rc in (0, 2), err
    if rc == 2:
        assert len(err.strip().splitlines()) == 1 and err.startswith("servohil: error: ")
    return err


@pytest.mark.parametrize("name", ["foreign", "unchunked"])
@pytest.mark.parametrize("command", COMMANDS)
def test_commands_on_another_programs_mcap(tmp_path, logs, command, name, capsys):
    _command(tmp_path, logs[name], command, capsys)


def _chunk_spans(data: bytes) -> list[tuple[int, int]]:
    """(start, end) of every top-level chunk record (opcode 0x06) in ``data``."""
    spans, pos = [], len(MAGIC)
    while pos + 9 <= len(data):
        length = int.from_bytes(data[pos + 1:pos + 9], "little")
        if data[pos] == 0x06:
            spans.append((pos, pos + 9 + length))
        pos += 9 + length
    return spans


@settings(max_examples=15, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.data())
def test_commands_on_a_damaged_log(tmp_path, logs, capsys, data):
    """Cut, appended to, or damaged inside its chunks (which carry a CRC; metadata
    records have none: see the next test)."""
    full = bytearray(logs[data.draw(st.sampled_from(["controller", "plain"]))])
    how = data.draw(st.sampled_from(["cut", "flip", "append"]))
    if how == "cut":
        full = full[:data.draw(st.integers(0, len(full)))]
    elif how == "flip":
        spans = _chunk_spans(bytes(full))
        for _ in range(data.draw(st.integers(1, 8))):
            start, end = data.draw(st.sampled_from(spans))
            full[data.draw(st.integers(start, end - 1))] = data.draw(st.integers(0, 255))
    else:
        full += data.draw(st.binary(min_size=1, max_size=64))
    _command(tmp_path, bytes(full), data.draw(st.sampled_from(COMMANDS)), capsys)


@pytest.mark.parametrize("command", [COMMANDS[2], ("diagnose", "--model", "model")])
def test_a_log_whose_metadata_is_not_ours(tmp_path, logs, capsys, command):
    """run.period_ns that is not a number: one line naming it, exit 2."""
    data = logs["controller"]
    i = data.index(b"period_ns") + len(b"period_ns") + 4
    err = _command(tmp_path, data[:i] + b"10x0000" + data[i + 7:], command, capsys)
    assert "period_ns" in err
