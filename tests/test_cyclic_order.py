"""The master takes each drive's TPDO as it arrives: an axis' RPDO leaves before the other
drive has answered.

In-process over a `virtual` bus, lockstep.  The real emulator answers; a gate holds node
2's TPDO until it sees node 1's RPDO of the same cycle and then puts it on the bus.  A
master that waited for every TPDO before computing would never get that RPDO out, wait
the lockstep timeout and bridge node 2 in every cycle.
"""

from __future__ import annotations

import queue
import threading
import uuid

import can
import numpy as np

from servohil.controller import configuration, cyclic, inspection, master
from servohil.controller.busio import MasterPort
from servohil.controller.law import TS, AxisLaw, settings_for
from servohil.controller.references import get as reference
from servohil.emulator.clock import make_clock
from servohil.emulator.process import Emulator, running
from servohil.plant import machine

CYCLES = 40


class _Holding:
    """The emulator's bus, except that node 2's TPDOs go to the gate instead."""

    def __init__(self, bus: can.BusABC, held: queue.Queue) -> None:
        self.bus, self.held = bus, held

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if msg.arbitration_id == 0x182:
            self.held.put(msg)
        else:
            self.bus.send(msg, timeout)

    def __getattr__(self, name):
        return getattr(self.bus, name)


def _gate(channel: str, held: queue.Queue, stop: threading.Event) -> None:
    """Release each held TPDO of node 2 once node 1's RPDO has gone out after it."""
    bus = can.Bus(interface="virtual", channel=channel)
    try:
        while not stop.is_set():
            try:
                tpdo = held.get(timeout=0.05)
            except queue.Empty:
                continue
            while not stop.is_set():
                msg = bus.recv(0.05)
                if msg is not None and msg.arbitration_id == 0x201:
                    bus.send(tpdo)
                    break
    finally:
        bus.shutdown()


def test_each_axis_is_served_as_its_tpdo_arrives():
    channel = f"cyclic-order-{uuid.uuid4()}"
    held: queue.Queue = queue.Queue()
    stop = threading.Event()
    emu = Emulator(_Holding(can.Bus(interface="virtual", channel=channel), held),  # type: ignore[arg-type]
                   machine.load("plant"), make_clock("lockstep", TS, 10))
    port = MasterPort(can.Bus(interface="virtual", channel=channel), [1, 2])
    model = machine.load("model")
    laws = []
    for name in ("x", "y"):
        law = AxisLaw(model.axis(name), settings_for(model.axis(name), model.source, None,
                                                     delay=1, quantize="shaped"))
        pos, vel = reference("paper1").at(AxisLaw.frame_times(CYCLES, 1))
        law.plan(pos[:, ("x", "y").index(name)], vel[:, ("x", "y").index(name)])
        laws.append(law)
    gate = threading.Thread(target=_gate, args=(channel, held, stop), daemon=True)
    gate.start()
    try:
        with running(emu):
            master.boot(port)
            drives = [inspection.inspect(port, n, a) for n, a in ((1, "x"), (2, "y"))]
            for d in drives:
                configuration.configure(port, d, 0, 0)
            master.start(port, [1, 2])
            rec = cyclic.run(port, drives, laws, CYCLES, TS, realtime=False)
    finally:
        stop.set()
        gate.join(5.0)
        port.bus.shutdown()
        emu.bus.bus.shutdown()
    assert rec.stop_reason is None and rec.cycles == CYCLES
    assert not rec.bridged[:CYCLES].any(), np.flatnonzero(rec.bridged[:CYCLES, 1])
    assert (rec.counts[:CYCLES, 1] != 0).any()  # node 2's answers were taken, not bridged
