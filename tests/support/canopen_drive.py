"""A CiA 402 drive on canopen's LocalNode, from any EDS: the other side of the master's tests.

canopen's slave answers SDO from the EDS's dictionary but runs no CiA 402 device, no
PDO exchange and no NMT reset; the glue below adds what a master relies on, with its own
tables (independent of servohil's): boot-up on NMT reset and the reset of the
communication objects; CiA 301's PDO rules on remapping (the aborts a drive gives when
the order is wrong); RPDOs decoded by their current mapping, applied at the next SYNC
(types 0-240) or at once (254/255); TPDOs by their current mapping and transmission
type (every n-th SYNC, or on change and by event timer); 0x6061 mirroring 0x6060 (10
refused when the drive has no CST); the CiA 402 state machine on 0x6040 with the
quick-stop reaction of 0x605A (a ramp of `RAMP_SYNCS` SYNCs); the statusword bits 4, 5,
9, 10, 11, 12; a crude plant (counts follow torque).  Every SDO write is recorded in
order (`writes`), and so are controlwords, torques and NMT commands received.
"""

from __future__ import annotations

import struct
import time
from pathlib import Path

import can
import canopen
from canopen.sdo import SdoAbortedError

from servohil.protocol.od import EDS_PATH

RAMP_SYNCS = 5
# CiA 402 statusword patterns (bits 0-3, 5, 6), the drive's side
SW = {"not ready": 0x0000, "switch on disabled": 0x0040, "ready": 0x0021, "switched on": 0x0023,
      "enabled": 0x0027, "quick stop": 0x0007, "fault reaction": 0x000F, "fault": 0x0008}
VOLTAGE = 1 << 4
REMOTE = 1 << 9
TARGET_REACHED = 1 << 10
INTERNAL_LIMIT = 1 << 11
FOLLOWING = 1 << 12
NOT_VALID = 1 << 31
_FORMATS = {1: "B", 2: "H", 4: "I"}
_SIGNED = {1: "b", 2: "h", 4: "i"}


def _command(cw: int, previous: int) -> str:
    """The CiA 402 device-control command of a controlword (fault reset on the edge)."""
    if cw & 0x80 and not previous & 0x80:
        return "fault reset"
    if not cw & 0x02:
        return "disable voltage"
    if not cw & 0x04:
        return "quick stop"
    if not cw & 0x01:
        return "shutdown"
    return "enable operation" if cw & 0x08 else "switch on"


_NEXT = {
    ("switch on disabled", "shutdown"): "ready",
    ("ready", "switch on"): "switched on", ("ready", "enable operation"): "enabled",
    ("switched on", "enable operation"): "enabled", ("switched on", "shutdown"): "ready",
    ("enabled", "switch on"): "switched on", ("enabled", "shutdown"): "ready",
    ("enabled", "quick stop"): "quick stop",
    ("ready", "quick stop"): "switch on disabled",
    ("switched on", "quick stop"): "switch on disabled",
    ("fault", "fault reset"): "switch on disabled",
}


