"""The MCAP writer of one process: a forked writer process fed through a pipe.

Why a process: a writer thread shares the GIL with the 1 kHz loop, and every slice it
held the lock delayed the loop's wake-up (measured: SYNC period error p99 0.4–1.1 ms
with a thread and uncompressed chunks, 14 ms with zstd, against ~0.1 ms without
recording).  The writer process has its own interpreter, so translating, encoding and
compressing cost the loop nothing but a core's share.

The loop's side is `put` (a ``list.append`` and a look at the batch's age; `append`
without the look) and `kick` (the loop has finished its cycle and will idle: every
`KICK_PERIOD_S` the batch so far is pickled and written to a non-blocking pipe).
A batch the pipe cannot take waits in a bounded buffer (`BUFFER_CAP` bytes); beyond it
batches are dropped and counted, never waited for.  The writer process (forked in
`start`, so it inherits the ``translate`` callable and everything it refers to) turns
each item into messages, which are encoded into the MCAP.  State of the translator set
after the fork travels as `update` items.

Where the loop waits by polling (lockstep: each side polls for the other's answer, both
cores busy), a SCHED_IDLE writer process would get no core, and one boosted ahead of the
loops stalls them.  There the loop translates itself (``encode_here``): `idle`, called
while it polls, turns one item at a time into message records (`Messages`), and a batch
carries records, which the writer process only appends to its chunk and compresses.  A
loop can also pack its messages itself as it makes them (`add`: the emulator, which has
little waiting in which to translate, and whose messages need no derived state).

Crash safety: chunks reach the disk every `FLUSH_PERIOD_S` (`McapFile.flush`), and a
writer process whose oldest unread batch is `BOOST_AFTER_S` old runs at the normal
policy (at `BOOSTED_NICE` where permitted) until it has taken every batch sent
(`Recorder.boosted`): at SCHED_IDLE it would get no core at all while other work keeps
the machine busy, and what it has not written is what a crash loses.  Each batch
carries the time it was sent; the writer process publishes the stamp of the last batch
it has taken in a shared word, which the loop's side compares when it sends.  If the
recording process dies without `close` (SIGKILL), the writer process sees the pipe's
end, writes what it holds and finishes the file, noting ``"ended": "abandoned"`` in the
``recording`` metadata; what is lost is the last unsent batch (≤ `KICK_PERIOD_S`, and
where the loop translates, the `KICK_LEAVES` items or fewer the last send left).  If
both die, the file is unfinished and readable up to its last chunk: the last
`FLUSH_PERIOD_S` plus what waited unread (< 0.5 s).
"""

from __future__ import annotations

import collections
import contextlib
import fcntl
import json
import mmap
import os
import pickle
import select
import signal
import struct
import sys
import termios
import time
import weakref
from collections.abc import Callable, Iterable
from typing import Any

from servohil.telemetry.mcap_file import Block, McapFile, Messages
from servohil.telemetry.schemas import MESSAGE_ENCODING, SCHEMA_ENCODING, MsgSchema

FLUSH_PERIOD_S = 0.25  # with the lag bound below, a killed run loses < 0.5 s
KICK_PERIOD_S = 0.02  # a kick sends the batch once it is this old: ~50 pipe writes and
# writer wake-ups a second instead of 1000 (each wake-up costs the loop's CPU an IPI)
BATCH = 4096  # items: put sends at this size even without a kick (phases without kicks)
KICK_LEAVES = 16  # items a kick leaves untranslated at most (``encode_here``): the last
# two or three cycles' (six a cycle: five frames, the cycle), left for `idle`; older ones
# it translates and sends
BATCH_AGE_S = 0.2  # ... or when the batch is this old
BUFFER_CAP = 256 << 20  # bytes of pickled batches waiting for the pipe; beyond: dropped
LAG_BYTES = 256 << 10  # this much not yet taken by the writer process: it `lags`
BOOST_AFTER_S = 0.1  # a batch unread this long: the writer process runs at SCHED_OTHER
BOOSTED_NICE = -5  # ... at this nice where permitted: ahead of normal work (the hogs, a
# lockstep loop) until it has caught up; a realtime loop at SCHED_FIFO is ahead of it still
PIPE_SIZE = 1 << 20  # asked of the kernel (F_SETPIPE_SZ); capped by fs.pipe-max-size
CLOSE_TIMEOUT_S = 120.0  # for the writer process to write its backlog and finish
_F_SETPIPE_SZ = getattr(fcntl, "F_SETPIPE_SZ", 1031)
_HEADER = 12  # before each pickled batch: its length (4 bytes), when it was sent (8, ns)
READ_SIZE = 64 << 10  # the writer process takes at most this much at a time

