"""Pure SDO client transfers for the master side: requests out, responses in, no I/O.

    transfer = SdoUpload(0x1008, 0)
    request = transfer.request()
    while request is not None:
        request = transfer.feed(exchange(request))   # the caller moves the frames
    name = transfer.data

`feed` raises `RemoteSdoAbort` when the server aborted, and `SdoAbort` when the response
breaks the protocol; then the caller should send `abort_payload(...)` to the server.
"""

from __future__ import annotations

from servohil.protocol.od import DataType, Value, decode_value, encode_value
from servohil.protocol.sdo import (
    CCS_DOWNLOAD_SEGMENT,
    CCS_INITIATE_DOWNLOAD,
    CCS_INITIATE_UPLOAD,
    CCS_UPLOAD_SEGMENT,
    CS_ABORT,
    EXPEDITED,
    NO_MORE_SEGMENTS,
    SCS_DOWNLOAD_SEGMENT,
    SCS_INITIATE_DOWNLOAD,
    SCS_INITIATE_UPLOAD,
    SCS_UPLOAD_SEGMENT,
    SEGMENT_BYTES,
    SIZE_INDICATED,
    TOGGLE,
    abort_payload,
    mux,
)
from servohil.protocol.sdo_abort import AbortCode, SdoAbort

__all__ = ["RemoteSdoAbort", "SdoDownload", "SdoUpload", "abort_payload"]


class RemoteSdoAbort(SdoAbort):
    """The server aborted the transfer (its abort code is in `code`)."""


class _Transfer:
    def __init__(self, index: int, subindex: int) -> None:
        self.index = index
        self.subindex = subindex
        self.done = False
        self._toggle = 0
        self._initiated = False

    def _fail(self, code: AbortCode) -> SdoAbort:
        return SdoAbort(code, self.index, self.subindex)

    def _check(self, response: bytes, scs: int) -> None:
        """Raise on a server abort or a response of the wrong kind."""
        if len(response) != 8:
            raise self._fail(AbortCode.GENERAL_ERROR)
        if self.done:
            raise self._fail(AbortCode.COMMAND_SPECIFIER_INVALID)
        if response[0] >> 5 == CS_ABORT:
            code = int.from_bytes(response[4:8], "little")
            raise RemoteSdoAbort(code, self.index, self.subindex)
        if response[0] >> 5 != scs:
            raise self._fail(AbortCode.COMMAND_SPECIFIER_INVALID)
        if not self._initiated and response[1:4] != mux(self.index, self.subindex):
            raise self._fail(AbortCode.GENERAL_ERROR)
        if self._initiated and response[0] & TOGGLE != self._toggle:
            raise self._fail(AbortCode.TOGGLE_BIT_NOT_ALTERNATED)


class SdoUpload(_Transfer):
    """Read one entry (expedited or segmented, as the server chooses)."""

    def __init__(self, index: int, subindex: int) -> None:
        super().__init__(index, subindex)
        self.data = b""
        self.size_indicated = True
        """False after an expedited response without size (CiA 301 allows it): `data`
        then holds all 4 bytes, of which the entry's type says how many count."""
        self._buffer = bytearray()
        self._size: int | None = None

    def request(self) -> bytes:
        """The initiate upload request."""
        return bytes((CCS_INITIATE_UPLOAD << 5,)) + mux(self.index, self.subindex) + bytes(4)

    def feed(self, response: bytes) -> bytes | None:
        """Take the server's response; the next request, or None when `data` is complete."""
        if not self._initiated:
            self._check(response, SCS_INITIATE_UPLOAD)
            command = response[0]
            if command & EXPEDITED:
                self.size_indicated = bool(command & SIZE_INDICATED)
                size = 4 - ((command >> 2) & 0x3) if self.size_indicated else 4
                self._finish(response[4 : 4 + size])
                return None
            self._initiated = True
            if command & SIZE_INDICATED:
                self._size = int.from_bytes(response[4:8], "little")
            return self._segment_request()
        self._check(response, SCS_UPLOAD_SEGMENT)
        command = response[0]
        self._buffer += response[1 : 8 - ((command >> 1) & 0x7)]
        self._toggle ^= TOGGLE
        if command & NO_MORE_SEGMENTS:
            if self._size is not None and len(self._buffer) != self._size:
                raise self._fail(AbortCode.DATA_TYPE_LENGTH_MISMATCH)
            self._finish(bytes(self._buffer))
            return None
        if self._size is not None and len(self._buffer) > self._size:
            raise self._fail(AbortCode.DATA_TYPE_LENGTH_MISMATCH)
        return self._segment_request()

    def value(self, data_type: DataType) -> Value:
        """The uploaded data decoded as `data_type` (ValueError on a length mismatch).

        Without a size indication the type's own size counts (a string: up to its NUL)."""
        data = self.data
        if not self.size_indicated:
            size = data_type.size
            data = data[:size] if size is not None else data.rstrip(b"\x00")
        return decode_value(data_type, data)

    def _segment_request(self) -> bytes:
        return bytes((CCS_UPLOAD_SEGMENT << 5 | self._toggle,)) + bytes(7)

    def _finish(self, data: bytes) -> None:
        self.data = bytes(data)
        self.done = True


class SdoDownload(_Transfer):
    """Write one entry: expedited up to 4 bytes unless `segmented`, else segmented."""

    def __init__(self, index: int, subindex: int, data: bytes, *, segmented: bool = False) -> None:
        super().__init__(index, subindex)
        self.data = bytes(data)
        self._expedited = not segmented and 1 <= len(self.data) <= 4
        self._offset = 0

    @classmethod
    def of_value(cls, index: int, subindex: int, data_type: DataType, value: Value) -> SdoDownload:
        """A download of `value` encoded as `data_type`."""
        return cls(index, subindex, encode_value(data_type, value))

    def request(self) -> bytes:
        """The initiate download request (carrying the data when expedited)."""
        head = mux(self.index, self.subindex)
        if self._expedited:
            command = (
                CCS_INITIATE_DOWNLOAD << 5 | (4 - len(self.data)) << 2 | EXPEDITED | SIZE_INDICATED
            )
            return bytes((command,)) + head + self.data.ljust(4, b"\x00")
        size = len(self.data).to_bytes(4, "little")
        return bytes((CCS_INITIATE_DOWNLOAD << 5 | SIZE_INDICATED,)) + head + size

    def feed(self, response: bytes) -> bytes | None:
        """Take the server's response; the next request, or None when the write is done."""
        if not self._initiated:
            self._check(response, SCS_INITIATE_DOWNLOAD)
            if self._expedited:
                self.done = True
                return None
            self._initiated = True
            return self._segment_request()
        self._check(response, SCS_DOWNLOAD_SEGMENT)
        self._toggle ^= TOGGLE
        if self._offset >= len(self.data):
            self.done = True
            return None
        return self._segment_request()

    def _segment_request(self) -> bytes:
        chunk = self.data[self._offset : self._offset + SEGMENT_BYTES]
        self._offset += len(chunk)
        last = self._offset >= len(self.data)
        command = (
            CCS_DOWNLOAD_SEGMENT << 5
            | self._toggle
            | (SEGMENT_BYTES - len(chunk)) << 1
            | (NO_MORE_SEGMENTS if last else 0)
        )
        return bytes((command,)) + chunk.ljust(SEGMENT_BYTES, b"\x00")
