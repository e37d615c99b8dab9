"""The emulator's latency and reorder faults, frame by frame at scripted times.

The scripted master (support.emulator.Script) hands the emulator frames at explicit
times and runs its timers (`poll`) at explicit times, so when a held TPDO goes out is
checked without threads or wall-clock waits; one test runs the real loop on a `virtual`
bus and checks only that a TPDO is not sent before its delay (a lower bound, whatever the
load of the host).
"""

from __future__ import annotations

import time
import uuid

import can
import pytest
from support.emulator import PERIOD, RecordingBus, Script, rpdo, tpdo_fields

from servohil.emulator import faults
from servohil.emulator.clock import make_clock
from servohil.emulator.process import Emulator, running
from servohil.errors import ServohilError
from servohil.plant import machine
from servohil.protocol import objects as obj
from servohil.protocol.frames import NmtCommand, encode_nmt, encode_sdo_request, encode_sync

PLANT = machine.load("plant")
TPDO = (0x181, 0x182)
STEP = 1e-4  # the scripted master's poll step [s]


def scripted(*specs: str) -> Script:
    """Both drives operational, with the fault plan of ``specs``."""
    bus = RecordingBus()
    emu = Emulator(bus, PLANT, make_clock("lockstep", PERIOD, 10), t0=0.0,  # type: ignore[arg-type]
                   faults=faults.parse(list(specs)))
    script = Script(emu, bus)
    script.nmt(NmtCommand.START)
    return script


def tpdo_ids(frames: list[can.Message]) -> list[int]:
    return [m.arbitration_id for m in frames if m.arbitration_id in TPDO]


def injected(script: Script, node: int) -> list[str]:
    return [e[2] for e in script.emu.nodes[node].events.entries if e[1] == "fault_injected"]


def test_latency_holds_the_tpdos_without_holding_the_emulator():
    script = scripted("latency=2000")  # 2 ms, no jitter
    assert tpdo_ids(script.sync()) == []  # SYNC 1 at t = 1 ms: held until 3 ms
    sdo = script.send(encode_sdo_request(1, bytes([0x40, 0x00, 0x10, 0, 0, 0, 0, 0])))
    assert [m.arbitration_id for m in sdo] == [0x581]  # answered at once meanwhile
    assert tpdo_ids(script.sync()) == []  # SYNC 2 taken (t = 2 ms), its TPDOs held too
    assert script.emu.syncs == 2
    assert tpdo_ids(script.at(0.9e-3)) == []  # t = 2.9 ms
    assert tpdo_ids(script.at(0.2e-3)) == [0x181, 0x182]  # t = 3.1 ms: SYNC 1's
    assert tpdo_ids(script.at(1e-3)) == [0x181, 0x182]  # t = 4.1 ms: SYNC 2's
    assert script.emu.deadline() > 1.0  # nothing held: only the (off) timers
    for node in (1, 2):  # a standing condition: one event per drive
        assert injected(script, node) == ["TPDO latency 2000 µs ± 0 µs from here on"]
    summary = script.emu.summary()
    assert summary["frames"]["sent"]["tpdo"] == summary["frames"]["sent"]["tpdo_delayed"] == 4
    lat = summary["tpdo_latency_us"]
    assert lat["n"] == 4 and 2000 <= lat["mean"] <= lat["max"] <= 2100


def cycle(script: Script, *frames: can.Message) -> list[can.Message]:
    """``frames``, then a SYNC, then one period in poll steps: what the emulator sent."""
    sent = [m for f in frames for m in script.send(f)]
    sent += script.sync(STEP)
    for _ in range(round(PERIOD / STEP) - 1):
        sent += script.at(STEP)
    return sent


def test_jitter_keeps_each_drives_tpdos_in_order():
    """Independent delays may let one drive's TPDO pass the other's, never its own."""
    script = scripted("latency=1500:1400", "seed=3")
    script.write(1, *obj.MODES_OF_OPERATION, 10)
    sent: list[can.Message] = []
    for cw in (0x06, 0x07, 0x0F):
        sent += cycle(script, rpdo(1, cw, 300))
    for _ in range(200):
        sent += cycle(script, rpdo(1, 0x0F, 300))
    for _ in range(40):
        sent += script.at(STEP)
    ids = tpdo_ids(sent)
    assert ids.count(0x181) == ids.count(0x182) >= 200
    positions = [tpdo_fields(m)[1] for m in sent if m.arbitration_id == 0x181]
    assert positions[-1] - positions[0] > 1000  # the axis moves, so order shows
    assert positions == sorted(positions)  # node 1's TPDOs in SYNC order
    pairs = [ids[i:i + 2] for i in range(0, len(ids), 2)]
    assert [0x182, 0x181] in pairs  # node 2's passed node 1's at times
    lat = script.emu.summary()["tpdo_latency_us"]
    assert 100 <= lat["mean"] <= 2900 + 1e6 * STEP and lat["max"] <= 2900 + 1e6 * STEP