Message = tuple[int, int, int, bytes]
"""(channel id, log_time ns, publish_time ns, payload); the MCAP sequence field gets the
message's index in the file, so frames of several channels can be merged in file order."""
Translate = Callable[[tuple], Iterable[Message | Block]]

_live: weakref.WeakSet[Recorder] = weakref.WeakSet()  # their pipe ends close in a new child


def _flat(data: dict[str, Any],
          default: Callable[[Any], Any] | None = None) -> dict[str, str]:
    """A metadata record's values: strings as they are, anything else as JSON."""
    return {k: v if isinstance(v, str) else json.dumps(v, sort_keys=True, default=default)
            for k, v in data.items()}


def _count(batch: list) -> int:
    """Items in a batch, a translated batch's records counted by their messages."""
    return sum(item[1].n if item[0] == "__records__" else 1 for item in batch)


def _unread(fd: int) -> int:
    """Bytes in the pipe the writer process has not read yet."""
    try:
        return struct.unpack("i", fcntl.ioctl(fd, termios.FIONREAD, b"\0\0\0\0"))[0]
    except OSError:
        return 0


def _set_policy(pid: int, policy: int) -> bool:
    """Another process' scheduling policy (priority 0); whether it took."""
    try:
        os.sched_setscheduler(pid, policy, os.sched_param(0))
    except (AttributeError, OSError):
        return False
    return True


def _background() -> None:
    """SCHED_IDLE for the writer process: the scheduler preempts it at once for any
    normal task that wakes (a loop answering a SYNC).  A merely niced writer is not
    preempted before its time slice ends under EEVDF, which delayed the loops by up to
    a slice (measured: SYNC period error p99 ~1.2 ms with nice 10, against ~0.2 ms
    without recording).  Nice 19 where SCHED_IDLE is not available."""
    try:
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    except (AttributeError, OSError):
        with contextlib.suppress(OSError):
            os.nice(19)



