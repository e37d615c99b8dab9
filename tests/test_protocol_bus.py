"""Bus specs and opening: virtual, socketcan (where vcan0 exists), host-local UDP multicast."""

import importlib.util
import time
import uuid
from pathlib import Path

import can
import pytest

from servohil.errors import ServohilError
from servohil.protocol.bus import DEFAULT_BUS_SPEC, open_bus, parse_bus_spec
from servohil.protocol.multicast import is_host_local_group, multicast_spec, run_channel

needs_msgpack = pytest.mark.skipif(
    importlib.util.find_spec("msgpack") is None,
    reason="udp_multicast needs msgpack (python-can[multicast]) and it is not installed",
)
RECV_TIMEOUT = 2.0  # generous upper bound for a frame to arrive; never asserted on


def frame(cob_id: int, data: bytes = b"") -> can.Message:
    return can.Message(arbitration_id=cob_id, data=data, is_extended_id=False)


def drain(bus: can.BusABC, timeout: float = 0.2) -> list[can.Message]:
    out = []
    while (m := bus.recv(timeout)) is not None:
        out.append(m)
    return out


@pytest.mark.parametrize(
    ("spec", "parsed"),
    [
        ("virtual", ("virtual", None, {})),
        ("socketcan:vcan0", ("socketcan", "vcan0", {})),
        ("pcan:PCAN_USBBUS1,bitrate=1000000", ("pcan", "PCAN_USBBUS1", {"bitrate": 1000000})),
        (
            "udp_multicast:ff11::1,port=0x1234,fd=false,x=1.5,name=foo",
            ("udp_multicast", "ff11::1", {"port": 0x1234, "fd": False, "x": 1.5, "name": "foo"}),
        ),
        (
            " kvaser:0 , receive_own_messages = yes ",
            ("kvaser", "0", {"receive_own_messages": True}),
        ),
    ],
)
def test_parse_bus_spec(spec, parsed):
    assert parse_bus_spec(spec) == parsed


@pytest.mark.parametrize(
    ("spec", "reason"),
    [
        ("", "no interface"),
        (":vcan0", "no interface"),
        ("virtual,bitrate", "malformed option"),
        ("virtual,=3", "malformed option"),
        ("nosuchbus:0", "unknown interface 'nosuchbus'"),
        ("virtual:a,channel=b", "channel given twice"),
        ("virtual,interface=socketcan", "interface first"),
        ("udp_multicast:ff15::1", "not interface-local"),
        ("udp_multicast:ff02::1", "not interface-local"),
        ("udp_multicast:239.1.2.3", "not interface-local"),
        ("udp_multicast,channel=ff05::1", "not interface-local"),
        ("udp_multicast:ff11::1,hop_limit=1", "hop_limit must be 0"),
        ("udp_multicast:ff11::1,prot=5000",
         r"unknown key 'prot' for udp_multicast \(did you mean 'port'\?\); valid: .*hop_limit"),
        ("socketcn:vcan0", r"unknown interface 'socketcn' \(did you mean 'socketcan'\?\)"),
        ("socketcan:vcan0,bitrat=1000000", "unknown key 'bitrat' for socketcan"),
        ("virtual,rx_queue_siz=4", "did you mean 'rx_queue_size'"),
    ],
)
def test_bad_specs_are_one_line_servohil_errors(spec, reason):
    with pytest.raises(ServohilError, match=reason) as info:
        open_bus(spec)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("interface, keys", [
    ("udp_multicast", {"port", "hop_limit", "fd", "receive_own_messages", "can_filters"}),
    ("socketcan", {"fd", "local_loopback", "receive_own_messages", "ignore_rx_error_frames"}),
    ("kvaser", {"bitrate", "data_bitrate", "fd", "sjw", "tseg1", "tseg2", "driver_mode"}),
    ("virtual", {"rx_queue_size", "preserve_timestamps", "protocol"}),
])
def test_known_options_read_from_python_cans_own_classes(interface, keys):
    from servohil.protocol.bus import SERVOHIL_OPTIONS, known_options

    found = known_options(interface)
    assert keys | SERVOHIL_OPTIONS <= found
    assert "prot" not in found


def test_every_key_python_can_takes_is_accepted():
    """The spellings python-can's own classes take pass; what servohil reads (bitrate) too."""
    from servohil.protocol.bus import resolve

    assert resolve("virtual:x,rx_queue_size=4,bitrate=500000")["rx_queue_size"] == 4
    assert resolve("socketcan:vcan0,fd=true,bitrate=1000000")["fd"] is True
    assert resolve("kvaser:0,bitrate=1000000,data_bitrate=2000000,fd=1")["interface"] == "kvaser"


