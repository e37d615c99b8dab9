"""Helpers for the emulator tests (no tests here): a bus that records, a scripted master.

`Script` drives an `Emulator` frame by frame through `Emulator.handle`/`poll` with
explicit times, so protocol and timer behaviour is tested deterministically, without
threads or wall-clock waits.
"""

from __future__ import annotations

import can

from servohil.emulator.clock import make_clock
from servohil.emulator.process import Emulator
from servohil.plant import machine
from servohil.protocol import objects as obj
from servohil.protocol.frames import (
    NmtCommand,
    decode_sdo_response,
    encode_nmt,
    encode_sdo_request,
    encode_sync,
    message,
)
from servohil.protocol.od import EDS_PATH, DataType, load_od
from servohil.protocol.sdo_client import SdoDownload, SdoUpload

OD = load_od(EDS_PATH)
PERIOD = 1e-3


class RecordingBus:
    """Just enough of a python-can bus for `Emulator.handle`: sent frames are kept."""

    def __init__(self) -> None:
        self.sent: list[can.Message] = []

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sent.append(msg)

    def recv(self, timeout: float | None = None) -> None:
        return None

    def take(self) -> list[can.Message]:
        out, self.sent = self.sent, []
        return out


def make_emulator(clock: str = "lockstep", plant: str = "plant", period: float = PERIOD,
                  substeps: int = 10, eds=None) -> tuple[Emulator, RecordingBus]:
    """Two drives on a recording bus: ours, or the drive of `eds` (a path) on every axis."""
    bus = RecordingBus()
    emu = Emulator(bus, machine.load(plant), make_clock(clock, period, substeps), t0=0.0,  # type: ignore[arg-type]
                   eds=eds)
    return emu, bus


def rpdo(node: int, controlword: int, torque: int = 0) -> can.Message:
    return message(0x200 + node, controlword.to_bytes(2, "little")
                   + torque.to_bytes(2, "little", signed=True))


def tpdo_fields(msg: can.Message) -> tuple[int, int, int]:
    """(statusword, position, torque actual) of a default-mapped TPDO1."""
    d = bytes(msg.data)
    return (int.from_bytes(d[0:2], "little"), int.from_bytes(d[2:6], "little", signed=True),
            int.from_bytes(d[6:8], "little", signed=True))


class Script:
    """A master that speaks to an Emulator at explicit times."""

    def __init__(self, emu: Emulator, bus: RecordingBus, t: float = 0.0, boot: bool = True):
        self.emu, self.bus, self.t = emu, bus, t
        self.booted: list[can.Message] = []
        if boot:
            emu.boot(t)
            self.booted = bus.take()

    def at(self, dt: float = 0.0) -> list[can.Message]:
        """Let `dt` seconds pass (timers run); the frames the emulator sent."""
        self.t += dt
        self.emu.poll(self.t)
        return self.bus.take()

    def send(self, msg: can.Message, dt: float = 0.0) -> list[can.Message]:
        self.t += dt
        self.emu.handle(msg, self.t)
        self.emu.poll(self.t)
        return self.bus.take()

    def nmt(self, command: NmtCommand, node: int = 0) -> list[can.Message]:
        return self.send(encode_nmt(command, node))

    def sync(self, dt: float = PERIOD, counter: int | None = None) -> list[can.Message]:
        return self.send(encode_sync(counter), dt)

    def tpdos(self, dt: float = PERIOD) -> dict[int, tuple[int, int, int]]:
        """SYNC, and the decoded TPDO1 of each node that sent one."""
        return {m.arbitration_id - 0x180: tpdo_fields(m) for m in self.sync(dt)
                if 0x181 <= m.arbitration_id <= 0x1FF}

    def _transfer(self, node: int, transfer):
        request = transfer.request()
        while request is not None:
            replies = [m for m in self.send(encode_sdo_request(node, request))
                       if m.arbitration_id == 0x580 + node]
            assert len(replies) == 1, replies
            request = transfer.feed(decode_sdo_response(replies[0])[1])
        return transfer

    def _type(self, node: int, index: int, sub: int) -> DataType:
        """The entry's type in the node's own dictionary (ours where it has none)."""
        od = self.emu.nodes[node].values.od
        return (od if (index, sub) in od else OD)[(index, sub)].data_type

    def read(self, node: int, index: int, sub: int = 0) -> int | str:
        return self._transfer(node, SdoUpload(index, sub)).value(self._type(node, index, sub))

    def write(self, node: int, index: int, sub: int, value: int | str) -> None:
        self._transfer(node, SdoDownload.of_value(index, sub, self._type(node, index, sub),
                                                  value))

    def enable(self, node: int, torque: int = 0) -> None:
        """Operational, mode 10, then shutdown/switch on/enable by RPDO at SYNCs."""
        self.nmt(NmtCommand.START, node)
        self.write(node, *obj.MODES_OF_OPERATION, 10)
        for cw in (0x06, 0x07, 0x0F):
            self.send(rpdo(node, cw, torque))
            self.sync()