class Recorder:
    """One MCAP file, written by a writer process of its own."""

    def __init__(self, path: str, library: str, translate: Translate | None = None,
                 buffer_cap: int = BUFFER_CAP, compress: bool = True,
                 counts: Callable[[], dict] | None = None, encode_here: bool = False,
                 end_item: tuple | None = None) -> None:
        self.path = path
        self._file = open(path, "wb")  # noqa: SIM115 - closed in close()
        self._writer = McapFile(self._file, library, compress=compress)
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self.translate = translate
        self.counts = counts  # called where translate runs, at the end: extra stats
        self.encode_here = encode_here
        """Items are translated in this process (`idle`, `send`), not the writer process."""
        self.end_item = end_item
        """The item after which the translator holds nothing back (its batches made into
        messages): put by `close`, and translated by the writer process itself when the
        recording process died without closing."""
        self.cap = buffer_cap
        self.dropped = 0  # items
        self.backlog_max = 0  # bytes that waited for the pipe at most
        self.lags = False
        """The writer process is `LAG_BYTES` behind (as of the last batch sent).  A lockstep
        loop that polls for its peer then blocks instead, so the writer gets the core: a
        SCHED_IDLE writer runs only where no loop does, and polling loops left it none
        (a SIGKILL test found its log 1.8 s behind, against the ≤ 1 s promised)."""
        self.boosted = False
        """The writer process runs at the normal policy because it fell behind (from a
        batch unread for `BOOST_AFTER_S` until it has taken every batch sent); at
        SCHED_IDLE otherwise."""
        self.boosts = 0  # how many times it was
        self.behind_max_s = 0.0  # the longest a batch waited unread, as seen when sending
        self.written = 0  # messages (known in the parent only after close)
        self.errors: list[str] = []
        self._items: list = []
        self.append = self._items.append
        """`put` without its checks, for a loop whose own puts and kicks send (one builtin
        call: the controller's frames in lockstep, five a cycle); `idle` sends the batch
        once it is `BATCH_AGE_S` old, for the phases where nothing else does."""
        self._encoded = 0  # of _items, how many `idle` has translated into _records
        self._records = Messages()  # what they made
        self._batch: list = []  # records and other items, in order, for the next send
        self._sequence = 0  # messages translated here: each one's sequence number
        self._since = 0.0
        self._waiting: collections.deque[int] = collections.deque()  # stamps (monotonic
        # ns) of the batches sent and not yet known to be taken
        self._taken = mmap.mmap(-1, 8)  # shared with the writer process: the stamp of the
        # last batch it has taken
        self._out = bytearray()
        self._fd = -1
        self._result_fd = -1
        self._pid = 0
        self.closed = False
        self._stats: dict | None = None

    # --- set-up (before start) ----------------------------------------------------------

    def channel(self, topic: str, schema: MsgSchema) -> int:
        """The id of ``topic`` (registered on first use with ``schema``); before `start`."""
        if topic in self._channels:
            return self._channels[topic]
        if self._pid:
            raise RuntimeError("channels are registered before the recorder starts")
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
        flat = _flat(data)
        if self._pid:
            self.put(("__meta__", name, flat))
        else:
            self._writer.add_metadata(name, flat)

    def update(self, **attrs: Any) -> None:
        """Set attributes of the translator's object (``translate.__self__``) in the
        writer process, in order with the items around it."""
        if self._pid:
            self.put(("__set__", attrs))
        else:
            self._set(attrs)

    def start(self) -> Recorder:
        """Fork the writer process; from here on the parent only sends items."""
        self._file.flush()
        sys.stdout.flush()
        sys.stderr.flush()
        rfd, wfd = os.pipe()
        res_r, res_w = os.pipe()
        with contextlib.suppress(OSError):
            fcntl.fcntl(wfd, _F_SETPIPE_SZ, PIPE_SIZE)
        pid = os.fork()
        if pid == 0:  # the writer process
            code = 1
            try:
                os.close(wfd)
                os.close(res_r)
                for other in list(_live):  # their writers must see their parent's end
                    with contextlib.suppress(OSError):
                        os.close(other._fd)
                code = self._serve(rfd, res_w)
            finally:
                os._exit(code)
        os.close(rfd)
        os.close(res_w)
        os.set_blocking(wfd, False)
        self._fd, self._result_fd, self._pid = wfd, res_r, pid
        self._since = time.monotonic()
        _live.add(self)
        return self

    # --- the loop's side ----------------------------------------------------------------

    def put(self, item: tuple) -> None:
        items = self._items
        items.append(item)
        if len(items) >= BATCH or (self._pid and time.monotonic() - self._since > BATCH_AGE_S):
            self.send()

    def add(self, channel: int, log_time: int, data: bytes, publish_time: int) -> None:
        """A message the loop has made itself (``encode_here``): packed at once, after the
        messages of the items put before it, with the next sequence number."""
        if not self._pid or not self.encode_here:
            raise RuntimeError("messages are added to a started recorder that encodes here")
        if self._encoded < len(self._items):
            self._encode_rest()
        records = self._records
        records.add(channel, log_time, data, publish_time, self._sequence & 0xFFFFFFFF)
        self._sequence += 1
        if records.n >= BATCH or time.monotonic() - self._since > BATCH_AGE_S:
            self.send()

    @property
    def idle_work(self) -> Callable[[], bool] | None:
        """`idle` where there is such work (``encode_here``), else None."""
        return self.idle if self.encode_here else None

    def idle(self) -> bool:
        """The loop has time (it polls for a frame): translate one item (``encode_here``
        only); whether there was one.  The item is let go here too: freed at the send, a
        batch's items (their frames) took a piece longer than the wait the send begins.
        A batch `BATCH_AGE_S` old is sent first, for the phases where no put or kick
        sends (items only `append`ed)."""
        if not self.encode_here or not self._pid:
            return False
        if time.monotonic() - self._since > BATCH_AGE_S:
            self.send(whole=False)
        if self._encoded >= len(self._items):
            return False
        self._encode_to(self._encoded + 1)
        return True

    def _encode(self, item: tuple) -> None:
        kind = item[0]
        if kind == "__set__":
            self._set(item[1])
        elif kind in ("__meta__", "__close__"):  # for the writer process, in order
            self._cut()
            self._batch.append(item)
        else:
            self._sequence = self._records.add_all(self._messages(item), self._sequence)

    def _encode_to(self, end: int) -> None:
        """Translate the items up to ``end`` that `idle` has not reached, letting each go."""
        items = self._items
        for i in range(self._encoded, end):
            self._encode(items[i])
            items[i] = None
            self._encoded = i + 1

    def _encode_rest(self) -> None:
        """Translate what `idle` has not reached yet."""
        self._encode_to(len(self._items))

    def _cut(self) -> None:
        """The records so far into the batch."""
        if self._records.data:
            self._batch.append(("__records__", self._records))
            self._records = Messages()

    def _set(self, attrs: dict[str, Any]) -> None:
        owner = getattr(self.translate, "__self__", None)
        for k, v in attrs.items():
            setattr(owner, k, v)

    def _messages(self, item: tuple) -> Iterable[Message | Block]:
        """The item's messages ([] for a bad item: counted in `errors`, the recording goes on)."""
        try:
            return list(self.translate(item)) if self.translate is not None else [item]
        except Exception as exc:  # a bad item must not end the recording
            self.failed(exc)
            return []

    def failed(self, exc: Exception) -> None:
        """A message that could not be made: counted in `errors`, the recording goes on."""
        if len(self.errors) < 10:
            self.errors.append(f"{type(exc).__name__}: {exc}")

    def _take_items(self, whole: bool) -> list:
        """The items to send: as they are, or (``encode_here``) translated: all of them
        (``whole``), or all but the last `KICK_LEAVES` (those stay for `idle`, in order)."""
        if not self.encode_here:
            items = self._items.copy()
            self._items.clear()  # the same list: `append` stays bound to it
            return items
        self._encode_to(len(self._items) - (0 if whole else KICK_LEAVES))
        del self._items[:self._encoded]
        self._encoded = 0
        self._cut()
        batch, self._batch = self._batch, []
        return batch

    def kick(self) -> None:
        """The loop is about to wait: send the batch if it is `KICK_PERIOD_S` old (never
        blocks).  The last items `idle` has not translated yet (at most `KICK_LEAVES`)
        stay for it: translated here they would be one piece longer than the wait the
        kick begins."""
        if time.monotonic() - self._since >= KICK_PERIOD_S:
            self.send(whole=False)
        elif self._out:
            self._push()

    def send(self, whole: bool = True) -> None:
        """Hand the items so far to the writer process (never blocks); ``whole=False``
        (``encode_here``): all but the last `KICK_LEAVES` not yet translated."""
        if not self._pid:
            return
        if self.closed:  # the writer process is gone (or the file closed): count, forget
            self._cut()
            self.dropped += _count(self._batch) + len(self._items) - self._encoded
            self._items.clear()
            self._encoded, self._batch = 0, []
            return
        self._since = time.monotonic()
        items = self._take_items(whole) if (self._items or self._batch
                                            or self._records.data) else []
        if items:
            blob = pickle.dumps(items, protocol=pickle.HIGHEST_PROTOCOL)
            if len(self._out) + len(blob) > self.cap:
                self.dropped += _count(items)
            else:
                stamp = time.monotonic_ns()
                self._waiting.append(stamp)
                self._out += len(blob).to_bytes(4, "little")
                self._out += stamp.to_bytes(8, "little")
                self._out += blob
        if self._out:
            self._push()

    @property
    def backlog(self) -> int:
        """Bytes of batches waiting for the pipe (the writer process is behind)."""
        return len(self._out)

    def _push(self) -> None:
        self.backlog_max = max(self.backlog_max, len(self._out))
        try:
            n = os.write(self._fd, self._out)
        except BlockingIOError:  # the pipe is full
            self.lags = True
            self._boost_if_behind()
            return
        except OSError as exc:  # the writer process is gone: nothing can be recorded
            self._lost(f"writer process: {exc.strerror or exc}")
            return
        del self._out[:n]
        self.lags = len(self._out) + _unread(self._fd) > LAG_BYTES
        self._boost_if_behind()

    def behind_s(self) -> float:
        """How long the oldest batch the writer process has not taken has waited (0 when
        it has taken every batch sent)."""
        taken = int.from_bytes(self._taken[:8], "little")
        waiting = self._waiting
        while waiting and waiting[0] <= taken:
            waiting.popleft()
        return (time.monotonic_ns() - waiting[0]) * 1e-9 if waiting else 0.0

    def _boost_if_behind(self) -> None:
        behind = self.behind_s()
        self.behind_max_s = max(self.behind_max_s, behind)
        if not self.boosted and behind > BOOST_AFTER_S:
            self._boost(True)
        elif self.boosted and behind == 0.0:
            self._boost(False)

    def _boost(self, on: bool) -> None:
        """The writer process to the normal policy (``on``) or back to SCHED_IDLE: one
        system call, only when the lag crosses a bound."""
        if _set_policy(self._pid, os.SCHED_OTHER if on else os.SCHED_IDLE) or not on:
            self.boosted = on
            self.boosts += on
        if on and self.boosted:
            with contextlib.suppress(OSError):
                os.setpriority(os.PRIO_PROCESS, self._pid, BOOSTED_NICE)

    def _lost(self, why: str) -> None:
        if len(self.errors) < 10:
            self.errors.append(why)
        self._out.clear()
        self.closed = True

    # --- the writer process ---------------------------------------------------------------

    def _serve(self, rfd: int, result_fd: int) -> int:
        for sig in (signal.SIGINT, signal.SIGTERM):  # the parent decides when to stop
            signal.signal(sig, signal.SIG_IGN)
        _background()
        buf = bytearray()
        summary: dict | None = None
        ended, dropped = "abandoned", 0
        extra: dict | None = None  # the loop's errors and counts (``encode_here``)
        next_flush = time.monotonic() + FLUSH_PERIOD_S
        try:
            while True:
                wait = max(0.0, next_flush - time.monotonic())
                ready, _, _ = select.select([rfd], [], [], wait)
                if ready:
                    chunk = os.read(rfd, READ_SIZE)
                    if not chunk:
                        break
                    buf += chunk
                    start = 0
                    while len(buf) - start >= _HEADER:
                        n = int.from_bytes(buf[start:start + 4], "little")
                        if len(buf) - start - _HEADER < n:
                            break
                        stamp = buf[start + 4:start + _HEADER]
                        items = pickle.loads(buf[start + _HEADER:start + _HEADER + n])
                        start += _HEADER + n
                        for item in items:
                            kind = item[0]
                            if kind == "__meta__":
                                self._writer.add_metadata(item[1], item[2])
                            elif kind == "__set__":
                                self._set(item[1])
                            elif kind == "__records__":
                                self._writer.add_records(item[1])
                                self.written += item[1].n
                            elif kind == "__close__":
                                summary, dropped, ended = item[1], item[2], "closed"
                                extra = item[3]
                            else:
                                self._add(item)
                        self._taken[:8] = stamp
                    del buf[:start]
                if time.monotonic() >= next_flush:
                    self._writer.flush()
                    next_flush = time.monotonic() + FLUSH_PERIOD_S
        except Exception as exc:  # finish the file with what it holds
            self.errors.append(f"writer process: {type(exc).__name__}: {exc}")
            ended = "writer failed"
        if ended == "abandoned" and self.end_item is not None and not self.encode_here:
            self._add(self.end_item)  # what the translator held back of the items it had
        stats = {"messages": self.written, "dropped": dropped, "errors": self.errors,
                 "ended": ended}
        if extra is not None:
            stats.update(extra, errors=extra["errors"] + self.errors)
        elif not self.encode_here:
            stats.update(self._counts())
        try:
            if summary is not None:
                self._writer.add_metadata("summary", summary)
            self._writer.add_metadata("recording", _flat(stats))
            self._writer.finish()
            self._file.close()
        except (OSError, ValueError) as exc:
            stats["errors"] = [*self.errors, f"finishing the file: {exc}"]
        with contextlib.suppress(OSError):
            os.write(result_fd, json.dumps(stats).encode())
        return 0

    def _counts(self) -> dict:
        """The translator's own counts (`counts`), where translate runs; a failure is
        recorded in `errors`, not raised: the file matters more than a count."""
        if self.counts is None:
            return {}
        try:
            return self.counts()
        except Exception as exc:
            self.errors.append(f"counts: {type(exc).__name__}: {exc}")
            return {}

    def _add(self, item: tuple) -> None:
        self.written = self._writer.add_all(self._messages(item), self.written)

    # --- end --------------------------------------------------------------------------------

    def close(self, summary: dict | None = None) -> dict:
        """Send what is queued and the summary; wait for the writer process to write the
        index and finish the file.  Returns the recording's counts: path, messages,
        dropped, errors (and the translator's own counts)."""
        if self._stats is not None:
            return self._stats
        if not self._pid:  # never started: write here
            if self.end_item is not None:
                self._items.append(self.end_item)
            for item in self._items:
                self._add(item)
            self._items.clear()
            with contextlib.suppress(OSError, ValueError):
                if summary is not None:
                    self.metadata("summary", summary)
                self.metadata("recording", {"messages": self.written,
                                            "dropped": self.dropped, "errors": self.errors})
                self._writer.finish()
            self._file.close()
            self.closed = True
            self._stats = self.stats()
            return self._stats
        # the loop is over: nothing left to protect from the writer, and a SCHED_IDLE
        # writer gets no core at all while anything else on the machine is busy (under two
        # CPU hogs a lockstep run's emulator did not finish its file within 10 s)
        _set_policy(self._pid, os.SCHED_OTHER)
        flat = None if summary is None else _flat(summary, default=str)
        if not self.closed:
            extra = None
            if self.end_item is not None:
                self.put(self.end_item)
            if self.encode_here:
                self._encode_rest()  # the counts below include them
                extra = {**self._counts(), "errors": list(self.errors)}
            self._items.append(("__close__", flat, self.dropped, extra))
            self.send()
            if self._out and not self.closed:
                os.set_blocking(self._fd, True)
                with contextlib.suppress(OSError):
                    os.write(self._fd, self._out)  # blocking: writes it all
                self._out.clear()
        with contextlib.suppress(OSError):
            os.close(self._fd)
        self._file.close()  # the parent's handle; its buffer was flushed before the fork
        self.closed = True
        _live.discard(self)
        result = self._result(CLOSE_TIMEOUT_S)
        stats: dict[str, Any] = {"path": self.path, "messages": 0, "dropped": self.dropped,
                 "errors": list(self.errors)}
        if result is None:
            stats["errors"].append("the writer process did not finish the file")
        else:
            stats.update(result)
            stats["dropped"] = self.dropped
            if not self.encode_here:  # else the writer process' list has ours already
                stats["errors"] = list(self.errors) + list(result.get("errors", []))
        stats.pop("ended", None)
        stats["backlog_max_bytes"] = self.backlog_max
        stats["writer_boosts"] = self.boosts
        stats["writer_behind_max_s"] = round(self.behind_max_s, 3)
        self.written = stats["messages"]
        self._stats = stats
        return stats

    def _result(self, timeout: float) -> dict | None:
        data = bytearray()
        end = time.monotonic() + timeout
        try:
            while True:
                left = end - time.monotonic()
                if left <= 0:
                    os.kill(self._pid, signal.SIGKILL)
                    break
                ready, _, _ = select.select([self._result_fd], [], [], left)
                if not ready:
                    continue
                chunk = os.read(self._result_fd, 65536)
                if not chunk:
                    break
                data += chunk
        finally:
            os.close(self._result_fd)
            with contextlib.suppress(ChildProcessError):
                os.waitpid(self._pid, 0)
        try:
            return json.loads(data) if data else None
        except ValueError:
            return None

    def stats(self) -> dict:
        if self._stats is not None:
            return self._stats
        return {"path": self.path, "messages": self.written, "dropped": self.dropped,
                "errors": self.errors}
