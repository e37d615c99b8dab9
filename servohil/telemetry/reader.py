"""Read a recording into numpy arrays, one structured array per channel.

Finished and unfinished files alike: the top-level records come from mcap's
`StreamReader` (the engine of its `NonSeekingReader`, which needs no summary or
footer) with chunks handed over raw; a numba kernel walks each decompressed chunk's
records, and every fixed-layout channel is gathered into a numpy structured array in
one step.  A file cut short (SIGKILL) yields every whole chunk before the cut and is
marked ``truncated``.  `make_reader` is not used: on an unfinished file it looks for a
footer and fails with a misleading record-length error.

Another program's file, or a damaged one, reads as far as it can and never raises
anything but `LogError`: a channel whose schema is not ros1msg or does not parse is
left out; so is one on a servohil topic (`OUR_TOPICS`) whose schema lacks a field
servohil writes there or gives it another type, so that the commands never meet a
channel without the fields they read; a chunk whose CRC does not match is left out; a
message that does not fit its schema is dropped and counted; the first record that
does not parse ends the reading (``truncated``).  Each is named in `Log.problems`.
"""

from __future__ import annotations

import json
import math
import os
import struct
import zlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import zstandard
from mcap.records import Channel as McapChannel
from mcap.records import Chunk, Footer, Message, Metadata
from mcap.records import Header as McapHeader
from mcap.records import Schema as McapSchema
from mcap.stream_reader import StreamReader

from servohil.errors import ServohilError
from servohil.numba_start import njit
from servohil.telemetry import schemas as our
from servohil.telemetry.mcap_file import MAGIC
from servohil.telemetry.run_dir import CONTROLLER_FILE, EMULATOR_FILE
from servohil.telemetry.schemas import MsgSchema, parse

OP_SCHEMA, OP_CHANNEL, OP_MESSAGE = 0x03, 0x04, 0x05
OUR_TOPICS: tuple[tuple[str, MsgSchema], ...] = (
    ("/can/tx", our.CAN_FRAME), ("/can/rx", our.CAN_FRAME),
    ("/controller/axis/", our.AXIS_CYCLE), ("/controller/contour", our.CONTOUR),
    ("/controller/timing", our.LOOP_TIMING), ("/controller/events", our.EVENT),
    ("/emulator/events", our.EVENT), ("/emulator/truth/", our.AXIS_TRUTH))
"""Topic (or topic prefix, ending in /) -> the schema servohil writes there."""


def our_schema(topic: str) -> MsgSchema | None:
    """The schema servohil writes on ``topic``, if the topic is one of its own."""
    for name, schema in OUR_TOPICS:
        if topic == name or (name.endswith("/") and topic.startswith(name)):
            return schema
    return None


class LogError(ServohilError):
    """A file that is not a readable recording (one line, for the command line)."""


@dataclass
class ChannelData:
    topic: str
    schema: MsgSchema
    log_time: np.ndarray  # int64 ns since the Unix epoch
    publish_time: np.ndarray
    data: np.ndarray | list[dict]  # structured array (fixed layout) or dicts
    sequence: np.ndarray | None = None  # the writer's message index in the file

    def __len__(self) -> int:
        return len(self.log_time)

    def __getitem__(self, name: str) -> np.ndarray:
        """One field over all messages; LogError when the schema has no such field."""
        if name not in {f.name for f in self.schema.fields}:
            raise LogError(f"{self.topic}: its schema {self.schema.name} has no field "
                           f"{name!r}")
        if isinstance(self.data, np.ndarray):
            return self.data[name]
        return np.array([d[name] for d in self.data])

    @property
    def t(self) -> np.ndarray:
        """Seconds since the first message of the log."""
        return self.log_time.astype(np.float64) * 1e-9


@dataclass
class Log:
    path: str
    channels: dict[str, ChannelData]
    metadata: dict[str, dict[str, str]]
    finished: bool  # the footer was reached: a clean stop
    truncated: bool  # the file ends inside a record: what was whole is here
    library: str = ""
    problems: list[str] = field(default_factory=list)

    def __getitem__(self, topic: str) -> ChannelData:
        return self.channels[topic]

    def __contains__(self, topic: str) -> bool:
        return topic in self.channels

    def cycle_s(self) -> float:
        """The control period the run was recorded at (metadata ``run.period_ns``; 1 ms
        when absent); LogError when it is there but not a positive number."""
        raw = self.meta("run", "period_ns")
        if raw is None:
            return 1e-3
        try:
            ts = float(raw) * 1e-9
        except (TypeError, ValueError):
            ts = math.nan
        if not (math.isfinite(ts) and ts > 0):
            raise LogError(f"{self.path}: metadata run.period_ns is {raw!r}, not a positive "
                           "number of ns")
        return ts

    def meta(self, name: str, key: str, default: Any = None) -> Any:
        """A metadata value, JSON-decoded when it is JSON."""
        value = self.metadata.get(name, {}).get(key)
        if value is None:
            return default
        try:
            return json.loads(value)
        except ValueError:
            return value

    @property
    def start_ns(self) -> int:
        firsts = [int(c.log_time[0]) for c in self.channels.values() if len(c)]
        return min(firsts) if firsts else 0


