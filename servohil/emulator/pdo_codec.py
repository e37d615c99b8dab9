"""Fast PDO packing for the SYNC path: a `struct` format compiled from a `PdoLayout`.

`protocol.pdo.PdoLayout` checks every field on every frame; here the format is built once
per (re)mapping and a frame is one `struct` call. Semantics are the layout's: on any
mismatch (wrong COB-ID, length, validity) decoding defers to `PdoLayout.decode`, so bad
frames raise exactly the errors the protocol codec raises (e.g. PdoLengthError).
"""

from __future__ import annotations

import struct

import can

from servohil.protocol.od import DataType, Key, OdValues
from servohil.protocol.pdo import PdoLayout

_CODES = {
    DataType.BOOLEAN: "B",
    DataType.INTEGER8: "b",
    DataType.UNSIGNED8: "B",
    DataType.INTEGER16: "h",
    DataType.UNSIGNED16: "H",
    DataType.INTEGER32: "i",
    DataType.UNSIGNED32: "I",
}


class PdoCodec:
    """Encode a TPDO from current values / decode an RPDO into fields, for one layout."""

    def __init__(self, layout: PdoLayout) -> None:
        self.layout = layout
        self.keys: tuple[Key, ...] = layout.keys
        self.cob_id = layout.cob_id
        self._struct = struct.Struct("<" + "".join(_CODES[t] for t in layout.data_types))

    def encode(self, values: OdValues) -> can.Message:
        """The PDO carrying the current values of the mapped objects (in range by type)."""
        get = values.get
        data = self._struct.pack(*[get(*key) for key in self.keys])
        return can.Message(arbitration_id=self.cob_id, data=data, is_extended_id=False)

    def decode(self, msg: can.Message) -> dict[Key, int]:
        """The mapped fields; FrameError/PdoLengthError as `PdoLayout.decode` for bad frames."""
        data = msg.data
        if (
            msg.arbitration_id == self.cob_id
            and self.layout.valid
            and msg.dlc == len(data) == self._struct.size
            and not (msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame)
        ):
            return dict(zip(self.keys, self._struct.unpack(data), strict=True))
        return self.layout.decode(msg)
