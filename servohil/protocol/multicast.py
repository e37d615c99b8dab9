"""The host-local multicast groups and ports of servohil's default bus, and each run's own.

The default bus is python-can's `udp_multicast` on an interface-local IPv6 group
(ffx1::/16, hop limit 0): the kernel loops its frames back to sockets on this host and
never transmits them.  Concurrent runs must not share a group and port: `run_channel`
picks one per run and `multicast_spec` turns it into a bus spec.  Linux delivers a
multicast datagram to every socket bound to its port whatever group that socket joined,
so the port matters as much as the group.

Apart from `bus` (which opens buses), so that `servohil run` can name its run's bus and
start its children before it imports python-can.
"""

from __future__ import annotations

import hashlib
import ipaddress
import secrets
import socket

DEFAULT_MULTICAST_GROUP = "ff11:7368:696c:6275:733a:6361:6e00:1"
"""Interface-local (scope 1), transient (flag 1) group used when the spec names none."""
DEFAULT_MULTICAST_PORT = 43113
MULTICAST_GROUP_PREFIX = 0xFF11_7368_696C  # ff11:7368:696c ("shil"), then 80 bits per run
PORT_RANGE = (20000, 60000)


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


def _free_udp_port() -> int:
    """A UDP port nobody on this host has bound just now (the OS picks it)."""
    with socket.socket(socket.AF_INET6, socket.SOCK_DGRAM) as probe:
        probe.bind(("::1", 0))
        return int(probe.getsockname()[1])
