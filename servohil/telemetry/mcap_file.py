"""A lean MCAP writer: messages packed straight into the open chunk, one struct call each.

mcap's `Writer.add_message` costs ~8 µs a message in Python (a record object, a
builder, statistics); at ~10 000 messages a second that is a tenth of a core taken
from the control loop's process.  Here a message is one ``struct.pack`` appended to a
bytearray (~1 µs); chunks are zstd-compressed on `flush`.  Every other record (header,
schema, channel, chunk, metadata, the summary with statistics, chunk and metadata
indexes, summary offsets, footer) is written by mcap's own record classes, and the
files are read back by mcap's `make_reader` in the tests.  No message indexes: readers
use the chunk index (chunks are at most `FLUSH_PERIOD_S` of data).

Message records can be packed elsewhere (`Messages`, e.g. in the recording process while
its loop waits) and added to the open chunk whole (`add_records`); messages whose
payloads share a fixed layout can be packed by numpy in one go (`Block`).
"""

from __future__ import annotations

import functools
import struct
import zlib
from collections import defaultdict
from collections.abc import Iterable
from typing import IO, NamedTuple

import numpy as np
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    McapRecord,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

MAGIC = b"\x89MCAP0\r\n"
_MESSAGE = struct.Struct("<BQHIQQ")  # opcode, length, channel, sequence, log, publish
_OP_MESSAGE = int(Opcode.MESSAGE)  # an int: struct packs an IntEnum slower
_HEADER_DTYPE = [("opcode", "u1"), ("length", "<u8"), ("channel", "<u2"), ("sequence", "<u4"),
                 ("log_time", "<u8"), ("publish_time", "<u8")]  # _MESSAGE's fields


@functools.lru_cache(maxsize=16)
def _block_dtype(payload: np.dtype) -> np.dtype:
    """A whole message record with a payload of this layout."""
    return np.dtype([*_HEADER_DTYPE, ("data", payload)])


class Block(NamedTuple):
    """Messages of one channel whose payloads share a fixed layout, each published at its
    log time: packed by numpy at once (`Messages.add_block`), not one struct call each
    (a batch of the controller's cycles: hundreds of messages a channel in one piece of
    work)."""

    channel: int
    log_times: np.ndarray
    """int64 ns, one per message."""
    payloads: np.ndarray
    """A structured array (`MsgSchema.dtype`), one row per message."""


class Messages:
    """Message records packed back to back, with what a chunk's index needs of them: the
    count per channel and the range of log times."""

    __slots__ = ("counts", "data", "n", "t_end", "t_start")

    def __init__(self) -> None:
        self.data = bytearray()
        self.counts: dict[int, int] = {}
        self.n = 0
        self.t_start = self.t_end = 0

    def __reduce__(self) -> tuple:
        """Pickled as its fields (for the writer process), not by copyreg's generic
        reduce of a slotted object, which runs in Python."""
        return _messages, (self.data, self.counts, self.n, self.t_start, self.t_end)

    def add(self, channel: int, log_time: int, data: bytes, publish_time: int,
            sequence: int = 0) -> None:
        self.data += _MESSAGE.pack(_OP_MESSAGE, 22 + len(data), channel, sequence,
                                   log_time, publish_time)
        self.data += data
        self.counts[channel] = self.counts.get(channel, 0) + 1
        if self.n == 0:
            self.t_start = self.t_end = log_time
        elif log_time < self.t_start:
            self.t_start = log_time
        elif log_time > self.t_end:
            self.t_end = log_time
        self.n += 1

    def add_block(self, block: Block, sequence: int) -> None:
        """`add` of each message of ``block``, numbered from ``sequence``, the same bytes."""
        n = len(block.log_times)
        if n == 0:
            return
        layout = _block_dtype(block.payloads.dtype)
        rec = np.empty(n, layout)
        rec["opcode"] = _OP_MESSAGE
        rec["length"] = 22 + block.payloads.dtype.itemsize
        rec["channel"] = block.channel
        rec["sequence"] = (sequence + np.arange(n, dtype=np.uint64)) & 0xFFFFFFFF
        rec["log_time"] = rec["publish_time"] = block.log_times
        rec["data"] = block.payloads
        self.data += rec.tobytes()
        self.counts[block.channel] = self.counts.get(block.channel, 0) + n
        t0, t1 = int(block.log_times.min()), int(block.log_times.max())
        if self.n == 0:
            self.t_start, self.t_end = t0, t1
        else:
            self.t_start, self.t_end = min(self.t_start, t0), max(self.t_end, t1)
        self.n += n

    def add_all(self, messages: Iterable[tuple[int, int, int, bytes] | Block],
                sequence: int) -> int:
        """Each (channel, log time, publish time, payload) or `Block` of ``messages``,
        numbered from ``sequence``; the next number."""
        for m in messages:
            if isinstance(m, Block):
                self.add_block(m, sequence)
                sequence += len(m.log_times)
                continue
            channel, log_time, publish_time, data = m
            self.add(channel, log_time, data, publish_time, sequence & 0xFFFFFFFF)
            sequence += 1
        return sequence

    def extend(self, other: Messages) -> None:
        """Append ``other``'s records after these."""
        self.data += other.data
        if not other.n:
            return
        for channel, k in other.counts.items():
            self.counts[channel] = self.counts.get(channel, 0) + k
        if self.n == 0:
            self.t_start, self.t_end = other.t_start, other.t_end
        else:
            self.t_start = min(self.t_start, other.t_start)
            self.t_end = max(self.t_end, other.t_end)
        self.n += other.n