def test_latency_is_deterministic_for_a_seed():
    def frames(seed: int) -> list[tuple[int, float, bytes]]:
        script = scripted("latency=800:700", f"seed={seed}")
        script.bus.send = lambda m, timeout=None: out.append(  # type: ignore[method-assign]
            (m.arbitration_id, round(script.t, 6), bytes(m.data)))
        out: list[tuple[int, float, bytes]] = []
        for _ in range(50):
            cycle(script)
        return out

    assert frames(5) == frames(5)
    assert frames(5) != frames(6)


def test_reorder_swaps_the_two_drives_tpdos():
    script = scripted("reorder=1")
    for _ in range(3):
        assert tpdo_ids(script.sync()) == [0x182, 0x181]
    assert injected(script, 1) == ["TPDO reordered: sent after node 2's"] * 3
    assert injected(script, 2) == []
    assert script.emu.summary()["frames"]["sent"]["tpdo_reordered"] == 3
    assert tpdo_ids(scripted("reorder=0").sync()) == [0x181, 0x182]


def test_reorder_at_a_rate_each_swap_an_event():
    script = scripted("reorder=0.3", "seed=11")
    swapped = sum(tpdo_ids(script.sync()) == [0x182, 0x181] for _ in range(500))
    assert 100 < swapped < 200
    assert len(injected(script, 1)) == swapped


def test_reorder_survives_latency():
    script = scripted("reorder=1", "latency=1000")
    script.sync()
    assert tpdo_ids(script.at(1.1e-3)) == [0x182, 0x181]


@pytest.mark.parametrize("spec, needle", [
    ("latency=-5", "latency must be MEAN_US[:JITTER_US]"),
    ("latency=fast", "latency must be"),
    ("latency=100:-1", "latency must be"),
    ("latency=100:50:3", "latency must be"),
    ("latency=nan", "latency must be"),
    ("latency=inf", "latency must be"),
    ("latency=900000:200000", "together <= 1000000"),
    ("latency", "expected KEY=VALUE"),
    ("reorder=1.5", "reorder must be a probability 0..1"),
    ("reorder=often", "reorder must be a probability"),
])
def test_bad_specs_are_one_line_errors(spec, needle):
    with pytest.raises(ServohilError) as info:
        faults.parse([spec])
    assert needle in str(info.value) and "\n" not in str(info.value)


def test_plan_of_the_new_keys():
    plan = faults.parse(["latency=250", "reorder=0.1"])
    assert plan.latency == (250.0, 0.0) and plan.reorder == 0.1 and plan.active
    assert faults.parse(["latency=250:40"]).latency == (250.0, 40.0)
    assert faults.parse(["latency=0"]).active  # an explicit zero still goes through the queue


def test_latency_in_the_running_loop_on_a_virtual_bus():
    """The real loop holds the TPDO at least the delay after the SYNC was sent.  A SYNC
    the emulator (a thread of this process) handled too late to answer, as it counts in
    ``tpdo_withheld_late``, is followed by another: only then, never on a TPDO that
    merely fails to come."""
    delay = 0.02
    channel = f"emu-latency-{uuid.uuid4()}"
    emu = Emulator(can.Bus(interface="virtual", channel=channel), PLANT,
                   make_clock("realtime", PERIOD, 10),
                   faults=faults.parse([f"latency={delay * 1e6:g}"]))
    master = can.Bus(interface="virtual", channel=channel)
    try:
        with running(emu):
            master.send(encode_nmt(NmtCommand.START, 0))
            for _try in range(5):
                withheld = emu.sent["tpdo_withheld_late"]
                sent_at = time.monotonic()
                master.send(encode_sync())
                got: dict[int, float] = {}
                end = sent_at + 10.0
                while len(got) < 2 and time.monotonic() < end:
                    msg = master.recv(0.05)
                    if msg is not None and msg.arbitration_id in TPDO:
                        got[msg.arbitration_id] = time.monotonic()
                    elif not got and emu.sent["tpdo_withheld_late"] > withheld:
                        break  # this SYNC's answers were withheld: none will come
                if got or emu.sent["tpdo_withheld_late"] == withheld:
                    break
            assert len(got) == 2, "the held TPDOs never came"
        assert min(got.values()) - sent_at >= delay
        lat = emu.summary()["tpdo_latency_us"]
        assert lat["n"] == 2 and lat["mean"] >= delay * 1e6
    finally:
        master.shutdown()
        emu.bus.shutdown()