def test_no_socketcan_or_no_interface_says_what_to_do():
    """The errors the kernel gives for a missing vcan0 carry the commands that make one."""
    import errno

    from servohil.protocol.bus import VCAN_SETUP, _hint

    for code, text in ((errno.EAFNOSUPPORT, "[Errno 97] Address family not supported"),
                       (errno.ENODEV, "[Errno 19] No such device")):
        exc = OSError(code, text)
        assert VCAN_SETUP in _hint({"interface": "socketcan", "channel": "vcan0"}, exc, text)
    assert "ip link set can0 up type can" in _hint(
        {"interface": "socketcan", "channel": "can0"}, OSError(errno.ENODEV, "x"), "x")


def test_python_can_errors_become_servohil_errors():
    with pytest.raises(ServohilError, match="cannot open bus 'socketcan:nosuchcan9'"):
        open_bus("socketcan:nosuchcan9")


def test_virtual_bus_carries_frames_between_two_ends():
    channel = f"test-{uuid.uuid4()}"
    with open_bus(f"virtual:{channel}") as a, open_bus(f"virtual:{channel}") as b:
        a.send(frame(0x601, bytes(8)))
        got = b.recv(RECV_TIMEOUT)
        assert got is not None and got.arbitration_id == 0x601
        assert a.recv(0) is None  # virtual does not echo to the sender by default


@pytest.mark.skipif(not Path("/sys/class/net/vcan0").exists(), reason="no vcan0 on this host")
def test_socketcan_vcan0():
    with open_bus("socketcan:vcan0") as a, open_bus("socketcan:vcan0") as b:
        a.send(frame(0x080))
        got = b.recv(RECV_TIMEOUT)
        assert got is not None and got.arbitration_id == 0x080


def test_run_channels_are_host_local_and_distinct():
    assert run_channel("run-1") == run_channel("run-1")
    groups = {run_channel(f"run-{i}") for i in range(200)} | {run_channel() for _ in range(50)}
    assert len({g for g, _ in groups}) == 250
    assert all(is_host_local_group(g) and 20000 <= p < 65536 for g, p in groups)
    assert multicast_spec("x").startswith("udp_multicast:ff11:")


def test_default_spec_is_udp_multicast():
    assert parse_bus_spec(DEFAULT_BUS_SPEC)[0] == "udp_multicast"


@needs_msgpack
def test_multicast_echoes_own_frames_and_reaches_peers_only_on_the_same_run():
    spec = multicast_spec()
    with open_bus(spec) as a, open_bus(spec) as b, open_bus(multicast_spec()) as other:
        a.send(frame(0x181, b"\x27\x02"))
        mine, theirs = a.recv(RECV_TIMEOUT), b.recv(RECV_TIMEOUT)
        # The sender hears itself: receivers must filter their own frames.
        assert mine is not None and mine.arbitration_id == 0x181
        assert theirs is not None and bytes(theirs.data) == b"\x27\x02"
        assert drain(other) == []


def _tx_packets_off_host() -> int:
    total = 0
    for dev in Path("/sys/class/net").iterdir():
        if dev.name != "lo" and (dev / "statistics/tx_packets").exists():
            total += int((dev / "statistics/tx_packets").read_text())
    return total


@needs_msgpack
def test_multicast_frames_do_not_leave_the_host():
    count = 200
    with open_bus(multicast_spec()) as bus:
        before = _tx_packets_off_host()
        for i in range(count):
            bus.send(frame(0x080, bytes([i % 240 + 1])))
        sent_off_host = _tx_packets_off_host() - before
    assert sent_off_host < count // 2  # other traffic may add a few; our frames add none


def test_no_spec_takes_python_can_environment(monkeypatch):
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", f"env-{uuid.uuid4()}")
    with open_bus(None) as bus:
        assert bus.channel_info.startswith("Virtual bus channel env-")


def test_python_can_environment_cannot_send_off_host(monkeypatch):
    monkeypatch.setenv("CAN_INTERFACE", "udp_multicast")
    monkeypatch.setenv("CAN_CHANNEL", "ff15::1")
    with pytest.raises(ServohilError, match="not interface-local"):
        open_bus(None)


def test_spin_recv_polls_for_a_frame_without_blocking_and_gives_up():
    import threading

    from servohil.protocol.bus import spin_recv

    channel = f"spin-{uuid.uuid4()}"
    with can.Bus(interface="virtual", channel=channel) as a, \
            can.Bus(interface="virtual", channel=channel) as b:
        assert spin_recv(a, 0.01) is None
        b.send(frame(0x181, b"\x01"))
        assert spin_recv(a, 0.0).arbitration_id == 0x181  # already waiting: even with 0
        later = threading.Timer(0.005, lambda: b.send(frame(0x182, b"\x02")))
        later.start()
        got = spin_recv(a, RECV_TIMEOUT)  # arrives while it polls
        later.join()
        assert got is not None and got.arbitration_id == 0x182