def _messages(data: bytearray, counts: dict[int, int], n: int, t_start: int,
              t_end: int) -> Messages:
    """`Messages` from its fields (`Messages.__reduce__`)."""
    m = Messages()
    m.data, m.counts, m.n, m.t_start, m.t_end = data, counts, n, t_start, t_end
    return m


class McapFile:
    """Chunked MCAP on ``stream`` (zstd unless ``compress=False``); `finish` writes the summary."""

    def __init__(self, stream: IO[bytes], library: str, profile: str = "",
                 compress: bool = True) -> None:
        self.compression = "zstd" if compress else ""
        self.f = stream
        self.f.write(MAGIC)
        self._record(Header(profile=profile, library=library))
        self.schemas: list[Schema] = []
        self.channels: list[Channel] = []
        self.chunk_indexes: list[ChunkIndex] = []
        self.metadata_indexes: list[MetadataIndex] = []
        self.counts: dict[int, int] = defaultdict(int)
        self.message_count = 0
        self.t_first: int | None = None
        self.t_last = 0
        self._chunk = Messages()  # the open chunk's records
        self._cctx = zstandard.ZstdCompressor(level=3)

    @staticmethod
    def _bytes(record: McapRecord) -> bytes:
        b = RecordBuilder()
        record.write(b)
        return b.end()

    def _record(self, record: McapRecord) -> tuple[int, int]:
        data = self._bytes(record)
        offset = self.f.tell()
        self.f.write(data)
        return offset, len(data)

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        s = Schema(id=len(self.schemas) + 1, name=name, encoding=encoding, data=data)
        self.schemas.append(s)
        self._chunk.data += self._bytes(s)  # in the chunk too, so an unfinished file has it
        return s.id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int) -> int:
        c = Channel(id=len(self.channels) + 1, topic=topic, message_encoding=message_encoding,
                    metadata={}, schema_id=schema_id)
        self.channels.append(c)
        self._chunk.data += self._bytes(c)
        return c.id

    def add_message(self, channel: int, log_time: int, data: bytes, publish_time: int,
                    sequence: int = 0) -> None:
        self._chunk.add(channel, log_time, data, publish_time, sequence)

    def add_all(self, messages: Iterable[tuple[int, int, int, bytes] | Block],
                sequence: int) -> int:
        """`Messages.add_all` into the open chunk."""
        return self._chunk.add_all(messages, sequence)

    def add_records(self, messages: Messages) -> None:
        """Messages packed elsewhere, into the open chunk."""
        self._chunk.extend(messages)

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        offset, length = self._record(Metadata(name=name, metadata=data))
        self.metadata_indexes.append(MetadataIndex(offset=offset, length=length, name=name))

    def flush(self) -> None:
        """Close the open chunk (if it holds anything) and hand it to the OS."""
        if self._chunk.data:
            chunk_messages = self._chunk
            raw = bytes(chunk_messages.data)
            self._chunk = Messages()
            start, end = chunk_messages.t_start, chunk_messages.t_end
            compressed = self._cctx.compress(raw) if self.compression else raw
            chunk = Chunk(compression=self.compression, data=compressed,
                          message_start_time=start,
                          message_end_time=end, uncompressed_crc=zlib.crc32(raw),
                          uncompressed_size=len(raw))
            offset, length = self._record(chunk)
            self.chunk_indexes.append(ChunkIndex(
                chunk_length=length, chunk_start_offset=offset, compression=self.compression,
                compressed_size=len(compressed), message_end_time=end,
                message_index_length=0, message_index_offsets={}, message_start_time=start,
                uncompressed_size=len(raw)))
            if chunk_messages.n:
                self.message_count += chunk_messages.n
                for channel, k in chunk_messages.counts.items():
                    self.counts[channel] += k
                self.t_first = start if self.t_first is None else min(self.t_first, start)
                self.t_last = max(self.t_last, end)
        self.f.flush()

    def finish(self) -> None:
        self.flush()
        self._record(DataEnd(data_section_crc=0))
        summary_start = self.f.tell()
        offsets = []
        stats = Statistics(
            attachment_count=0, channel_count=len(self.channels),
            channel_message_counts=dict(self.counts), chunk_count=len(self.chunk_indexes),
            message_count=self.message_count, message_end_time=self.t_last,
            message_start_time=self.t_first or 0, metadata_count=len(self.metadata_indexes),
            schema_count=len(self.schemas))
        for opcode, group in ((Opcode.SCHEMA, self.schemas), (Opcode.CHANNEL, self.channels),
                              (Opcode.STATISTICS, [stats]),
                              (Opcode.CHUNK_INDEX, self.chunk_indexes),
                              (Opcode.METADATA_INDEX, self.metadata_indexes)):
            if not group:
                continue
            start = self.f.tell()
            for r in group:
                self._record(r)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=start,
                                         group_length=self.f.tell() - start))
        offset_start = self.f.tell()
        for o in offsets:
            self._record(o)
        self._record(Footer(summary_start=summary_start, summary_offset_start=offset_start,
                            summary_crc=0))
        self.f.write(MAGIC)
        self.f.flush()
