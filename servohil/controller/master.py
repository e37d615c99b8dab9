"""The CiA 402 master's set-up and tear-down of its drives, over SDO and NMT.

Boot (CiA 301 7.3.2): NMT reset communication to all nodes, then wait for every
drive's boot-up message.  Identity (0x1000 must be a CiA 402 drive, 0x6502 must offer
cyclic synchronous torque) and scaling (0x608F encoder resolution, 0x6076 rated torque,
0x6072 max torque) are read before anything is enabled; the enable sequence itself runs
cyclically (`cyclic`).  Configure also writes the drive's own software position limits
0x607D from the model's safety window, widened, so a drive that supports them stops by
itself a machine its master no longer watches.  Stop: quick stop, disable voltage, NMT
pre-operational (the position limits stay set).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

from servohil.controller.busio import MASTER_NODE_ID, MasterPort
from servohil.errors import ServohilError
from servohil.plant.machine import Safety
from servohil.protocol import cia402, frames
from servohil.protocol import objects as obj
from servohil.protocol.od import DataType, OdValues, load_od
from servohil.protocol.pdo import RPDO1, TPDO1, PdoLayout

CIA402_PROFILE = 0x0192  # device type low word: device profile 402
OD = load_od()
HARD_LIMIT_WIDENING = 0.1
"""The drive's 0x607D window is the model's safety window with its half-width widened by
this fraction about its centre: the controller's soft limit stops a run first, the
drive's hard one catches what the controller does not (a hung or lost master)."""
_I32_MIN, _I32_MAX = -(1 << 31), (1 << 31) - 1


@dataclass
class Drive:
    """What the master learned about one drive before enabling it."""

    node_id: int
    axis: str
    device_type: int = 0
    supported_modes: int = 0
    identity: tuple[int, int, int, int] = (0, 0, 0, 0)
    name: str = ""
    counts_per_rev: int = 0
    rated_mnm: int = 0
    max_permille: int = 0
    tpdo: PdoLayout | None = None
    rpdo: PdoLayout | None = None
    state: str = ""  # CiA 402 state read back (dry run)

    @property
    def torque_quantum(self) -> float:
        """One per-mille step of 0x6076 in N m (the same expression as the drive's)."""
        return (self.rated_mnm / 1000.0) / 1000.0

    def as_dict(self) -> dict:
        return {"node_id": self.node_id, "axis": self.axis,
                "device_type": f"0x{self.device_type:08X}",
                "supported_modes": f"0x{self.supported_modes:08X}",
                "identity": [f"0x{v:08X}" for v in self.identity], "name": self.name,
                "counts_per_rev": self.counts_per_rev, "rated_torque_mNm": self.rated_mnm,
                "max_torque_permille": self.max_permille}


def boot(port: MasterPort, timeout: float = 10.0) -> None:
    """Reset communication on all nodes and wait for every drive's boot-up."""
    port.bootups.clear()
    deadline = time.monotonic() + timeout
    next_reset = 0.0
    while not port.nodes <= port.bootups:
        now = time.monotonic()
        if now >= deadline:
            missing = sorted(port.nodes - port.bootups)
            raise ServohilError(f"no boot-up from node(s) {missing} within {timeout:g} s "
                                "(is the emulator or the drive on this bus?)")
        if now >= next_reset:
            port.send(frames.encode_nmt(frames.NmtCommand.RESET_COMMUNICATION, 0))
            next_reset = now + 1.0
        port.recv(min(0.05, deadline - now), want=("heartbeat",))


def _read_int(port: MasterPort, node: int, key: tuple[int, int]) -> int:
    return int(port.read(node, key[0], key[1], OD[key].data_type))


def _layout(port: MasterPort, node: int, channel) -> PdoLayout:
    """The drive's current PDO layout, read over SDO."""
    values = OdValues(OD, node)
    values.set(channel.communication_index, 1,
               _read_int(port, node, (channel.communication_index, 1)))
    count = _read_int(port, node, (channel.mapping_index, 0))
    values.set(channel.mapping_index, 0, count)
    for sub in range(1, count + 1):
        values.set(channel.mapping_index, sub, _read_int(port, node, (channel.mapping_index, sub)))
    try:
        return PdoLayout.from_values(values, channel)
    except ValueError as exc:
        raise ServohilError(f"node {node}: {exc}") from None