class CanopenDrive:
    """One CiA 402 drive on a canopen network (a `canopen.Network` on a virtual bus)."""

    def __init__(self, network: canopen.Network, node_id: int, eds: str | Path = EDS_PATH, *,
                 fault: int | None = None, silent_after: int | None = None,
                 reboot_after: int | None = None, local: bool = False,
                 ignore_torque_after: int | None = None, own_limit: int | None = None,
                 static_rpdo: bool = False, fault_after: tuple[int, int] | None = None,
                 emcy_after: tuple[int, int] | None = None) -> None:
        self.node = canopen.LocalNode(node_id, str(eds))
        network.add_node(self.node)
        self.network, self.id, self.od = network, node_id, self.node.object_dictionary
        self.writes: list[tuple[int, int, bytes]] = []
        self.controlwords: list[int] = []
        self.torques: list[int] = []
        self.nmt: list[int] = []
        self.states: list[str] = []
        self.nmt_state = "pre-operational"
        self.syncs = 0
        self.position = 0
        self.torque = 0
        self.state = "switch on disabled"
        self.previous_cw = 0
        self.ramp_left = 0
        self.local = local
        self.silent_after, self.reboot_after = silent_after, reboot_after
        self.ignore_torque_after = ignore_torque_after
        self.own_limit = own_limit  # a limit of its own [per mille] beside 0x6072 (bit 11)
        self.static_rpdo = static_rpdo  # RPDO mappings read-only, as on some drives
        self.fault_after = fault_after  # (SYNCs, error code): a fault while enabled, no EMCY
        self.emcy_after = emcy_after  # (SYNCs, error code): an EMCY once, the drive enabled
        self.silent = False
        self._pending: bytes | None = None  # a synchronous RPDO's data, for the next SYNC
        self._tpdo_last: dict[int, bytes] = {}
        self._tpdo_sent_at: dict[int, float] = {}
        self._tpdo_count: dict[int, int] = {}
        self.node.add_write_callback(self._on_write)
        network.subscribe(0x000, self._on_nmt)
        network.subscribe(0x080, self._on_sync)
        for base in (0x200, 0x300, 0x400, 0x500):
            network.subscribe(base + node_id, self._on_rpdo)
        if fault is not None:
            self._fault(fault)
        self._update()

    # --- the dictionary, without canopen's write callbacks --------------------------------

    def has(self, index: int, subindex: int = 0) -> bool:
        if index not in self.od:
            return False
        entry = self.od[index]
        return isinstance(entry, canopen.objectdictionary.ODVariable) or subindex in entry

    def _var(self, index: int, subindex: int):
        entry = self.od[index]
        return entry if isinstance(entry, canopen.objectdictionary.ODVariable) else entry[subindex]

    def get(self, index: int, subindex: int = 0) -> int:
        var = self._var(index, subindex)
        return var.decode_raw(self.node.get_data(index, subindex))

    def put(self, index: int, subindex: int, value: int) -> None:
        if self.has(index, subindex):
            var = self._var(index, subindex)
            self.node.data_store.setdefault(index, {})[subindex] = var.encode_raw(value)

    # --- NMT -----------------------------------------------------------------------------------

    def _on_nmt(self, can_id, data, timestamp):
        if self.silent or data[1] not in (0, self.id):
            return
        self.nmt.append(data[0])
        if data[0] in (0x81, 0x82):
            # reset communication: the communication objects to their defaults, except
            # what records the device's errors (0x1001, 0x1003); reset node: everything
            reset = range(0x1000, 0x2000) if data[0] == 0x82 else range(0x0000, 0x10000)
            for index in [i for i in self.node.data_store if i in reset
                          and not (data[0] == 0x82 and i in (0x1001, 0x1003))]:
                del self.node.data_store[index]
            self._pending = None
            self._tpdo_last.clear()
            self._tpdo_count.clear()
            self.nmt_state = "pre-operational"
            self._update()
            self.network.send_message(0x700 + self.id, [0x00])
        else:
            self.nmt_state = {0x01: "operational", 0x02: "stopped",
                              0x80: "pre-operational"}.get(data[0], self.nmt_state)

    # --- SDO writes: CiA 301's PDO rules, CiA 402's objects ---------------------------------

    def _on_write(self, index, subindex, od, data):
        if self.silent:
            raise SdoAbortedError(0x08000000)
        value = od.decode_raw(data)
        self._check_pdo_write(index, subindex, value)
        if index == 0x6060 and value == 10 and not self.cst:
            raise SdoAbortedError(0x06090030)
        self.writes.append((index, subindex, bytes(data)))
        if index == 0x6040:
            self._controlword(value)
        elif index == 0x6060:
            self.put(0x6061, 0, value)
        elif index == 0x6071:
            self.torque = value
        self._update()

    @property
    def cst(self) -> bool:
        return 0x6071 in self.od and bool(self.get(0x6502) >> 9 & 1)

    def _check_pdo_write(self, index: int, subindex: int, value: int) -> None:
        comm = index - 0x200 if 0x1600 <= index < 0x1800 or 0x1A00 <= index < 0x1C00 else index
        if not (0x1400 <= comm < 0x1600 or 0x1800 <= comm < 0x1A00):
            return
        if self.static_rpdo and 0x1600 <= index < 0x1800:
            raise SdoAbortedError(0x06010002)
        cob = self.get(comm, 1)
        valid = not cob & NOT_VALID
        if comm == index:  # communication parameter
            if subindex == 1 and valid and not value & NOT_VALID and value & 0x7FF != cob & 0x7FF:
                raise SdoAbortedError(0x06090030)  # a valid PDO's COB-ID cannot change
            return
        if valid or self.nmt_state == "operational":
            raise SdoAbortedError(0x08000022)
        if subindex == 0:
            bits = 0
            for sub in range(1, value + 1):
                entry = self.get(index, sub)
                bits += self._mappable(comm, entry)
            if bits > 64:
                raise SdoAbortedError(0x06040042)
        elif self.get(index, 0) != 0:
            raise SdoAbortedError(0x08000022)  # entries only while the count is 0
        elif value:
            self._mappable(comm, value)

    def _mappable(self, comm: int, entry: int) -> int:
        index, sub, bits = entry >> 16, (entry >> 8) & 0xFF, entry & 0xFF
        if not self.has(index, sub):
            raise SdoAbortedError(0x06020000)
        var = self._var(index, sub)
        rpdo = comm < 0x1800
        if not var.pdo_mappable or (rpdo and not var.writable) or len(var) != bits:
            raise SdoAbortedError(0x06040041)
        return bits

    # --- PDOs and SYNC --------------------------------------------------------------------------

    def _mapping(self, mapping_index: int) -> list[tuple[int, int, int]]:
        return [(e >> 16, (e >> 8) & 0xFF, (e & 0xFF) // 8)
                for e in (self.get(mapping_index, s)
                          for s in range(1, self.get(mapping_index, 0) + 1))]

    def _on_rpdo(self, can_id, data, timestamp):
        if self.silent or self.nmt_state != "operational":
            return
        for n in range(512):
            comm = 0x1400 + n
            if not self.has(comm, 1):
                break
            cob = self.get(comm, 1)
            if not cob & NOT_VALID and cob & 0x7FF == can_id:
                if self.get(comm, 2) <= 240:
                    self._pending = (comm, bytes(data))
                else:
                    self._apply_rpdo(comm, bytes(data))
                return

    def _apply_rpdo(self, comm: int, data: bytes) -> None:
        offset = 0
        for index, sub, size in self._mapping(comm + 0x200):
            chunk = data[offset:offset + size]
            offset += size
            if len(chunk) < size:
                return
            value = struct.unpack("<" + (_SIGNED if self._var(index, sub).data_type in
                                         (2, 3, 4) else _FORMATS)[size], chunk)[0]
            if index == 0x6040:
                if value != self.previous_cw or not self.controlwords:
                    self._controlword(value)
            elif index == 0x6071:
                self.torque = value
                self.torques.append(value)
            elif index == 0x6060:
                self.put(0x6061, 0, value)
            self.put(index, sub, value)

    def _on_sync(self, can_id, data, timestamp):
        if self.silent:
            return
        self.syncs += 1
        if self.silent_after is not None and self.syncs >= self.silent_after:
            self.silent = True
            self.network.unsubscribe(0x600 + self.id)
            return
        if self.reboot_after is not None and self.syncs == self.reboot_after:
            self._enter("switch on disabled")
            self.network.send_message(0x700 + self.id, [0x00])
            return
        if self.fault_after is not None and self.syncs >= self.fault_after[0] \
                and self.state == "enabled":
            self._fault(self.fault_after[1])
            self.states.append("fault")
        if self.emcy_after is not None and self.syncs == self.emcy_after[0]:
            code = self.emcy_after[1]
            self.network.send_message(0x080 + self.id,
                                      code.to_bytes(2, "little") + b"\x01" + bytes(5))
        if self.state == "enabled" and (self.get(0x6061) == 10):
            self.position += self.torque  # a crude plant: counts follow torque
        if self.state == "quick stop" and self.ramp_left:
            self.ramp_left -= 1
            if not self.ramp_left and self.quick_stop_option in (1, 2, 3, 4):
                self._enter("switch on disabled")
        self.put(0x6064, 0, self.position)
        self.put(0x6077, 0, self.torque if self.state == "enabled" else 0)
        self._update()
        if self.nmt_state == "operational":
            self._send_tpdos()
            if self._pending is not None:
                (comm, payload), self._pending = self._pending, None
                self._apply_rpdo(comm, payload)
                self._update()

    def _send_tpdos(self) -> None:
        now = time.monotonic()
        for n in range(512):
            comm = 0x1800 + n
            if not self.has(comm, 1):
                break
            cob = self.get(comm, 1)
            if cob & NOT_VALID:
                continue
            payload = b"".join(self.node.get_data(i, s) for i, s, _size in
                               self._mapping(comm + 0x200))
            kind = self.get(comm, 2)
            if 1 <= kind <= 240:
                self._tpdo_count[comm] = self._tpdo_count.get(comm, 0) + 1
                if self._tpdo_count[comm] % kind:
                    continue
            elif kind >= 254:
                timer = self.get(comm, 5) if self.has(comm, 5) else 0
                due = timer and now - self._tpdo_sent_at.get(comm, 0.0) >= timer / 1000.0
                if payload == self._tpdo_last.get(comm) and not due:
                    continue
            elif kind == 0 and payload == self._tpdo_last.get(comm):
                continue
            self._tpdo_last[comm] = payload
            self._tpdo_sent_at[comm] = now
            self.network.send_message(cob & 0x7FF, payload)

    # --- CiA 402 ---------------------------------------------------------------------------------

    @property
    def quick_stop_option(self) -> int:
        return self.get(0x605A) if self.has(0x605A) else 2

    def _controlword(self, cw: int) -> None:
        self.controlwords.append(cw)
        command = _command(cw, self.previous_cw)
        self.previous_cw = cw
        if self.local:
            return
        if command == "disable voltage" and self.state in ("ready", "switched on", "enabled",
                                                           "quick stop"):
            self._enter("switch on disabled")
        elif self.state == "quick stop" and command == "enable operation" \
                and self.quick_stop_option >= 5:
            self._enter("enabled")
        elif (self.state, command) == ("enabled", "quick stop"):
            if self.quick_stop_option == 0:
                self._enter("switch on disabled")
            else:
                self.ramp_left = RAMP_SYNCS
                self._enter("quick stop")
        elif (self.state, command) in _NEXT:
            self._enter(_NEXT[(self.state, command)])
            if self.state == "switch on disabled":
                self.put(0x603F, 0, 0)
                self.put(0x1001, 0, 0)

    def _enter(self, state: str) -> None:
        self.state = state
        self.states.append(state)
        self._update()

    def _fault(self, code: int) -> None:
        self.state = "fault"
        self.put(0x603F, 0, code)
        self.put(0x1001, 0, 0x01 | (0x10 if code & 0xFF00 == 0x8100 else 0))
        if self.has(0x1003, 1):
            self.put(0x1003, 0, 1)
            self.put(0x1003, 1, code)

    def statusword(self) -> int:
        sw = SW[self.state]
        if self.state != "quick stop":
            sw |= 1 << 5
        if self.state in ("ready", "switched on", "enabled", "quick stop"):
            sw |= VOLTAGE
        if not self.local:
            sw |= REMOTE
        if self.state == "quick stop" and not self.ramp_left:
            sw |= TARGET_REACHED
        ignoring = self.ignore_torque_after is not None and self.syncs >= self.ignore_torque_after
        if self.state == "enabled" and self.has(0x6061) and self.get(0x6061) == 10 \
                and not ignoring:
            sw |= FOLLOWING
        limit = min(self.get(0x6072) if self.has(0x6072) else 0xFFFF,
                    0xFFFF if self.own_limit is None else self.own_limit)
        if abs(self.torque) > limit and self.state == "enabled":
            sw |= INTERNAL_LIMIT
        return sw

    def _update(self) -> None:
        self.put(0x6041, 0, self.statusword())

    def written(self, index: int, subindex: int) -> list[int]:
        """The values written to one entry, in order."""
        var = self._var(index, subindex)
        return [var.decode_raw(v) for i, s, v in self.writes if (i, s) == (index, subindex)]


NOTIFIER_CYCLE_S = 0.02
"""How long a receive of canopen's notifier thread (and of `Capture`'s) waits: what its
stop waits for the thread (python-can's and canopen's default 1 s, at every test's end)."""


def network(channel: str) -> canopen.Network:
    """A canopen network connected to a python-can virtual channel."""
    net = canopen.Network()
    net.NOTIFIER_CYCLE = NOTIFIER_CYCLE_S
    net.connect(interface="virtual", channel=channel)
    return net


class Capture:
    """Every frame on a virtual channel, in order, for candump-style assertions."""

    def __init__(self, channel: str) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.frames: list[can.Message] = []
        self.notifier = can.Notifier(self.bus, [self.frames.append], NOTIFIER_CYCLE_S)

    def stop(self) -> list[can.Message]:
        self.notifier.stop()
        self.bus.shutdown()
        return self.frames

    @staticmethod
    def line(msg: can.Message) -> str:
        """candump's log format: ``(time) channel ID#DATA``."""
        data = bytes(msg.data).hex().upper()
        return f"({msg.timestamp:.6f}) vcan {msg.arbitration_id:03X}#{data}"


def wait_for(condition, seconds: float = 5.0) -> bool:
    """Poll ``condition`` (canopen's thread hears the last frames a little later)."""
    end = time.monotonic() + seconds
    while not condition() and time.monotonic() < end:
        time.sleep(0.01)
    return bool(condition())
