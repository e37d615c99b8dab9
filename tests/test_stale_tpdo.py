"""A late answer is never taken for a fresh one (realtime).

The emulator withholds the TPDOs of a SYNC it handles later than `LATE_ANSWER` of a
period after the frame arrived (by the bus's receive timestamp), and the controller
takes a TPDO for SYNC k only if it arrived after SYNC k went out.  In-process over a
`virtual` bus, whose frames carry wall-clock timestamps as the multicast bus's do.
"""

from __future__ import annotations

import time
import uuid

import can
import pytest

from servohil.controller import inspection, master
from servohil.controller.busio import MasterPort
from servohil.controller.cyclic import _Cycle
from servohil.emulator.clock import make_clock
from servohil.emulator.process import LATE_ANSWER, Emulator, running
from servohil.plant import machine
from servohil.protocol import frames
from servohil.protocol import objects as obj

pytestmark = pytest.mark.realtime

TS = 1e-3


def _emulator(channel: str) -> Emulator:
    return Emulator(can.Bus(interface="virtual", channel=channel), machine.load("plant"),
                    make_clock("realtime", TS, 10))


def test_a_sync_handled_late_gets_no_tpdo():
    emu = _emulator(f"stale-emu-{uuid.uuid4()}")
    sent: list[can.Message] = []
    emu.on_frame = lambda d, m, t: sent.append(m) if d == "tx" else None
    emu.boot(time.monotonic())
    emu.handle(frames.encode_nmt(frames.NmtCommand.START, 0), time.monotonic())

    def sync(age: float) -> list[int]:
        sent.clear()
        msg = frames.encode_sync()
        msg.timestamp = time.time() - age
        emu.handle(msg, time.monotonic())
        return sorted(m.arbitration_id for m in sent)

    assert sync(0.0) == [0x181, 0x182]
    assert sync(2 * LATE_ANSWER * TS) == []  # handled 1.6 ms after it arrived
    assert emu.summary()["frames"]["sent"]["tpdo_withheld_late"] == 2
    assert sync(0.0) == [0x181, 0x182]


def test_a_tpdo_that_arrived_before_the_sync_is_not_its_answer():
    """In every try the stale TPDO is never taken; in the first whose fresh answers both
    came within the 0.9-period wait it is counted late.  A try that misses the wait (a
    starved host: the emulator runs in a thread of this process, and the wait may be over
    before the loop reads its first frame) is repeated."""
    channel = f"stale-ctl-{uuid.uuid4()}"
    emu = _emulator(channel)
    port = MasterPort(can.Bus(interface="virtual", channel=channel), [1, 2])
    other = can.Bus(interface="virtual", channel=channel)
    tries: list[dict[int, dict]] = []
    try:
        with running(emu):
            master.boot(port)
            drives = [inspection.inspect(port, n, a) for n, a in ((1, "x"), (2, "y"))]
            master.start(port, [1, 2])
            cyc = _Cycle(port, drives, TS, realtime=True)
            stale = drives[0].tpdo.encode({obj.STATUSWORD: 0x0237,
                                           obj.POSITION_ACTUAL: 123_456,
                                           obj.TORQUE_ACTUAL: 0})
            for _ in range(20):
                time.sleep(0.01)
                port.drain()  # answers a starved try left behind
                late = cyc.late_tpdo
                cyc.t0 = time.perf_counter() - 1.0 - cyc.slot * TS  # overdue: out at once
                other.send(stale)  # waiting in the master's queue when the SYNC goes out
                time.sleep(0.01)
                _, _, got = cyc.sync_and_collect()
                assert 0 not in got or got[0][obj.POSITION_ACTUAL] != 123_456
                tries.append((cyc.late_tpdo - late, got))
                if set(got) == {0, 1}:
                    break
    finally:
        other.shutdown()
        port.bus.shutdown()
    late, got = tries[-1]
    assert set(got) == {0, 1}  # both drives' fresh answers, and the stale one before them:
    assert late >= 1  # counted late (with any answer a starved try left behind)
