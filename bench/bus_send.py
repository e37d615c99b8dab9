"""What one frame's send costs on the default bus, by path, as ratios measured in one run.

Run: ``.venv/bin/python bench/bus_send.py [--frames 2000] [--rounds 7] [--markdown]``.

On a multicast group of its own, with a second bus joined to it (the other side's
socket, which the kernel delivers every frame to), it sends blocks of ``--frames`` RPDO
frames by three paths in turn, round after round, and drains every bus between
blocks: python-can's own `UdpMulticastBus.send` (msgpack, ``sendto``); the lean bus
through the bus socket's ``sendto`` (`udp_wire.pack`, as before the connected sender);
and the lean bus as it sends now, on its socket connected to the group
(`udp_wire.connected_sender`).  Each path's figure is the median over the rounds of its
µs a frame, and the ratios are within each round, so the host's minute-to-minute speed
cancels.  The loops send three frames a cycle from the controller and two TPDOs from
the emulator, each on the cycle's critical path.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import benchdoc
import can
from can.interfaces.udp_multicast import UdpMulticastBus

from servohil.protocol import udp_wire
from servohil.protocol.bus import open_bus, resolve
from servohil.protocol.multicast import multicast_spec

PYTHON_CAN = "python-can's UdpMulticastBus.send"
SENDTO = "lean, the bus socket's sendto"
CONNECTED = "lean, the connected socket (now)"


def _drain(*buses: can.BusABC) -> None:
    for bus in buses:
        while bus.recv(0.0) is not None:
            pass


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=2000, help="frames a block (default 2000)")
    ap.add_argument("--rounds", type=int, default=7, help="blocks of each path (default 7)")
    benchdoc.add_arguments(ap)
    args = ap.parse_args()
    if args.frames < 1 or args.rounds < 1:
        ap.error("--frames and --rounds must be at least 1")
    spec = multicast_spec()
    plain_kwargs = resolve(spec)
    del plain_kwargs["interface"]
    msg = can.Message(arbitration_id=0x201, data=bytes(range(6)), is_extended_id=False)
    with open_bus(spec) as lean, open_bus(spec) as other, \
            UdpMulticastBus(**plain_kwargs) as plain:  # type: ignore[arg-type]
        if not isinstance(lean, udp_wire.LeanUdpMulticastBus) or lean._sender is None:
            print("bench/bus_send.py: no connected sender on this host (not Linux, or the "
                  "group's interface is not known): nothing to compare", file=sys.stderr)
            return 1
        paths = {PYTHON_CAN: plain.send,
                 SENDTO: lambda m: lean._multicast.send(udp_wire.pack(m)),
                 CONNECTED: lean.send}
        us: dict[str, list[float]] = {name: [] for name in paths}
        for _round in range(args.rounds):
            for name, send in paths.items():
                _drain(lean, other, plain)
                t = time.perf_counter()
                for _ in range(args.frames):
                    send(msg)
                us[name].append((time.perf_counter() - t) / args.frames * 1e6)
        _drain(lean, other, plain)
    ratio_before = [a / b for a, b in zip(us[CONNECTED], us[SENDTO], strict=True)]
    ratio_plain = [a / b for a, b in zip(us[CONNECTED], us[PYTHON_CAN], strict=True)]
    result = {"frames": args.frames, "rounds": args.rounds, "us_per_frame": us,
              "connected_over_sendto": statistics.median(ratio_before),
              "connected_over_python_can": statistics.median(ratio_plain)}
    section = benchdoc.Section(
        "A frame's send on the default bus",
        f"`bench/bus_send.py --frames {args.frames} --rounds {args.rounds}`: blocks of "
        f"{args.frames} frames sent by each path in turn, {args.rounds} rounds, on a group "
        "of the bench's own with one other bus joined; µs a frame (median of the rounds, "
        "range), and the connected sender's time over each other path's within a round.")
    section.table(["path", "µs a frame", "range"],
                  [[name, f"{statistics.median(v):.2f}", f"{min(v):.2f}–{max(v):.2f}"]
                   for name, v in us.items()])
    section.line(f"connected sender over the bus socket's sendto: "
                 f"{result['connected_over_sendto']:.2f} (median of the rounds, "
                 f"{min(ratio_before):.2f}–{max(ratio_before):.2f}); over python-can's send: "
                 f"{result['connected_over_python_can']:.2f}")
    section.emit(args, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
