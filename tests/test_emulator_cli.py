"""`servohil emulate` as a subprocess on its own multicast group and port.

SIGTERM/SIGINT stop it with exit 0 and the JSON summary; bad input is exit 2 with one line
on stderr. Also measures the SYNC -> TPDO round trip over the multicast bus (printed, not
asserted: no wall-clock limits in tests).
"""

import json
import os
import signal
import statistics
import subprocess
import sys
import time
import uuid

import pytest
from support.eds import EDS_DIR, PDO1_INVALID
from support.emulator import rpdo, tpdo_fields

from servohil import realtime
from servohil.protocol import objects as obj
from servohil.protocol.bus import open_bus
from servohil.protocol.cia402 import State, state_from_statusword
from servohil.protocol.frames import NmtCommand, encode_nmt, encode_sdo_request, encode_sync
from servohil.protocol.multicast import multicast_spec

pytestmark = pytest.mark.subprocess

BOOT_WAIT_S = 60.0  # interpreter start + numba cache load on a cold, loaded host
RECV_S = 5.0


def emulate(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "servohil", "emulate", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.fixture
def spec():
    return multicast_spec(f"test-emulate-{uuid.uuid4()}")


@pytest.fixture
def master(spec):
    bus = open_bus(spec)
    yield bus
    bus.shutdown()


@pytest.fixture
def process(spec, master):
    procs = []

    def start(*extra: str) -> subprocess.Popen:
        proc = emulate("--bus", spec, "--json", *extra)
        procs.append(proc)
        return proc

    yield start
    for proc in procs:
        if proc.poll() is None:
            proc.kill()
        proc.communicate(timeout=30)


def wait_for(bus, want, timeout=RECV_S):
    """Frames until one satisfies `want` (skipping our own multicast echoes)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        msg = bus.recv(0.1)
        if msg is not None and want(msg):
            return msg
    raise AssertionError("expected frame did not arrive")


def boot(bus):
    seen = set()
    deadline = time.monotonic() + BOOT_WAIT_S
    while seen != {1, 2} and time.monotonic() < deadline:
        msg = bus.recv(0.5)
        if msg is not None and msg.arbitration_id in (0x701, 0x702) and msg.data == b"\x00":
            seen.add(msg.arbitration_id - 0x700)
    assert seen == {1, 2}, "no boot-up from the emulator"


def sdo_write_u8(bus, node, index, sub, value):
    bus.send(encode_sdo_request(node, bytes([0x2F]) + index.to_bytes(2, "little")
                                + bytes([sub, value, 0, 0, 0])))
    reply = wait_for(bus, lambda m: m.arbitration_id == 0x580 + node)
    assert reply.data[0] == 0x60


def finish(proc, sig=signal.SIGTERM):
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=30)
    return proc.returncode, out, err


def test_sigterm_exits_0_with_json_summary_after_a_session(process, master):
    proc = process("--clock", "lockstep")
    boot(master)
    master.send(encode_nmt(NmtCommand.START))
    sdo_write_u8(master, 1, *obj.MODES_OF_OPERATION, 10)
    statuses, positions, round_trips = [], [], []
    for k in range(300):
        cw = 0x06 if k == 0 else 0x07 if k == 1 else 0x0F
        master.send(rpdo(1, cw, 60))
        sent = time.perf_counter()
        master.send(encode_sync())
        tpdos = {}
        while len(tpdos) < 2:
            msg = wait_for(master, lambda m: m.arbitration_id in (0x181, 0x182))
            tpdos[msg.arbitration_id] = tpdo_fields(msg)
        round_trips.append(time.perf_counter() - sent)
        statuses.append(state_from_statusword(tpdos[0x181][0]))
        positions.append(tpdos[0x181][1])
    assert statuses[-1] is State.OPERATION_ENABLED
    assert positions[-1] > positions[0]
    code, out, err = finish(proc)
    assert code == 0, err
    summary = json.loads(out)
    assert summary["syncs"] == 300
    assert summary["frames"]["received"]["sync"] == 300
    assert summary["frames"]["sent"]["tpdo"] == 600
    # its own frames, looped back by multicast, are dropped by the kernel before they arrive
    assert summary["frames"]["echo_filter"] is True
    assert summary["frames"]["received"].get("echo", 0) == 0
    assert summary["frames"]["bad"] == {}
    assert summary["plant_time_s"] == pytest.approx(0.299)
    node = summary["nodes"]["1"]
    assert node["cia402"] == "Switch On Disabled"  # disabled at shutdown
    assert node["final_torque_permille"] == 0 and node["theta_rad"] > 0
    assert {"nmt", "cia402", "shutdown"} <= {e[1] for e in node["events"]}
    rt = sorted(round_trips[10:])
    print(f"\nSYNC -> both TPDOs over udp_multicast, master's view: median "
          f"{1e6 * statistics.median(rt):.0f} us, p99 {1e6 * rt[int(0.99 * len(rt))]:.0f} us;"
          f" in-process turnaround {summary['sync_turnaround_us']}")


def test_sigint_also_exits_0(process, master):
    proc = process()
    boot(master)
    code, out, err = finish(proc, signal.SIGINT)
    assert code == 0, err
    assert set(json.loads(out)["nodes"]) == {"1", "2"}


def test_exit_after_and_idle_exit(process, master):
    proc = process("--exit-after", "0.5")
    boot(master)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    assert json.loads(out)["syncs"] == 0
    proc = process("--idle-exit", "0.3")
    boot(master)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    assert json.loads(out)["frames"]["sent"]["bootup"] == 2


@pytest.mark.parametrize("args", [
    ["--plant", "/nonexistent/plant.toml"],
    ["--bus", "nosuchinterface:x"],
    ["--bus", "udp_multicast:ff02::1"],  # link scope: could leave the host
    ["--clock", "sundial"],
    ["--period", "0"],
    ["--substeps", "-3"],
    ["--exit-after", "soon"],
    ["--eds", "/nonexistent/drive.eds"],
    ["--eds", str(EDS_DIR)],
    ["--eds", str(EDS_DIR / "broken" / "no_statusword.eds")],
])
def test_bad_input_is_one_line_exit_2(args):
    proc = emulate(*args)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 2
    assert out == ""
    assert len(err.strip().splitlines()) == 1, err
    assert "Traceback" not in err


def test_eds_drives_answer_as_their_eds(process, master):
    """--eds: every axis is the foreign drive (its 0x608F), our 0x2100 is gone, and the
    summary names the EDS."""
    proc = process("--clock", "lockstep", "--no-record", "--eds", str(PDO1_INVALID))
    boot(master)
    for node in (1, 2):
        master.send(encode_sdo_request(node, bytes([0x40, 0x8F, 0x60, 0x01, 0, 0, 0, 0])))
        reply = wait_for(master, lambda m, n=node: m.arbitration_id == 0x580 + n)
        assert int.from_bytes(reply.data[4:8], "little") == 1 << 17
        master.send(encode_sdo_request(node, bytes([0x40, 0x00, 0x21, 0x00, 0, 0, 0, 0])))
        reply = wait_for(master, lambda m, n=node: m.arbitration_id == 0x580 + n)
        assert reply.data[0] == 0x80 and int.from_bytes(reply.data[4:8], "little") == (
            0x06020000)
    rc, out, err = finish(proc)
    assert rc == 0, err
    assert json.loads(out)["nodes"]["1"]["eds"] == str(PDO1_INVALID)


def test_timeout_periods_sets_the_drives_0x2100(process, master):
    """--timeout-periods is the drives' 0x2100 as read back over SDO (expedited upload)."""
    proc = process("--clock", "lockstep", "--timeout-periods", "150", "--no-record")
    boot(master)
    for node in (1, 2):
        master.send(encode_sdo_request(node, bytes([0x40, 0x00, 0x21, 0x00, 0, 0, 0, 0])))
        reply = wait_for(master, lambda m, n=node: m.arbitration_id == 0x580 + n)
        assert reply.data[0] & 0xE0 == 0x40  # upload response, not an abort
        assert int.from_bytes(reply.data[4:8], "little") == 150
    rc, _, err = finish(proc)
    assert rc == 0, err


def _fifo_permitted() -> bool:
    probe = subprocess.run([sys.executable, "-c", "from servohil import realtime; "
                            "print(realtime.fifo())"], capture_output=True, text=True)
    return probe.stdout.strip() == "True"


@pytest.mark.parametrize("clock", ["realtime", "lockstep"])
def test_realtime_drives_run_at_fifo_priority_where_permitted(process, master, clock):
    """Realtime: the drives' loop asks for SCHED_FIFO, as the master's does (without it
    the drives answered 68-183 SYNCs of 30 000 too late to use); lockstep keeps its
    normal policy (nothing there runs against a clock)."""
    proc = process("--clock", clock)
    boot(master)  # the boot-up is sent once the loop runs, after the policy was set
    policy = os.sched_getscheduler(proc.pid)
    fifo = clock == "realtime" and _fifo_permitted()
    assert policy == (os.SCHED_FIFO if fifo else os.SCHED_OTHER)
    if fifo:
        assert os.sched_getparam(proc.pid).sched_priority == realtime.FIFO_PRIORITY
    code, _out, err = finish(proc)
    assert code == 0, err