@njit(cache=True)
def _walk(buf):
    """(opcode, body offset, body length) of every whole record in ``buf``."""
    n = buf.size
    cap = n // 9 + 1
    ops = np.empty(cap, np.uint8)
    offs = np.empty(cap, np.int64)
    lens = np.empty(cap, np.int64)
    pos = 0
    k = 0
    while pos + 9 <= n:
        length = 0
        for i in range(8):
            length |= np.int64(buf[pos + 1 + i]) << (8 * i)
        if length < 0 or pos + 9 + length > n:
            break
        ops[k] = buf[pos]
        offs[k] = pos + 9
        lens[k] = length
        k += 1
        pos += 9 + length
    return ops[:k], offs[:k], lens[:k]


def _u(buf: np.ndarray, offs: np.ndarray, width: int, dtype: str) -> np.ndarray:
    return buf[offs[:, None] + np.arange(width)].copy().view(dtype).ravel()


class _Collector:
    """Schemas, channels and messages as the records come, per channel id."""

    def __init__(self) -> None:
        self.schemas: dict[int, McapSchema] = {}
        self.channels: dict[int, McapChannel] = {}
        self.parts: dict[int, list[tuple[np.ndarray, np.ndarray, np.ndarray | list,
                                         np.ndarray]]] = {}
        self.parsed: dict[int, MsgSchema | None] = {}
        self.dropped: dict[int, int] = {}  # messages that do not fit their schema
        self.problems: list[str] = []

    def schema(self, s: McapSchema) -> None:
        self.schemas[s.id] = s

    def channel(self, c: McapChannel) -> None:
        self.channels[c.id] = c

    def _msg_schema(self, cid: int) -> MsgSchema | None:
        if cid in self.parsed:
            return self.parsed[cid]
        ch = self.channels.get(cid)
        sch = self.schemas.get(ch.schema_id) if ch is not None else None
        result = None
        if ch is not None and sch is not None and sch.encoding == "ros1msg":
            try:
                result = parse(sch.name, sch.data.decode())
                _ = result.dtype  # duplicate names, absurd array sizes: numpy says no
            except (ValueError, TypeError, OverflowError, MemoryError) as exc:
                self.problems.append(f"{ch.topic}: schema {sch.name}: {_line(exc)}")
                result = None
            if result is not None and (mismatch := _unlike_ours(ch.topic, result)):
                self.problems.append(f"{ch.topic}: schema {sch.name} {mismatch}; left out")
                result = None
        elif ch is not None:
            self.problems.append(f"{ch.topic}: schema encoding not read here")
        self.parsed[cid] = result
        return result

    def _add(self, cid: int, log_t: np.ndarray, pub_t: np.ndarray, data: np.ndarray | list,
             seq: np.ndarray, keep: np.ndarray) -> None:
        if not keep.all():
            self.dropped[cid] = self.dropped.get(cid, 0) + int((~keep).sum())
            log_t, pub_t, seq = log_t[keep], pub_t[keep], seq[keep]
        if len(log_t):
            self.parts.setdefault(cid, []).append((log_t, pub_t, data, seq))

    def chunk_records(self, buf: np.ndarray) -> None:
        ops, offs, lens = _walk(buf)
        other = ops != OP_MESSAGE
        raw = buf.tobytes() if other.any() else b""
        for op, off, ln in zip(ops[other], offs[other], lens[other], strict=True):
            body = raw[off:off + ln]
            if op == OP_SCHEMA:
                sid, = struct.unpack_from("<H", body, 0)
                name, p = _str(body, 2)
                enc, p = _str(body, p)
                (n,) = struct.unpack_from("<I", body, p)
                self.schema(McapSchema(id=sid, name=name, encoding=enc,
                                       data=body[p + 4:p + 4 + n]))
            elif op == OP_CHANNEL:
                cid, sid = struct.unpack_from("<HH", body, 0)
                topic, p = _str(body, 4)
                enc, p = _str(body, p)
                self.channel(McapChannel(id=cid, schema_id=sid, topic=topic,
                                         message_encoding=enc, metadata={}))
        m = (ops == OP_MESSAGE) & (lens >= 22)  # shorter: not even a message header
        if (ops == OP_MESSAGE).sum() > m.sum():
            self.problems.append(f"{int((ops == OP_MESSAGE).sum() - m.sum())} message "
                                 "record(s) shorter than a message header; left out")
        if not m.any():
            return
        offs, lens = offs[m], lens[m]
        cids = _u(buf, offs, 2, "<u2")
        seq = _u(buf, offs + 2, 4, "<u4")
        log_t = _u(buf, offs + 6, 8, "<i8")
        pub_t = _u(buf, offs + 14, 8, "<i8")
        for cid in np.unique(cids):
            sel = cids == cid
            schema = self._msg_schema(int(cid))
            if schema is None:
                continue
            o, ln = offs[sel] + 22, lens[sel] - 22
            data: np.ndarray | list[dict[str, Any]]
            if schema.dtype is not None:
                data, keep = _fixed(schema.dtype, buf, o, ln)
            else:
                data, keep = _variable(schema, [bytes(buf[a:a + b])
                                                for a, b in zip(o, ln, strict=True)])
            self._add(int(cid), log_t[sel], pub_t[sel], data, seq[sel], keep)

    def message(self, msg: Message) -> None:
        schema = self._msg_schema(msg.channel_id)
        if schema is None:
            return
        data: np.ndarray | list[dict[str, Any]]
        if schema.dtype is not None:
            buf = np.frombuffer(msg.data, np.uint8)
            data, keep = _fixed(schema.dtype, buf, np.zeros(1, np.int64),
                                np.array([buf.size], np.int64))
        else:
            data, keep = _variable(schema, [bytes(msg.data)])
        self._add(msg.channel_id, np.array([msg.log_time], np.int64),
                  np.array([msg.publish_time], np.int64), data,
                  np.array([msg.sequence], np.uint32), keep)

    def result(self) -> dict[str, ChannelData]:
        out = {}
        for cid, ch in self.channels.items():
            schema = self._msg_schema(cid)
            if schema is None:
                continue
            if self.dropped.get(cid):
                self.problems.append(f"{ch.topic}: {self.dropped[cid]} message(s) that do not "
                                     f"fit schema {schema.name}; left out")
            parts = self.parts.get(cid, [])
            lt = np.concatenate([p[0] for p in parts]) if parts else np.zeros(0, np.int64)
            pt = np.concatenate([p[1] for p in parts]) if parts else np.zeros(0, np.int64)
            sq = np.concatenate([p[3] for p in parts]) if parts else np.zeros(0, np.uint32)
            if schema.dtype is not None:
                data: np.ndarray | list = (np.concatenate([p[2] for p in parts]) if parts
                                           else np.zeros(0, schema.dtype))
            else:
                data = [row for p in parts for row in p[2]]
            order = np.argsort(lt, kind="stable")
            if (np.diff(order) != 1).any():
                lt, pt, sq = lt[order], pt[order], sq[order]
                data = data[order] if isinstance(data, np.ndarray) else [data[i] for i in order]
            out[ch.topic] = ChannelData(ch.topic, schema, lt, pt, data, sq)
        return out


