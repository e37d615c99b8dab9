"""`servohil export LOG --format csv|candump|asc --out PATH`.

csv: the per-cycle signals (controller) or per-SYNC ground truth (emulator) joined row
by row, one column per field, with log_time in ns and t in s from the first row.
candump / asc: the raw frames of one process, sent and received merged in the order
they were written, through python-can's own writers (can-utils `.log`, Vector
`.asc`), so can-utils, SavvyCAN and `can.LogReader` read them.
"""

from __future__ import annotations

import csv

import can
import numpy as np

from servohil.telemetry import reader
from servohil.telemetry.reader import Log, LogError

FORMATS = ("csv", "candump", "asc")


def frames(log: Log, direction: str = "both") -> list[can.Message]:
    """The log's frames as python-can messages (timestamp = log_time in s), file order."""
    parts = []
    for d in ("tx", "rx"):
        if direction in (d, "both") and f"/can/{d}" in log:
            parts.append((d, log[f"/can/{d}"]))
    rows = []
    for d, ch in parts:
        seq = ch.sequence if ch.sequence is not None else np.arange(len(ch))
        data, dlc = ch["data"], ch["dlc"]
        for i in range(len(ch)):
            n = int(dlc[i])
            rows.append((int(seq[i]), can.Message(
                timestamp=int(ch.log_time[i]) * 1e-9, arbitration_id=int(ch["id"][i]),
                is_extended_id=bool(ch["is_extended"][i]),
                is_remote_frame=bool(ch["is_rtr"][i]), is_error_frame=bool(ch["is_error"][i]),
                dlc=n, data=bytes(data[i][:min(n, 8)]) if not ch["is_rtr"][i] else None,
                is_rx=d == "rx")))
    rows.sort(key=lambda r: r[0])
    return [m for _s, m in rows]


def signal_table(log: Log) -> tuple[list[str], list[np.ndarray]]:
    """Column names and columns of the per-cycle (or per-SYNC) channels, row by row."""
    chans = [c for t, c in sorted(log.channels.items()) if not t.startswith("/can/")
             and isinstance(c.data, np.ndarray) and len(c)]
    if not chans:
        raise LogError(f"{log.path}: no signal channels in this log")
    n = max(len(c) for c in chans)
    chans = [c for c in chans if len(c) == n]
    first = chans[0]
    names = ["log_time_ns", "t_s"]
    cols = [first.log_time, (first.log_time - first.log_time[0]) * 1e-9]
    for c in chans:
        short = c.topic.strip("/").split("/", 1)[-1].replace("/", ".")
        for f in (field.name for field in c.schema.fields):
            names.append(f"{short}.{f}")
            cols.append(c[f])
    return names, cols


def export(log: str, fmt: str, out: str, source: str = "controller") -> dict:
    if fmt not in FORMATS:
        raise LogError(f"--format {fmt!r}: expected one of {', '.join(FORMATS)}")
    path = reader.run_file(log, source)
    lg = reader.read(path)
    if fmt == "csv":
        names, cols = signal_table(lg)
        with open(out, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(names)
            w.writerows(zip(*(c.tolist() for c in cols), strict=True))
        return {"file": path, "out": out, "rows": len(cols[0]), "columns": len(names),
                "truncated": lg.truncated}
    msgs = frames(lg)
    writer = (can.CanutilsLogWriter(out, channel="can0") if fmt == "candump"
              else can.ASCWriter(out, channel=1))
    try:
        for m in msgs:
            writer.on_message_received(m)
    finally:
        writer.stop()
    return {"file": path, "out": out, "frames": len(msgs), "truncated": lg.truncated}
