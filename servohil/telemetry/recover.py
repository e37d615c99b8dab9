"""`servohil recover LOG`: rewrite an unfinished recording (a killed process) as a finished one.

Every whole record up to the cut is copied, in file order, into a new MCAP with its
summary and index, so tools that need the index (mcap's `make_reader`, Foxglove's
seeking) open it.  In place by default: the original is kept beside it as
``<name>.unfinished``.
"""

from __future__ import annotations

import os

from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from servohil.telemetry.mcap_file import MAGIC
from servohil.telemetry.reader import LogError, run_files


def recover_file(path: str, out: str | None = None) -> dict:
    """Copy the whole records of ``path`` into a finished file; what was copied."""
    with open(path, "rb") as f:
        if f.read(len(MAGIC)) != MAGIC:
            raise LogError(f"{path}: not an MCAP file (no MCAP magic at its start)")
    target = out or path
    tmp = target + ".recovering"
    counts = {"messages": 0, "metadata": 0, "channels": 0}
    finished, cut = False, None
    with open(path, "rb") as src, open(tmp, "wb") as dst:
        w = Writer(dst, compression=CompressionType.ZSTD)
        library = "servohil recover"
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        started = False
        try:
            for rec in StreamReader(src, record_size_limit=None).records:
                if not started:
                    library = getattr(rec, "library", library) or library
                    w.start(profile=getattr(rec, "profile", ""), library=library)
                    started = True
                if isinstance(rec, Schema) and rec.id not in schemas:
                    schemas[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
                elif isinstance(rec, Channel) and rec.id not in channels:
                    channels[rec.id] = w.register_channel(rec.topic, rec.message_encoding,
                                                          schemas.get(rec.schema_id, 0),
                                                          rec.metadata)
                    counts["channels"] += 1
                elif isinstance(rec, Message) and rec.channel_id in channels:
                    w.add_message(channels[rec.channel_id], rec.log_time, rec.data,
                                  rec.publish_time, rec.sequence)
                    counts["messages"] += 1
                elif isinstance(rec, Metadata):
                    w.add_metadata(rec.name, dict(rec.metadata))
                    counts["metadata"] += 1
                elif type(rec).__name__ == "Footer":
                    finished = True
        except Exception as exc:  # the cut
            cut = f"{type(exc).__name__} at byte {src.tell()}"
        if not started:
            w.start(profile="", library=library)
        w.add_metadata("recovered", {"from": os.path.basename(path),
                                     "was_finished": str(finished), "cut": cut or ""})
        w.finish()
    if out is None:
        os.replace(path, path + ".unfinished")
    os.replace(tmp, target)
    return {"file": target, "was_finished": finished, "cut": cut, **counts}


def recover(log: str, out: str | None = None) -> list[dict]:
    """Recover every .mcap of a run directory (or one file)."""
    files = run_files(log)
    if out is not None and len(files) > 1:
        raise LogError(f"{log}: --out takes one file; this run has {len(files)}")
    return [recover_file(f, out) for f in files]
