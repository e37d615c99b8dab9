"""The master's side of the bus: counted sends, filtered receives, blocking SDO transfers.

On the multicast bus every process hears its own frames: the kernel drops the echoes of
the COB-IDs the master sends (`echo_filter`, `MasterPort.own`); the master keeps only
what a CANopen master consumes (TPDO 0x180+id, SDO responses 0x580+id, EMCY 0x080+id,
heartbeat/boot-up 0x700+id of its drives) and counts the rest by class, so a
foreign or malformed frame is never fatal.

No exception of python-can leaves this module: a send that fails (ENOBUFS when the
interface's transmit queue is full, bus-off, any `CanError` or `OSError`) is retried for
up to `SEND_RETRY_S`, then counted and reported by the return value and `send_failures`;
a receive that fails is counted and waited out.  The stop sequence relies on it.
"""

from __future__ import annotations

import time
from collections import Counter, deque
from collections.abc import Callable, Iterable

import can

from servohil.errors import ServohilError
from servohil.protocol import echo_filter, frames
from servohil.protocol.bus import Poller
from servohil.protocol.emcy import decode_emcy
from servohil.protocol.objects import describe
from servohil.protocol.od import DataType, Value
from servohil.protocol.sdo import abort_payload
from servohil.protocol.sdo_abort import AbortCode, SdoAbort, abort_text
from servohil.protocol.sdo_client import RemoteSdoAbort, SdoDownload, SdoUpload

MASTER_NODE_ID = 0x7F  # the master's heartbeat is 0x77F
SDO_TIMEOUT_S = 0.5
SDO_RETRIES = 3
SEND_RETRY_S = 0.005
"""How long a failed send is retried: a full transmit queue drains a frame per ~0.1 ms at
1 Mbit/s; a bus that stays refused longer is reported, not waited for."""
SEND_RETRIES = 5  # at least this many retries, however long a loaded machine sleeps
RECV_ERROR_PAUSE_S = 0.001
ABSENT = frozenset({AbortCode.OBJECT_DOES_NOT_EXIST, AbortCode.SUBINDEX_DOES_NOT_EXIST})
"""The aborts that say an optional entry is not there."""


class SdoError(ServohilError):
    """An SDO transfer that failed: aborted by the drive (`code`), or no response (None)."""

    def __init__(self, message: str, node: int, index: int, subindex: int,
                 code: int | None) -> None:
        super().__init__(message)
        self.node, self.index, self.subindex, self.code = node, index, subindex, code

    @property
    def absent(self) -> bool:
        """The drive says the entry does not exist."""
        return self.code in ABSENT


def cob_class(cob_id: int) -> str:
    """The CANopen function of a COB-ID (predefined connection set, CiA 301 7.3.5)."""
    if cob_id == 0x000:
        return "nmt"
    if cob_id == 0x080:
        return "sync"
    return _FUNCTION.get(cob_id & 0x780, "other")


_FUNCTION = {0x080: "emcy", 0x180: "tpdo1", 0x200: "rpdo1", 0x280: "tpdo2", 0x300: "rpdo2",
             0x580: "sdo_tx", 0x600: "sdo_rx", 0x700: "heartbeat"}


