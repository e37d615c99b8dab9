"""The MCAP writer of one process: a background thread fed by a bounded queue.

The loop's side is `put` (one ``deque.append`` of a small tuple, or a counted drop
when the queue is full) and `kick` (wake the writer now, i.e. when the loop has just
finished its cycle and will idle).  Everything else runs on the writer thread: the
``translate`` callable turns an item into messages, which are encoded and added to
the MCAP.  The thread works in slices of `SLICE_S` and then waits, so it holds the
GIL only briefly while the loop is idle; with a backlog it works on without pause.

Crash safety: chunks reach the disk when `Writer.flush` closes them, every
`FLUSH_PERIOD_S`, so a SIGKILL loses at most that plus one wait (< 1 s); a clean
`close` writes the summary and index (a finished file).
"""

from __future__ import annotations

import contextlib
import io
import json
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable

from servohil.telemetry.mcap_file import McapFile
from servohil.telemetry.schemas import MESSAGE_ENCODING, SCHEMA_ENCODING, MsgSchema

FLUSH_PERIOD_S = 0.5
WAIT_S = 0.05  # longest wait between slices when nobody kicks
SLICE_S = 2e-4  # work this long per wake-up unless there is a backlog
BACKLOG = 2000  # items: beyond this the writer works without slicing
QUEUE_CAP = 200_000  # items; ~200 ms of a 1 kHz loop's worth of frames many times over
SWITCH_INTERVAL_S = 2e-4  # bounds how long the writer can keep the GIL from the loop
# The writer keeps normal priority on purpose: lowered (nice 19), it could hold the GIL
# while starved of CPU on a loaded machine, and the loop would wait for it.

Message = tuple[int, int, int, bytes]
"""(channel id, log_time ns, publish_time ns, payload); the MCAP sequence field gets the
message's index in the file, so frames of several channels can be merged in file order."""
Translate = Callable[[tuple], Iterable[Message]]


class Recorder:
    """One MCAP file, written off the caller's thread."""

    def __init__(self, path: str, library: str, translate: Translate | None = None,
                 queue_cap: int = QUEUE_CAP, compress: bool = True) -> None:
        self.path = path
        self._file = open(path, "wb")  # noqa: SIM115 - closed in close()
        self._writer = McapFile(self._file, library, compress=compress)
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self.translate = translate
        self.queue: deque = deque()
        self.cap = queue_cap
        self.dropped = 0
        self.written = 0
        self.errors: list[str] = []
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()  # writer access: the thread vs. metadata/close
        self.closed = False

    # --- set-up (any thread, before or while running) --------------------------------

    def channel(self, topic: str, schema: MsgSchema) -> int:
        """The id of ``topic`` (registered on first use with ``schema``)."""
        with self._lock:
            if topic in self._channels:
                return self._channels[topic]
            sid = self._schemas.get(schema.name)
            if sid is None:
                sid = self._writer.register_schema(schema.name, SCHEMA_ENCODING,
                                                   schema.definition.encode())
                self._schemas[schema.name] = sid
            cid = self._writer.register_channel(topic, MESSAGE_ENCODING, sid)
            self._channels[topic] = cid
            return cid

    def metadata(self, name: str, data: dict) -> None:
        """An MCAP metadata record; non-string values are stored as JSON."""
        flat = {k: v if isinstance(v, str) else json.dumps(v, sort_keys=True)
                for k, v in data.items()}
        with self._lock:
            self._writer.add_metadata(name, flat)

    def start(self) -> Recorder:
        sys.setswitchinterval(min(sys.getswitchinterval(), SWITCH_INTERVAL_S))
        self._thread = threading.Thread(target=self._run, name="servohil-recorder",
                                        daemon=True)
        self._thread.start()
        return self

    # --- the loop's side --------------------------------------------------------------

    def put(self, item: tuple) -> None:
        if len(self.queue) < self.cap:
            self.queue.append(item)
        else:
            self.dropped += 1

    def kick(self) -> None:
        self._wake.set()

    # --- the writer thread -------------------------------------------------------------

    def _run(self) -> None:
        next_flush = time.monotonic() + FLUSH_PERIOD_S
        while True:
            stopping = self._stop.is_set()
            self._work(None if stopping else SLICE_S)
            now = time.monotonic()
            if stopping:
                return
            if now >= next_flush:
                with self._lock:
                    self._writer.flush()
                next_flush = now + FLUSH_PERIOD_S
            self._wake.wait(WAIT_S)
            self._wake.clear()

    def _work(self, budget: float | None) -> None:
        q, translate, add = self.queue, self.translate, self._writer.add_message
        end = time.perf_counter() + budget if budget is not None else float("inf")
        while q:
            with self._lock:  # 16 items per acquisition, then check the time budget
                for _ in range(min(16, len(q))):
                    item = q.popleft()
                    try:
                        messages = translate(item) if translate is not None else (item,)
                        for cid, log_time, publish_time, data in messages:
                            add(cid, log_time, data, publish_time, self.written & 0xFFFFFFFF)
                            self.written += 1
                    except Exception as exc:  # a bad item must not end the recording
                        if len(self.errors) < 10:
                            self.errors.append(f"{type(exc).__name__}: {exc}")
            if len(q) < BACKLOG and time.perf_counter() >= end:
                return

    # --- end ---------------------------------------------------------------------------

    def close(self, summary: dict | None = None) -> dict:
        """Write what is queued, the summary metadata and the index; close the file.

        Returns the recording's counts: path, messages, dropped, errors."""
        if self.closed:
            return self.stats()
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join()
        else:
            self._work(None)
        stats = {"messages": self.written, "dropped": self.dropped,
                 "errors": self.errors}
        with contextlib.suppress(OSError, ValueError, io.UnsupportedOperation):
            if summary is not None:
                self.metadata("summary", summary)
            self.metadata("recording", stats)
            with self._lock:
                self._writer.finish()
        self._file.close()
        self.closed = True
        return self.stats()

    def stats(self) -> dict:
        return {"path": self.path, "messages": self.written, "dropped": self.dropped,
                "errors": self.errors}
