"""Open a python-can bus from a spec string `INTERFACE[:CHANNEL][,key=value...]`.

The default, `udp_multicast`, needs no root and no kernel module: python-can's UDP multicast
interface on an interface-local IPv6 group (ffx1::/16) with hop limit 0, so the kernel only
loops frames back to sockets on this host and never transmits them. `open_bus` refuses any
multicast group or hop limit that could leave the host.

Multicast loops every frame back to every member of the group, the sender included
(python-can cannot turn that off: receive_own_messages=True raises), so a process receives
its own frames and must filter them, e.g. by accepting only the COB-IDs it consumes;
`echo_filter.drop_own` has the kernel drop them before they wake the process.

Concurrent runs must not share a group and port: `run_channel` picks one per run, and
`multicast_spec` turns it into a spec. Linux delivers a multicast datagram to every socket
bound to its port whatever group that socket joined, so the port matters as much as the group.
"""

from __future__ import annotations

import hashlib
import ipaddress
import secrets
import socket
import time

import can

from servohil.errors import ServohilError

DEFAULT_BUS_SPEC = "udp_multicast"
DEFAULT_MULTICAST_GROUP = "ff11:7368:696c:6275:733a:6361:6e00:1"
"""Interface-local (scope 1), transient (flag 1) group used when the spec names none."""
DEFAULT_MULTICAST_PORT = 43113
MULTICAST_GROUP_PREFIX = 0xFF11_7368_696C  # ff11:7368:696c ("shil"), then 80 bits per run
PORT_RANGE = (20000, 60000)


def parse_value(text: str) -> int | float | bool | str:
    """A spec value: true/false/yes/no -> bool, 0x/0o/0b/decimal -> int, float, else str."""
    lowered = text.strip().lower()
    if lowered in ("true", "yes", "on"):
        return True
    if lowered in ("false", "no", "off"):
        return False
    try:
        return int(lowered, 0)
    except ValueError:
        pass
    try:
        return float(lowered)
    except ValueError:
        return text.strip()


def parse_bus_spec(spec: str) -> tuple[str, str | None, dict[str, int | float | bool | str]]:
    """(interface, channel or None, options) of a spec; ServohilError if malformed.

    The channel is everything after the first ':' up to the first ',', so IPv6 groups
    (`udp_multicast:ff11::1,port=5000`) and `socketcan:vcan0` both work.
    """
    head, *pairs = spec.strip().split(",")
    interface, _, channel = head.partition(":")
    interface = interface.strip()
    if not interface:
        raise ServohilError(f"bus spec {spec!r}: no interface (expected INTERFACE[:CHANNEL])")
    options: dict[str, int | float | bool | str] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        key = key.strip()
        if not sep or not key.isidentifier():
            raise ServohilError(f"bus spec {spec!r}: malformed option {pair!r} (want key=value)")
        options[key] = parse_value(value)
    return interface, channel.strip() or None, options


def is_host_local_group(group: str) -> bool:
    """Whether `group` is an IPv6 multicast address of interface-local scope (ffx1::/16)."""
    try:
        address = ipaddress.IPv6Address(group)
    except ValueError:
        return False
    return address.is_multicast and (int(address) >> 112) & 0xF == 1


def run_channel(run_id: str | None = None) -> tuple[str, int]:
    """A (group, port) for one run: derived from `run_id`, or random with a free port.

    Both halves differ between runs so that concurrent runs never hear each other.
    """
    if run_id is None:
        suffix = secrets.randbits(80)
        port = _free_udp_port()
    else:
        digest = int.from_bytes(hashlib.sha256(run_id.encode()).digest()[:12], "big")
        suffix = digest >> 16
        port = PORT_RANGE[0] + digest % (PORT_RANGE[1] - PORT_RANGE[0])
    group = str(ipaddress.IPv6Address(MULTICAST_GROUP_PREFIX << 80 | suffix))
    return group, port


def multicast_spec(run_id: str | None = None) -> str:
    """A `udp_multicast` spec on this run's own group and port (see `run_channel`)."""
    group, port = run_channel(run_id)
    return f"udp_multicast:{group},port={port}"