def inspect(port: MasterPort, node: int, axis: str) -> Drive:
    """Identity and scaling; refuses a drive that cannot do cyclic synchronous torque."""
    d = Drive(node_id=node, axis=axis)
    d.device_type = _read_int(port, node, (0x1000, 0))
    if d.device_type & 0xFFFF != CIA402_PROFILE:
        raise ServohilError(f"node {node}: device type 0x{d.device_type:08X} is not a CiA 402 "
                            "drive (0x1000 low word must be 0x0192)")
    d.supported_modes = _read_int(port, node, obj.SUPPORTED_DRIVE_MODES)
    if not d.supported_modes & obj.CST_SUPPORTED_BIT:
        raise ServohilError(f"node {node}: 0x6502 = 0x{d.supported_modes:08X} does not offer "
                            "cyclic synchronous torque (bit 9)")
    d.identity = tuple(_read_int(port, node, (0x1018, s)) for s in range(1, 5))  # type: ignore[assignment]
    d.name = str(port.read(node, *obj.DEVICE_NAME, DataType.VISIBLE_STRING))
    increments = _read_int(port, node, obj.ENCODER_INCREMENTS)
    revolutions = _read_int(port, node, obj.MOTOR_REVOLUTIONS)
    if increments <= 0 or revolutions != 1:
        raise ServohilError(f"node {node}: encoder resolution 0x608F = {increments}/"
                            f"{revolutions}; expected increments per 1 revolution")
    d.counts_per_rev = increments
    d.rated_mnm = _read_int(port, node, obj.RATED_TORQUE)
    if d.rated_mnm <= 0:
        raise ServohilError(f"node {node}: rated torque 0x6076 = {d.rated_mnm} mN m")
    d.max_permille = _read_int(port, node, obj.MAX_TORQUE)
    d.tpdo = _layout(port, node, TPDO1)
    d.rpdo = _layout(port, node, RPDO1)
    for layout, need in ((d.tpdo, (obj.STATUSWORD, obj.POSITION_ACTUAL)),
                         (d.rpdo, (obj.CONTROLWORD, obj.TARGET_TORQUE))):
        missing = [k for k in need if k not in layout.keys]
        if missing or not layout.valid:
            raise ServohilError(f"node {node}: {layout.channel.name} does not map "
                                f"{[f'0x{k[0]:04X}' for k in missing]} or is not valid")
    return d


def read_state(port: MasterPort, node: int) -> str:
    """The drive's CiA 402 state, from its statusword over SDO."""
    return cia402.state_from_statusword(_read_int(port, node, obj.STATUSWORD)).value


def position_limits(d: Drive, safety: Safety) -> tuple[int, int]:
    """0x607D (min, max) [counts of 0x6064] for the safety window [rad], widened by
    HARD_LIMIT_WIDENING and clamped to INTEGER32; min < max, so never (0, 0) ("off")."""
    centre = 0.5 * (safety.position_min + safety.position_max)
    half = 0.5 * (safety.position_max - safety.position_min) * (1.0 + HARD_LIMIT_WIDENING)
    per_rad = d.counts_per_rev / (2.0 * math.pi)
    low = round(min(max((centre - half) * per_rad, _I32_MIN), _I32_MAX - 1))
    high = round(min(max((centre + half) * per_rad, _I32_MIN + 1), _I32_MAX))
    return low, max(high, low + 1)


def configure(port: MasterPort, d: Drive, cycle_us: int, heartbeat_ms: int,
              safety: Safety | None = None) -> None:
    """Mode 10, synchronous PDOs, the communication watchdogs (armed by us), and with
    ``safety`` (the model's limits) the drive's hard position limits 0x607D."""
    node = d.node_id
    port.write(node, *obj.MODES_OF_OPERATION, DataType.INTEGER8, obj.MODE_CYCLIC_SYNCHRONOUS_TORQUE)
    mode = _read_int(port, node, obj.MODES_OF_OPERATION_DISPLAY)
    if mode != obj.MODE_CYCLIC_SYNCHRONOUS_TORQUE:
        raise ServohilError(f"node {node}: modes of operation display 0x6061 = {mode}, not 10")
    port.write(node, *obj.TARGET_TORQUE, DataType.INTEGER16, 0)
    port.write(node, *obj.COMMUNICATION_CYCLE_PERIOD, DataType.UNSIGNED32, cycle_us)
    port.write(node, *obj.ABORT_CONNECTION_OPTION, DataType.INTEGER16, 1)  # fault
    port.write(node, *obj.CONSUMER_HEARTBEAT_TIME, DataType.UNSIGNED32,
               obj.consumer_heartbeat_entry(MASTER_NODE_ID, heartbeat_ms))
    if safety is not None:
        low, high = position_limits(d, safety)
        port.write(node, *obj.SOFTWARE_POSITION_LIMIT_MIN, DataType.INTEGER32, low)
        port.write(node, *obj.SOFTWARE_POSITION_LIMIT_MAX, DataType.INTEGER32, high)


def start(port: MasterPort, nodes) -> None:
    for node in nodes:
        port.send(frames.encode_nmt(frames.NmtCommand.START, node))


def stop(port: MasterPort, nodes) -> list[str]:
    """Quick stop, disable voltage, disarm our watchdogs, NMT pre-operational.

    Best effort: returns the problems met instead of raising, so every drive gets the
    whole sequence.  The watchdogs are disarmed last, once the drive is disabled, so that
    the master may then stop its heartbeat without the drive calling it a failure.
    """
    problems = []
    for node in nodes:
        try:
            for cw in (cia402.QUICK_STOP, cia402.DISABLE_VOLTAGE):
                port.write(node, *obj.CONTROLWORD, DataType.UNSIGNED16, cw)
            port.write(node, *obj.CONSUMER_HEARTBEAT_TIME, DataType.UNSIGNED32, 0)
            port.write(node, *obj.COMMUNICATION_CYCLE_PERIOD, DataType.UNSIGNED32, 0)
        except ServohilError as exc:
            problems.append(str(exc))
        port.send(frames.encode_nmt(frames.NmtCommand.ENTER_PRE_OPERATIONAL, node))
    return problems
