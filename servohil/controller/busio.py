"""The master's side of the bus: counted sends, filtered receives, blocking SDO transfers.

On the multicast bus every process hears its own frames: the kernel drops the echoes of
the COB-IDs the master sends (`echo_filter`, `MasterPort.own`); the master keeps only
what a CANopen master consumes (TPDO 0x180+id, SDO responses 0x580+id, EMCY 0x080+id,
heartbeat/boot-up 0x700+id of its drives) and counts the rest by class, so a
foreign or malformed frame is never fatal.
"""

from __future__ import annotations

import time
from collections import Counter, deque
from collections.abc import Callable, Iterable

import can

from servohil.errors import ServohilError
from servohil.protocol import echo_filter, frames
from servohil.protocol.bus import recv_polling
from servohil.protocol.emcy import decode_emcy
from servohil.protocol.od import DataType, Value
from servohil.protocol.sdo import abort_payload
from servohil.protocol.sdo_abort import AbortCode, SdoAbort
from servohil.protocol.sdo_client import RemoteSdoAbort, SdoDownload, SdoUpload

MASTER_NODE_ID = 0x7F  # the master's heartbeat is 0x77F
SDO_TIMEOUT_S = 0.5
SDO_RETRIES = 3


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
        self.nodes = frozenset(node_ids)
        self.sent: Counter[str] = Counter()
        self.received: Counter[str] = Counter()
        self.ignored: Counter[str] = Counter()
        self.bad: Counter[str] = Counter()
        self.sdo_responses: dict[int, deque[bytes]] = {n: deque() for n in self.nodes}
        self.emcy: list[tuple[float, int, int]] = []  # (time, node, code)
        self.heartbeats: dict[int, tuple[float, int]] = {}  # node -> (time, NMT state)
        self.bootups: set[int] = set()
        self.heartbeat_period: float | None = None  # set to produce the master's heartbeat
        self._next_beat = 0.0
        self.syncs = 0  # SYNCs sent: the lockstep time base of the recording
        self.on_frame: Callable[[tuple], None] | None = None
        """Raw-frame hook, given ("tx"|"rx", perf_counter, syncs, message) per frame."""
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

    def send(self, msg: can.Message) -> None:
        self.bus.send(msg)
        cob = msg.arbitration_id
        if cob == frames.SYNC_COB_ID:
            self.syncs += 1
        self.sent[cob_class(cob)] += 1
        if self.on_frame is not None:
            self.on_frame(("tx", time.perf_counter(), self.syncs, msg))

    def recv(self, timeout: float, want: tuple[str, ...] = ("tpdo1",),
             spin: float = 0.0) -> can.Message | None:
        """Next consumed frame of a class in ``want``, or None when ``timeout`` passes.

        SDO responses, EMCY and heartbeats are always book-kept as they pass.  ``spin``:
        poll the bus without blocking for up to this long first (`spin_recv`).
        """
        deadline = time.monotonic() + timeout
        while True:
            self.beat()
            now = time.monotonic()
            left = deadline - now
            wait = left if self.heartbeat_period is None else min(left, self._next_beat - now)
            msg = recv_polling(self.bus, max(wait, 0.0), spin)
            if msg is not None and self._consume(msg) in want:
                return msg
            if msg is None and wait >= left:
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
            msg = self.bus.recv(timeout=0.0)
            if msg is None:
                return tpdos
            if self._consume(msg) == "tpdo1":
                tpdos += 1

    # --- SDO (expedited and segmented, CiA 301 7.2.4) ----------------------------------

    def _exchange(self, node: int, request: bytes) -> bytes:
        queue = self.sdo_responses[node]
        for _attempt in range(SDO_RETRIES):
            queue.clear()
            self.send(frames.encode_sdo_request(node, request))
            deadline = time.monotonic() + SDO_TIMEOUT_S
            while not queue and time.monotonic() < deadline:
                self.recv(deadline - time.monotonic(), want=("sdo_tx",))
            if queue:
                return queue.popleft()
        raise ServohilError(f"node {node}: no SDO response after {SDO_RETRIES} tries of "
                            f"{SDO_TIMEOUT_S:g} s (is the drive on this bus?)")

    def _transfer(self, node: int, transfer: SdoUpload | SdoDownload) -> None:
        request = transfer.request()
        while request is not None:
            response = self._exchange(node, request)
            try:
                request = transfer.feed(response)
            except RemoteSdoAbort as exc:
                raise ServohilError(f"node {node}: SDO 0x{transfer.index:04X}:"
                                    f"{transfer.subindex} aborted by the drive: "
                                    f"0x{exc.code:08X} {_abort_name(exc.code)}") from None
            except SdoAbort as exc:
                self.send(frames.encode_sdo_request(
                    node, abort_payload(transfer.index, transfer.subindex, exc.code)))
                raise ServohilError(f"node {node}: SDO 0x{transfer.index:04X}:"
                                    f"{transfer.subindex}: bad response, aborted "
                                    f"(0x{exc.code:08X})") from None

    def read(self, node: int, index: int, subindex: int, data_type: DataType) -> Value:
        t = SdoUpload(index, subindex)
        self._transfer(node, t)
        return t.value(data_type)

    def write(self, node: int, index: int, subindex: int, data_type: DataType,
              value: Value) -> None:
        self._transfer(node, SdoDownload.of_value(index, subindex, data_type, value))


def _abort_name(code: int) -> str:
    try:
        return AbortCode(code).name.lower().replace("_", " ")
    except ValueError:
        return "unknown abort code"