def open_bus(spec: str | None = DEFAULT_BUS_SPEC, **overrides: object) -> can.BusABC:
    """Open the bus a spec names; None takes it from python-can's config file/environment.

    `overrides` are passed to python-can as keyword arguments (e.g. receive_own_messages).
    Any failure is a ServohilError with one line naming the problem.
    """
    if spec is None:
        spec = "python-can configuration"
        try:
            config = dict(can.util.load_config())
        except (can.CanError, ValueError) as exc:
            raise ServohilError(f"cannot open bus from {spec}: {exc}") from exc
        interface = str(config.pop("interface"))
        channel = config.pop("channel", None)
        options: dict[str, object] = dict(config)
    else:
        interface, channel, parsed = parse_bus_spec(spec)
        options = dict(parsed)
    options.update(overrides)
    if "interface" in options:
        raise ServohilError(f"bus spec {spec!r}: give the interface first, not as interface=")
    if "channel" in options:
        if channel is not None:
            raise ServohilError(f"bus spec {spec!r}: channel given twice")
        channel = options.pop("channel")
    if interface == "udp_multicast":
        channel = str(channel or DEFAULT_MULTICAST_GROUP)
        if not is_host_local_group(channel):
            raise ServohilError(
                f"bus spec {spec!r}: multicast group {channel!r} is not interface-local "
                "IPv6 (ffx1::/16); frames could leave this host"
            )
        options.setdefault("port", DEFAULT_MULTICAST_PORT)
        if options.setdefault("hop_limit", 0) != 0:
            raise ServohilError(f"bus spec {spec!r}: hop_limit must be 0 (host-local only)")
    elif interface not in can.interfaces.VALID_INTERFACES:
        known = ", ".join(sorted(can.interfaces.VALID_INTERFACES))
        raise ServohilError(f"bus spec {spec!r}: unknown interface {interface!r} (known: {known})")
    kwargs: dict[str, object] = {"interface": interface, **options}
    if channel is not None:
        kwargs["channel"] = channel
    return _open(kwargs, spec)


def _open(kwargs: dict[str, object], spec: str) -> can.BusABC:
    try:
        return can.Bus(**kwargs)  # type: ignore[arg-type]
    except (can.CanError, OSError, ValueError, TypeError, ImportError) as exc:
        reason = " ".join(str(exc).split()) or type(exc).__name__
        if "msgpack" in reason:
            reason += " (udp_multicast needs python-can[multicast])"
        raise ServohilError(f"cannot open bus {spec!r}: {reason}") from exc


def _free_udp_port() -> int:
    """A UDP port nobody on this host has bound just now (the OS picks it)."""
    with socket.socket(socket.AF_INET6, socket.SOCK_DGRAM) as probe:
        probe.bind(("::1", 0))
        return int(probe.getsockname()[1])


LOCKSTEP_SPIN_S = 2e-4
"""How long a lockstep loop polls for the other side's answer before it blocks: longer
than a turnaround (~0.1 ms), short enough to let go of a core soon when the other side
is away.  Measured (10 s lockstep runs, no recording): 0 gave 3.9x real time, 0.2 ms
4.8x, 0.5 ms 4.9x."""


def spin_recv(bus: can.BusABC, spin: float) -> can.Message | None:
    """A frame that arrives within ``spin`` seconds, polled for without blocking; None
    otherwise.  For lockstep, where each loop waits for the other's answer: a blocked
    process on this VM takes tens of µs to wake (the other side's send pays for the
    wake-up too), a polling one none.  Never for long: a poller holds its core."""
    end = time.perf_counter() + spin
    while True:
        msg = bus.recv(0.0)
        if msg is not None or time.perf_counter() >= end:
            return msg


def recv_polling(bus: can.BusABC, timeout: float, spin: float) -> can.Message | None:
    """``bus.recv(timeout)``, polled for first for up to ``spin`` (`spin_recv`; 0: not)."""
    msg = spin_recv(bus, min(spin, timeout)) if spin > 0.0 else None
    return msg if msg is not None else bus.recv(timeout)