class MasterPort:
    """A python-can bus as the master sees it."""

    def __init__(self, bus: can.BusABC, node_ids: Iterable[int]) -> None:
        self.bus = bus
        self._poller = Poller()
        self.nodes = frozenset(node_ids)
        self.sent: Counter[str] = Counter()
        self.received: Counter[str] = Counter()
        self.ignored: Counter[str] = Counter()
        self.bad: Counter[str] = Counter()
        self.send_failures: Counter[str] = Counter()  # class -> sends given up
        self.bus_errors: Counter[str] = Counter()  # python-can's complaints, by text
        self.sdo_responses: dict[int, deque[bytes]] = {n: deque() for n in self.nodes}
        self.emcy: list[tuple[float, int, int]] = []  # (time, node, code)
        self.heartbeats: dict[int, tuple[float, int]] = {}  # node -> (time, NMT state)
        self.heard: dict[int, float] = {}  # node -> monotonic time of its last frame
        self.bootups: set[int] = set()
        self.heartbeat_period: float | None = None  # set to produce the master's heartbeat
        self._next_beat = 0.0
        self.syncs = 0  # SYNCs sent: the lockstep time base of the recording
        self.sdo_timeout = SDO_TIMEOUT_S
        self.sdo_retries = SDO_RETRIES
        self.sdo_log: list[tuple[str, int, int, int]] | None = None
        """When a list: every SDO transfer done, ("read"|"write", node, index, subindex)."""
        self.on_frame: Callable[[tuple], None] | None = None
        """Raw-frame hook, given ("tx"|"rx", perf_counter, syncs, message) per frame."""
        self.on_idle: Callable[[], bool] | None = None
        """Work done between two polls for a frame (the recording's, `Poller.idle`)."""
        self.own: frozenset[int] = frozenset()
        self.echo_filter = False
        self.sends_also(())

    def sends_also(self, cob_ids: Iterable[int]) -> None:
        """Add COB-IDs to those this master sends (its own, never consumed): on a multicast
        bus the kernel drops their echoes (`echo_filter`)."""
        own = {frames.NMT_COB_ID, frames.SYNC_COB_ID, frames.HEARTBEAT_BASE + MASTER_NODE_ID}
        for n in self.nodes:
            own |= {0x200 + n, 0x600 + n}
        self.own = frozenset(own | self.own | set(cob_ids))
        self.echo_filter = echo_filter.drop_own(self.bus, self.own)

    def beat(self) -> None:
        """Send the master's heartbeat (0x77F, operational) when it is due."""
        if self.heartbeat_period is None:
            return
        now = time.monotonic()
        if now >= self._next_beat:
            self.send(frames.encode_heartbeat(MASTER_NODE_ID, frames.NmtState.OPERATIONAL))
            self._next_beat = now + self.heartbeat_period

    def send(self, msg: can.Message) -> bool:
        """Send one frame; False (counted in `send_failures`) if the bus refused it for
        `SEND_RETRY_S`.  Never raises."""
        cob = msg.arbitration_id
        try:
            self.bus.send(msg)
        except (can.CanError, OSError) as exc:
            if not self._retry_send(msg, exc):
                self.send_failures[cob_class(cob)] += 1
                return False
        if cob == frames.SYNC_COB_ID:
            self.syncs += 1
        self.sent[cob_class(cob)] += 1
        if self.on_frame is not None:
            self.on_frame(("tx", time.perf_counter(), self.syncs, msg))
        return True

    def _retry_send(self, msg: can.Message, exc: Exception) -> bool:
        self._bus_error("send", exc)
        end = time.monotonic() + SEND_RETRY_S
        for attempt in range(1_000_000):
            if attempt >= SEND_RETRIES and time.monotonic() >= end:
                break
            time.sleep(1e-4)
            try:
                self.bus.send(msg)
                return True
            except (can.CanError, OSError) as again:
                exc = again
        self._bus_error("send", exc)
        return False

    def _bus_error(self, what: str, exc: Exception) -> None:
        text = " ".join(str(exc).split()) or type(exc).__name__
        self.bus_errors[f"{what}: {text}"[:120]] += 1

    def nmt(self, command: frames.NmtCommand, node: int) -> bool:
        """An NMT command to one node (0: every node on the bus)."""
        return self.send(frames.encode_nmt(command, node))

    def _recv(self, timeout: float, spin: float) -> can.Message | None:
        try:
            self._poller.idle = self.on_idle
            return self._poller.recv(self.bus, timeout, spin)
        except (can.CanError, OSError) as exc:
            self._bus_error("receive", exc)
            time.sleep(min(RECV_ERROR_PAUSE_S, max(timeout, 0.0)))
            return None

    def recv(self, timeout: float, want: tuple[str, ...] = ("tpdo1",),
             spin: float = 0.0) -> can.Message | None:
        """Next consumed frame of a class in ``want``, or None when ``timeout`` passes.

        SDO responses, EMCY and heartbeats are always book-kept as they pass.  ``spin``:
        poll the bus without blocking for up to this long first, while that pays (`Poller`).
        """
        deadline = time.monotonic() + timeout
        while True:
            self.beat()
            now = time.monotonic()
            left = deadline - now
            wait = left if self.heartbeat_period is None else min(left, self._next_beat - now)
            msg = self._recv(max(wait, 0.0), spin)
            if msg is not None and self._consume(msg) in want:
                return msg
            if msg is None and wait >= left and time.monotonic() >= deadline:
                return None
            if left <= 0:
                return None

    def _consume(self, msg: can.Message) -> str | None:
        """The class of a frame we consume (after book-keeping it), else None."""
        if self.on_frame is not None:
            self.on_frame(("rx", time.perf_counter(), self.syncs, msg))
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            self.bad["error/remote/extended frame"] += 1
            return None
        cob = msg.arbitration_id
        node = cob & 0x7F
        kind = cob_class(cob)
        if node not in self.nodes or kind not in ("tpdo1", "sdo_tx", "emcy", "heartbeat"):
            self.ignored[kind] += 1  # our own echoes, other nodes, other services
            return None
        self.received[kind] += 1
        self.heard[node] = time.monotonic()
        try:
            if kind == "tpdo1":
                return kind
            if kind == "sdo_tx":
                self.sdo_responses[node].append(frames.decode_sdo_response(msg)[1])
            elif kind == "emcy":
                self.emcy.append((time.monotonic(), node, decode_emcy(msg).code))
            else:
                hb = frames.decode_heartbeat(msg)
                if hb.state == frames.NmtState.BOOT_UP:
                    self.bootups.add(node)
                self.heartbeats[node] = (time.monotonic(), int(hb.state))
        except frames.FrameError as exc:
            self.bad[f"{kind}: {exc}"] += 1
            return None
        return kind

    def drain(self) -> int:
        """Book-keep whatever is waiting, without blocking; the number of TPDOs among it.

        Called just before a SYNC, those TPDOs answer an older SYNC: they are dropped.
        """
        tpdos = 0
        while True:
            msg = self._recv(0.0, 0.0)
            if msg is None:
                return tpdos
            if self._consume(msg) == "tpdo1":
                tpdos += 1

    # --- SDO (expedited and segmented, CiA 301 7.2.4) ----------------------------------

    def _exchange(self, node: int, request: bytes, index: int, subindex: int,
                  timeout: float, tries: int) -> bytes:
        """The server's response to ``request``; after each try that timed out the
        transfer is aborted (0x05040000, CiA 301) before the next."""
        queue = self.sdo_responses[node]
        for _attempt in range(tries):
            queue.clear()
            if not self.send(frames.encode_sdo_request(node, request)):
                raise SdoError(f"node {node}: SDO request for {describe(index, subindex)} not "
                               "sent: the bus refused it", node, index, subindex, None)
            deadline = time.monotonic() + timeout
            while not queue and time.monotonic() < deadline:
                self.recv(deadline - time.monotonic(), want=("sdo_tx",))
            if queue:
                return queue.popleft()
            self.send(frames.encode_sdo_request(
                node, abort_payload(index, subindex, AbortCode.SDO_PROTOCOL_TIMED_OUT)))
        raise SdoError(f"node {node}: no SDO response to {describe(index, subindex)} after "
                       f"{tries} tr{'y' if tries == 1 else 'ies'} of {timeout:g} s "
                       "(is the drive on this bus?)", node, index, subindex, None)

    def _transfer(self, node: int, transfer: SdoUpload | SdoDownload, what: str,
                  timeout: float | None, tries: int | None) -> None:
        index, sub = transfer.index, transfer.subindex
        if self.sdo_log is not None:
            self.sdo_log.append((what, node, index, sub))
        request: bytes | None = transfer.request()
        while request is not None:
            response = self._exchange(node, request, index, sub,
                                      self.sdo_timeout if timeout is None else timeout,
                                      self.sdo_retries if tries is None else tries)
            try:
                request = transfer.feed(response)
            except RemoteSdoAbort as exc:
                raise SdoError(f"node {node}: SDO {what} {describe(index, sub)} aborted by "
                               f"the drive: 0x{exc.code:08X} {abort_text(exc.code)}",
                               node, index, sub, exc.code) from None
            except SdoAbort as exc:
                self.send(frames.encode_sdo_request(node, abort_payload(index, sub, exc.code)))
                raise SdoError(f"node {node}: SDO {what} {describe(index, sub)}: bad "
                               f"response, aborted (0x{exc.code:08X} {abort_text(exc.code)})",
                               node, index, sub, exc.code) from None

    def read(self, node: int, index: int, subindex: int, data_type: DataType, *,
             timeout: float | None = None, tries: int | None = None) -> Value:
        t = SdoUpload(index, subindex)
        self._transfer(node, t, "read", timeout, tries)
        try:
            return t.value(data_type)
        except ValueError as exc:
            raise SdoError(f"node {node}: SDO read {describe(index, subindex)}: {exc} "
                           f"(expected {data_type.name})", node, index, subindex,
                           AbortCode.DATA_TYPE_LENGTH_MISMATCH) from None

    def write(self, node: int, index: int, subindex: int, data_type: DataType,
              value: Value, *, timeout: float | None = None, tries: int | None = None) -> None:
        self._transfer(node, SdoDownload.of_value(index, subindex, data_type, value), "write",
                       timeout, tries)