def _fixed(dtype: np.dtype, buf: np.ndarray, offs: np.ndarray,
           lens: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The fixed-layout messages at ``offs`` in ``buf`` as one structured array, and which
    of them fit (a message of another length than the layout's is dropped)."""
    keep = lens == dtype.itemsize
    if dtype.itemsize == 0:
        return np.zeros(int(keep.sum()), dtype), keep
    rows = buf[offs[keep][:, None] + np.arange(dtype.itemsize)]
    return rows.copy().view(dtype).ravel(), keep


def _variable(schema: MsgSchema, messages: list[bytes]) -> tuple[list[dict], np.ndarray]:
    """Variable-layout messages decoded one by one, and which of them its schema could
    decode (the others are dropped)."""
    keep = np.ones(len(messages), bool)
    rows = []
    for j, data in enumerate(messages):
        try:
            rows.append(schema.decode(data))
        except (struct.error, ValueError, OverflowError, MemoryError):
            keep[j] = False
    return rows, keep


def _unlike_ours(topic: str, schema: MsgSchema) -> str | None:
    """How ``schema`` falls short of the one servohil writes on ``topic`` (None: it does not)."""
    ours = our_schema(topic)
    if ours is None:
        return None
    theirs = {f.name: f for f in schema.fields}
    lack = [f.name for f in ours.fields if f.name not in theirs]
    differ = [f.name for f in ours.fields if f.name in theirs and theirs[f.name] != f]
    if lack:
        return f"lacks {', '.join(lack)} of {ours.name}"
    if differ:
        return f"gives {', '.join(differ)} other types than {ours.name}"
    return None


def _line(exc: BaseException) -> str:
    """An exception as a short single line, for `Log.problems`."""
    text = " ".join(str(exc).split())[:160]
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _str(body: bytes, p: int) -> tuple[str, int]:
    (n,) = struct.unpack_from("<I", body, p)
    return body[p + 4:p + 4 + n].decode(errors="replace"), p + 4 + n


def read(path: str | os.PathLike) -> Log:
    """The recording at ``path``; LogError when it is empty, missing or not MCAP."""
    path = os.fspath(path)
    try:
        size = os.path.getsize(path)
    except OSError as exc:
        raise LogError(f"{path}: {exc.strerror}") from None
    if os.path.isdir(path):
        raise LogError(f"{path}: is a directory, expected an .mcap file")
    if size == 0:
        raise LogError(f"{path}: empty file, not an MCAP recording")
    with open(path, "rb") as f:
        if f.read(len(MAGIC)) != MAGIC:
            raise LogError(f"{path}: not an MCAP file (no MCAP magic at its start)")
        f.seek(0)
        col = _Collector()
        metadata: dict[str, dict[str, str]] = {}
        finished = truncated = False
        library = ""
        dctx = zstandard.ZstdDecompressor()
        try:
            # no record is longer than the file: a damaged length fails here, unallocated
            for rec in StreamReader(f, emit_chunks=True, record_size_limit=size).records:
                if isinstance(rec, Chunk):
                    buf = _decompress(dctx, rec)
                    if rec.uncompressed_crc and zlib.crc32(buf.data) != rec.uncompressed_crc:
                        col.problems.append(f"a chunk before byte {f.tell()}: its CRC does "
                                            "not match (damaged); left out")
                    else:
                        col.chunk_records(buf)
                elif isinstance(rec, McapSchema):
                    col.schema(rec)
                elif isinstance(rec, McapChannel):
                    col.channel(rec)
                elif isinstance(rec, Message):
                    col.message(rec)
                elif isinstance(rec, Metadata):
                    metadata[rec.name] = dict(rec.metadata)
                elif isinstance(rec, McapHeader):
                    library = rec.library
                elif isinstance(rec, Footer):
                    finished = True
        except Exception as exc:  # the cut of an unfinished file, or a damaged record
            truncated = True
            col.problems.append(f"stopped at byte {f.tell()} of {size}: {_line(exc)}")
    return Log(path, col.result(), metadata, finished, truncated and not finished, library,
               col.problems)


def _decompress(dctx: zstandard.ZstdDecompressor, chunk: Chunk) -> np.ndarray:
    if chunk.compression == "zstd":
        data = dctx.decompress(chunk.data, max_output_size=chunk.uncompressed_size)
    elif chunk.compression == "":
        data = chunk.data
    elif chunk.compression == "lz4":
        import lz4.frame

        data = lz4.frame.decompress(chunk.data)
    else:
        raise ValueError(f"chunk compression {chunk.compression!r} is not zstd, lz4 or none")
    if len(data) != chunk.uncompressed_size:
        raise ValueError("chunk shorter than its header says")
    return np.frombuffer(data, np.uint8)


def run_files(path: str | os.PathLike) -> list[str]:
    """The .mcap files a LOG argument names: a run directory's, or the file itself."""
    path = os.fspath(path)
    if os.path.isdir(path):
        files = sorted(os.path.join(path, f) for f in os.listdir(path) if f.endswith(".mcap"))
        if not files:
            raise LogError(f"{path}: no .mcap files in this directory")
        return files
    if not os.path.exists(path):
        raise LogError(f"{path}: no such file or directory")
    return [path]


def run_file(path: str | os.PathLike, source: str = "controller") -> str:
    """The recording of ``source`` ("controller" or "emulator") a LOG argument names: in a
    run directory its ``<source>.mcap`` and never the other process's; else the file."""
    path = os.fspath(path)
    if not os.path.isdir(path):
        return run_files(path)[0]
    name = CONTROLLER_FILE if source == "controller" else EMULATOR_FILE
    for f in run_files(path):
        if os.path.basename(f) == name:
            return f
    raise LogError(f"{path}: no {name} in this run directory")