class _Quiet:
    """A bus that answers only what is queued, and tells whether each receive polled."""

    def __init__(self) -> None:
        self.queued: list[can.Message] = []
        self.polls = self.blocks = 0

    def recv(self, timeout=None):
        if timeout == 0.0:
            self.polls += 1
        else:
            self.blocks += 1
        return self.queued.pop(0) if self.queued else None


def _polled(poller, bus, spin=1e-4, timeout=1.0) -> bool:
    before = bus.polls
    poller.recv(bus, timeout, spin)
    return bus.polls > before


def test_poller_stops_polling_while_polls_go_unanswered_and_polls_again_once_answered():
    from servohil.protocol.bus import MAX_POLL_BACKOFF, Poller

    bus, poller = _Quiet(), Poller()
    pattern = [_polled(poller, bus) for _ in range(1 + 1 + 1 + 2 + 1 + 4)]
    assert pattern == [True, False, True, False, False, True, False, False, False, False]
    for _ in range(400):
        poller.recv(bus, 1.0, 1e-4)
    assert poller.backoff == MAX_POLL_BACKOFF
    while poller.skip:
        poller.recv(bus, 1.0, 1e-4)
    bus.queued.append(frame(0x181, b"\x01"))
    assert poller.recv(bus, 1.0, 1e-4).arbitration_id == 0x181  # a poll answered
    assert poller.backoff == 0 and _polled(poller, bus)  # and the next one polls again


def test_poller_counts_neither_a_short_timeout_nor_a_receive_without_spin():
    from servohil.protocol.bus import Poller

    bus, poller = _Quiet(), Poller()
    assert _polled(poller, bus, spin=1e-3, timeout=1e-4)  # the timeout ends the poll
    assert poller.skip == 0 and poller.backoff == 0
    assert not _polled(poller, bus, spin=0.0)  # spin 0: blocks at once
    assert poller.skip == 0 and poller.backoff == 0
    bus.queued.append(frame(0x181, b"\x01"))
    assert poller.recv(bus, 1.0, 0.0).arbitration_id == 0x181


def _scheduler(monkeypatch, waiting_share: float) -> None:
    """`_schedstat` of a thread that waits ``waiting_share`` of its runnable time."""
    from servohil.protocol import bus as busmod

    clock = iter(range(10**9))

    def sched() -> tuple[int, int]:
        k = next(clock)
        return round(k * 1e6 * (1 - waiting_share)), round(k * 1e6 * waiting_share)
    monkeypatch.setattr(busmod, "_schedstat", sched)


def test_poller_does_not_poll_while_it_waits_for_a_core(monkeypatch):
    from servohil.protocol import bus as busmod

    _scheduler(monkeypatch, 0.5)  # a busy machine: half its runnable time without a core
    bus, poller = _Quiet(), busmod.Poller()
    bus.queued = [frame(0x181, b"\x01")] * (2 * busmod.CONTENTION_WINDOW - 1)
    assert all(_polled(poller, bus) for _ in range(2 * busmod.CONTENTION_WINDOW - 1))
    assert not _polled(poller, bus) and poller.contended  # the window's end: it blocks
    _scheduler(monkeypatch, 0.0)  # no wait from here on
    bus.queued = [frame(0x181, b"\x01")] * (2 * busmod.CONTENTION_WINDOW)
    for _ in range(2 * busmod.CONTENTION_WINDOW - 1):
        poller.recv(bus, 1.0, 1e-4)
    assert _polled(poller, bus) and not poller.contended  # a quiet window: it polls again


def test_poller_polls_on_when_it_waits_for_a_core_only_now_and_then(monkeypatch):
    """Short waits for a core (the peer's wake-ups onto this core, a recording's writer
    processes at SCHED_IDLE) are no busy machine: it polls on."""
    from servohil.protocol import bus as busmod

    _scheduler(monkeypatch, busmod.CONTENDED_WAIT / 4)
    bus, poller = _Quiet(), busmod.Poller()
    bus.queued = [frame(0x181, b"\x01")] * (3 * busmod.CONTENTION_WINDOW)
    assert all(_polled(poller, bus) for _ in range(3 * busmod.CONTENTION_WINDOW))
    assert not poller.contended


def test_a_threads_time_on_a_core_is_read_off_this_machine():
    from servohil.protocol import bus as busmod

    before = busmod._schedstat()
    end = time.perf_counter() + 0.05
    while time.perf_counter() < end:
        pass
    after = busmod._schedstat()
    assert before is not None and after is not None  # Linux here
    assert after[0] > before[0] and after[1] >= before[1]
