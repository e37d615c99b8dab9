"""The CiA 402 master's NMT and the SDO half of its stop.

Boot (CiA 301 7.3.2): NMT reset communication addressed to each configured node (all at
once only when asked), then every drive's boot-up.  A dry run sends no NMT command at
all: `find` reads 0x1000 of each node, so that on a shared bus it changes nothing.

`stop` is the SDO half of the stop sequence (the RPDO half is `cyclic.quick_stop`):
controlwords by SDO for drives the cyclic phase did not stop, the watchdogs disarmed,
NMT pre-operational, per node; a silent node gets one short try, never the retries.
`fault_cause` then asks a drive whose Fault stopped the run what the fault is.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable

from servohil.controller.busio import MasterPort, SdoError
from servohil.controller.inspection import Drive
from servohil.errors import ServohilError
from servohil.protocol import cia402, frames
from servohil.protocol import objects as obj
from servohil.protocol.emcy import error_text
from servohil.protocol.od import DataType

RESET_RETRY_S = 3.0
SILENT_SDO_TIMEOUT_S = 0.1
"""The stop's one SDO try to a node that has gone silent: bounded so that `control`
exits within half a second of detecting a dead drive."""


def boot(port: MasterPort, timeout: float = 10.0, broadcast: bool = False) -> None:
    """Reset communication on each configured node (``broadcast``: on every node) and wait
    for the boot-ups; a node that has not answered is reset again every `RESET_RETRY_S`
    (a node powered later boots by itself; a reset resent too soon restarts a slow one)."""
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
            for node in [0] if broadcast else sorted(port.nodes - port.bootups):
                port.nmt(frames.NmtCommand.RESET_COMMUNICATION, node)
            next_reset = now + RESET_RETRY_S
        port.recv(min(0.05, deadline - now), want=("heartbeat",))


def find(port: MasterPort, timeout: float = 10.0) -> None:
    """Wait until every configured node answers an SDO read of 0x1000; no NMT command."""
    deadline = time.monotonic() + timeout
    missing = sorted(port.nodes)
    while missing:
        for node in list(missing):
            try:
                port.read(node, *obj.DEVICE_TYPE, DataType.UNSIGNED32, tries=1)
                missing.remove(node)
            except SdoError as exc:
                if exc.code is not None:
                    missing.remove(node)  # it answers; inspect will say what is wrong
        if missing and time.monotonic() >= deadline:
            raise ServohilError(f"no SDO answer from node(s) {missing} within {timeout:g} s "
                                "(is the drive on this bus, NMT pre-operational or "
                                "operational? The dry run sends no NMT command)")


def read_state(port: MasterPort, node: int) -> str:
    """The drive's CiA 402 state, from its statusword over SDO."""
    sw = port.read(node, *obj.STATUSWORD, DataType.UNSIGNED16)
    assert isinstance(sw, int)
    return cia402.state_from_statusword(sw).value


def start(port: MasterPort, nodes: Iterable[int]) -> None:
    for node in nodes:
        port.nmt(frames.NmtCommand.START, node)


def stop(port: MasterPort, drives: list[Drive], cycled: set[int] | None = None,
         silent: set[int] | None = None) -> list[str]:
    """The SDO half of the stop, per node: quick stop and disable voltage by SDO to drives
    the cyclic phase did not stop (``cycled``: those it did), the watchdogs disarmed,
    NMT pre-operational.

    Best effort: returns the problems met instead of raising, so every drive gets the
    whole sequence.  The watchdogs are disarmed once the drive is disabled, so that the
    master may then stop its heartbeat without the drive calling it a failure.  A node
    in ``silent`` (or one that stops answering) gets one short try, never the retries.
    """
    problems = []
    cycled = cycled or set()
    silent = set(silent or ())
    for d in drives:
        node = d.node_id
        writes: list[tuple[tuple[int, int], int]] = []
        if node not in cycled:
            writes += [(obj.CONTROLWORD, cia402.QUICK_STOP),
                       (obj.CONTROLWORD, cia402.DISABLE_VOLTAGE)]
        if d.found.get(obj.COMMUNICATION_CYCLE_PERIOD) is not None:
            writes.append((obj.COMMUNICATION_CYCLE_PERIOD, 0))
        if d.heartbeat_sub is not None:
            writes.append(((0x1016, d.heartbeat_sub), 0))
        for key, value in writes:
            t = obj.standard_type(*key)
            assert t is not None
            quiet = node in silent
            try:
                port.write(node, *key, t, value, timeout=SILENT_SDO_TIMEOUT_S if quiet else None,
                           tries=1 if quiet else None)
            except SdoError as exc:
                problems.append(str(exc))
                if exc.code is None:  # no answer: the rest would wait as long
                    silent.add(node)
                    break
        if not port.nmt(frames.NmtCommand.ENTER_PRE_OPERATIONAL, node):
            problems.append(f"node {node}: NMT pre-operational not sent (bus refused it)")
    return problems


def fault_cause(port: MasterPort, node: int, silent: bool = False) -> str | None:
    """What a drive in Fault says of it, after the stop, as a clause naming the node: its
    error code 0x603F (one short SDO read; the node is pre-operational), else its last
    EMCY unless that was the error reset (0x0000: the errors before it are gone); None
    when it says neither.  Nothing is written: the fault stays as it is.  ``silent``: the
    node stopped answering, so only its EMCYs are looked at."""
    if not silent:
        try:
            code = int(port.read(node, *obj.ERROR_CODE, DataType.UNSIGNED16,
                                 timeout=SILENT_SDO_TIMEOUT_S, tries=1))
        except (SdoError, TypeError, ValueError):
            code = 0
        if code:
            return f"node {node} reports error code 0x603F = {error_text(code)}"
    last = next((c for _t, n, c in reversed(port.emcy) if n == node), 0)
    return f"node {node}'s last EMCY was {error_text(last)}" if last else None


def nodes_silent(port: MasterPort, nodes: Iterable[int], since: float) -> set[int]:
    """The nodes not heard from after ``since`` (monotonic)."""
    return {n for n in nodes if port.heard.get(n, -math.inf) < since}
