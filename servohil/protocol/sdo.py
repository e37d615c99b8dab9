"""SDO server state machine (CiA 301 expedited and segmented transfer) over an OdValues store.

Pure: `SdoServer.handle` takes one 8-byte request payload and returns the response payload
(or None when there is nothing to answer). The owner moves frames (frames.py) and sets
`operational` from its NMT state; `refuse` lets it turn a write down (an abort code) and
`written` tells it of every write stored.  Block transfer is not offered: its command
specifiers answer 0x05040001, which a client takes as "use segmented".
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

from servohil.protocol.od import OdEntry, OdValues, Value, decode_value, encode_value
from servohil.protocol.pdo import pdo_write_refusal
from servohil.protocol.sdo_abort import AbortCode, SdoAbort

# Client command specifiers (bits 7-5 of byte 0) and server command specifiers.
CCS_DOWNLOAD_SEGMENT = 0
CCS_INITIATE_DOWNLOAD = 1
CCS_INITIATE_UPLOAD = 2
CCS_UPLOAD_SEGMENT = 3
CCS_ABORT = 4
SCS_UPLOAD_SEGMENT = 0
SCS_DOWNLOAD_SEGMENT = 1
SCS_INITIATE_UPLOAD = 2
SCS_INITIATE_DOWNLOAD = 3
CS_ABORT = 4

TOGGLE = 0x10
EXPEDITED = 0x02
SIZE_INDICATED = 0x01
NO_MORE_SEGMENTS = 0x01
SEGMENT_BYTES = 7
MAX_DOWNLOAD_BYTES = 1024

RefuseHook = Callable[[int, int, Value], AbortCode | None]
"""refuse(index, subindex, value): asked before a checked value is stored; an abort code
turns the write down."""
WrittenHook = Callable[[int, int, Value], None]
"""written(index, subindex, value): told after the value is stored."""


def mux(index: int, subindex: int) -> bytes:
    """The 3-byte multiplexer (index little-endian, subindex) of SDO initiate frames."""
    return index.to_bytes(2, "little") + bytes((subindex,))


def abort_payload(index: int, subindex: int, code: int) -> bytes:
    """An abort transfer payload."""
    return bytes((CS_ABORT << 5,)) + mux(index, subindex) + code.to_bytes(4, "little")


@dataclass
class _Transfer:
    """A segmented transfer in progress."""

    upload: bool
    index: int
    subindex: int
    toggle: int = 0
    data: bytearray = field(default_factory=bytearray)
    size: int | None = None


class SdoServer:
    """One node's SDO server: requests in, responses out, values checked and stored."""

    def __init__(
        self, values: OdValues, node_id: int | None = None, refuse: RefuseHook | None = None,
        written: WrittenHook | None = None,
    ) -> None:
        self.values = values
        self.node_id = values.node_id if node_id is None else node_id
        self.refuse = refuse
        self.written = written
        self.operational = False
        """Set while NMT operational: PDO mapping then cannot change (0x08000022)."""
        self._transfer: _Transfer | None = None

    def handle(self, request: bytes) -> bytes | None:
        """Process one request payload; the 8-byte response, or None (abort or not 8 bytes)."""
        if len(request) != 8:
            return None
        ccs = request[0] >> 5
        index = int.from_bytes(request[1:3], "little")
        subindex = request[3]
        try:
            if ccs == CCS_INITIATE_UPLOAD:
                return self._initiate_upload(index, subindex)
            if ccs == CCS_UPLOAD_SEGMENT:
                return self._upload_segment(request[0])
            if ccs == CCS_INITIATE_DOWNLOAD:
                return self._initiate_download(request, index, subindex)
            if ccs == CCS_DOWNLOAD_SEGMENT:
                return self._download_segment(request)
            if ccs == CCS_ABORT:
                self._transfer = None
                return None
            raise SdoAbort(AbortCode.COMMAND_SPECIFIER_INVALID, index, subindex)
        except SdoAbort as abort:
            self._transfer = None
            return abort_payload(abort.index, abort.subindex, abort.code)

    # --- direct access, as an SDO transfer would see it --------------------------------

    def read(self, index: int, subindex: int) -> bytes:
        """The encoded value of an entry, checked as an SDO upload (SdoAbort on refusal)."""
        entry = self._entry(index, subindex)
        if not entry.access.readable:
            raise SdoAbort(AbortCode.READ_OF_WRITE_ONLY, index, subindex)
        if (index, subindex) in self.values.unset:
            # what canopen's LocalNode and drives that leave an entry empty answer
            raise SdoAbort(AbortCode.RESOURCE_NOT_AVAILABLE, index, subindex)
        return encode_value(entry.data_type, self.values.get(index, subindex))

    def write(self, index: int, subindex: int, data: bytes) -> None:
        """Check and store encoded `data`, as an SDO download would (SdoAbort on refusal)."""
        entry = self._writable_entry(index, subindex)
        try:
            value = decode_value(entry.data_type, data)
        except ValueError:
            raise SdoAbort(AbortCode.DATA_TYPE_LENGTH_MISMATCH, index, subindex) from None
        refusal: AbortCode | None = None
        if isinstance(value, int | float):
            low, high = entry.limits()
            if value > high:
                refusal = AbortCode.VALUE_TOO_HIGH
            elif value < low:
                refusal = AbortCode.VALUE_TOO_LOW
            elif isinstance(value, int):
                refusal = pdo_write_refusal(self.values, index, subindex, value,
                                            operational=self.operational)
        if refusal is None and self.refuse is not None:
            refusal = self.refuse(index, subindex, value)
        if refusal is not None:
            raise SdoAbort(refusal, index, subindex)
        self.values.set(index, subindex, value)
        if self.written is not None:
            self.written(index, subindex, value)

    def _entry(self, index: int, subindex: int) -> OdEntry:
        od = self.values.od
        if not od.has_index(index):
            raise SdoAbort(AbortCode.OBJECT_DOES_NOT_EXIST, index, subindex)
        if (index, subindex) not in od:
            raise SdoAbort(AbortCode.SUBINDEX_DOES_NOT_EXIST, index, subindex)
        return od[(index, subindex)]

    def _writable_entry(self, index: int, subindex: int) -> OdEntry:
        entry = self._entry(index, subindex)
        if not entry.access.writable:
            raise SdoAbort(AbortCode.WRITE_TO_READ_ONLY, index, subindex)
        return entry

    # --- upload ------------------------------------------------------------------------

    def _initiate_upload(self, index: int, subindex: int) -> bytes:
        data = self.read(index, subindex)
        if 1 <= len(data) <= 4:
            self._transfer = None
            command = SCS_INITIATE_UPLOAD << 5 | (4 - len(data)) << 2 | EXPEDITED | SIZE_INDICATED
            return bytes((command,)) + mux(index, subindex) + data.ljust(4, b"\x00")
        self._transfer = _Transfer(
            upload=True, index=index, subindex=subindex, data=bytearray(data)
        )
        command = SCS_INITIATE_UPLOAD << 5 | SIZE_INDICATED
        return bytes((command,)) + mux(index, subindex) + len(data).to_bytes(4, "little")

    def _upload_segment(self, command: int) -> bytes:
        transfer = self._expect(upload=True)
        toggle = command & TOGGLE
        if toggle != transfer.toggle:
            raise SdoAbort(AbortCode.TOGGLE_BIT_NOT_ALTERNATED, transfer.index, transfer.subindex)
        chunk = bytes(transfer.data[:SEGMENT_BYTES])
        del transfer.data[:SEGMENT_BYTES]
        last = not transfer.data
        transfer.toggle ^= TOGGLE
        if last:
            self._transfer = None
        response = (
            SCS_UPLOAD_SEGMENT << 5
            | toggle
            | (SEGMENT_BYTES - len(chunk)) << 1
            | (NO_MORE_SEGMENTS if last else 0)
        )
        return bytes((response,)) + chunk.ljust(SEGMENT_BYTES, b"\x00")

    # --- download ----------------------------------------------------------------------

    def _initiate_download(self, request: bytes, index: int, subindex: int) -> bytes:
        self._transfer = None
        command = request[0]
        entry = self._writable_entry(index, subindex)
        if command & EXPEDITED:
            if command & SIZE_INDICATED:
                data = request[4 : 8 - ((command >> 2) & 0x3)]
            else:
                data = request[4 : 4 + min(4, entry.data_type.size or 4)]
            self.write(index, subindex, data)
        else:
            size = int.from_bytes(request[4:8], "little") if command & SIZE_INDICATED else None
            fixed = entry.data_type.size
            if size is not None and fixed is not None and size != fixed:
                raise SdoAbort(AbortCode.DATA_TYPE_LENGTH_MISMATCH, index, subindex)
            if size is not None and size > MAX_DOWNLOAD_BYTES:
                raise SdoAbort(AbortCode.OUT_OF_MEMORY, index, subindex)
            self._transfer = _Transfer(upload=False, index=index, subindex=subindex, size=size)
        return bytes((SCS_INITIATE_DOWNLOAD << 5,)) + mux(index, subindex) + bytes(4)

    def _download_segment(self, request: bytes) -> bytes:
        transfer = self._expect(upload=False)
        command = request[0]
        toggle = command & TOGGLE
        if toggle != transfer.toggle:
            raise SdoAbort(AbortCode.TOGGLE_BIT_NOT_ALTERNATED, transfer.index, transfer.subindex)
        transfer.data += request[1 : 8 - ((command >> 1) & 0x7)]
        transfer.toggle ^= TOGGLE
        if command & NO_MORE_SEGMENTS:
            self._transfer = None
            if transfer.size is not None and len(transfer.data) != transfer.size:
                raise SdoAbort(
                    AbortCode.DATA_TYPE_LENGTH_MISMATCH, transfer.index, transfer.subindex
                )
            self.write(transfer.index, transfer.subindex, bytes(transfer.data))
        elif len(transfer.data) > (transfer.size or MAX_DOWNLOAD_BYTES):
            raise SdoAbort(AbortCode.DATA_TYPE_LENGTH_MISMATCH, transfer.index, transfer.subindex)
        return bytes((SCS_DOWNLOAD_SEGMENT << 5 | toggle,)) + bytes(7)

    def _expect(self, *, upload: bool) -> _Transfer:
        transfer = self._transfer
        if transfer is None or transfer.upload is not upload:
            index, subindex = (transfer.index, transfer.subindex) if transfer else (0, 0)
            raise SdoAbort(AbortCode.COMMAND_SPECIFIER_INVALID, index, subindex)
        return transfer
