"""Open a python-can bus from a spec string `INTERFACE[:CHANNEL][,key=value...]`.

The default, `udp_multicast`, needs no root and no kernel module: python-can's UDP multicast
interface on an interface-local IPv6 group (ffx1::/16) with hop limit 0, so the kernel only
loops frames back to sockets on this host and never transmits them. `open_bus` refuses any
multicast group or hop limit that could leave the host.

Multicast loops every frame back to every member of the group, the sender included
(python-can cannot turn that off: receive_own_messages=True raises), so a process receives
its own frames and must filter them, e.g. by accepting only the COB-IDs it consumes;
`echo_filter.drop_own` has the kernel drop them before they wake the process.

A spec's options are checked against the interface's own constructor (`known_options`, read
from python-can's source) before anything opens: a misspelt key is refused by name, with the
keys the interface takes, instead of being swallowed by python-can's ``**kwargs``.

The groups and ports themselves, and each run's own, are `multicast`'s.
"""

from __future__ import annotations

import ast
import difflib
import errno
import functools
import importlib.util
import os
import time
from collections.abc import Callable, Iterable
from pathlib import Path

import can

from servohil.errors import ServohilError
from servohil.protocol.multicast import (
    DEFAULT_MULTICAST_GROUP,
    DEFAULT_MULTICAST_PORT,
    is_host_local_group,
)
from servohil.protocol.udp_wire import LeanUdpMulticastBus

DEFAULT_BUS_SPEC = "udp_multicast"
SERVOHIL_OPTIONS = frozenset({"bitrate"})
"""Spec keys servohil reads itself (the bus load is computed at ``bitrate``), accepted for
every interface; python-can passes them on or ignores them."""
VCAN_SETUP = ("sudo modprobe vcan && sudo ip link add dev vcan0 type vcan && "
              "sudo ip link set up vcan0")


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


def resolve(spec: str | None = DEFAULT_BUS_SPEC) -> dict[str, object]:
    """The keyword arguments `can.Bus` gets for ``spec``, every check done, nothing opened;
    None takes the spec from python-can's config file/environment.  Any problem is a
    one-line ServohilError, so a command can check its bus before it starts anything."""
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
    if "interface" in options:
        raise ServohilError(f"bus spec {spec!r}: give the interface first, not as interface=")
    if "channel" in options:
        if channel is not None:
            raise ServohilError(f"bus spec {spec!r}: channel given twice")
        channel = options.pop("channel")
    if interface not in can.interfaces.VALID_INTERFACES:
        known = ", ".join(sorted(can.interfaces.VALID_INTERFACES))
        raise ServohilError(f"bus spec {spec!r}: unknown interface {interface!r}"
                            f"{_did_you_mean(interface, can.interfaces.VALID_INTERFACES)} "
                            f"(known: {known})")
    valid = known_options(interface)
    unknown = sorted(set(options) - valid) if valid is not None else []
    if unknown and valid is not None:
        shown = sorted(k for k in valid if not k.startswith("_"))
        raise ServohilError(f"bus spec {spec!r}: unknown key {unknown[0]!r} for {interface}"
                            f"{_did_you_mean(unknown[0], shown)}; valid: {', '.join(shown)}")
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
    kwargs: dict[str, object] = {"interface": interface, **options}
    if channel is not None:
        kwargs["channel"] = channel
    return kwargs


def open_bus(spec: str | None = DEFAULT_BUS_SPEC, **overrides: object) -> can.BusABC:
    """Open the bus a spec names (`resolve`); None takes it from python-can's config.

    `overrides` are passed to python-can as keyword arguments (e.g. receive_own_messages).
    Any failure is a ServohilError with one line naming the problem and, where we know
    it, what to do.
    """
    kwargs = {**resolve(spec), **overrides}
    return _open(kwargs, spec or "python-can configuration")


def _open(kwargs: dict[str, object], spec: str) -> can.BusABC:
    try:
        if kwargs["interface"] == "udp_multicast":
            return _lean_multicast(kwargs)
        return can.Bus(**kwargs)  # type: ignore[arg-type]
    except (can.CanError, OSError, ValueError, TypeError, ImportError) as exc:
        reason = " ".join(str(exc).split()) or type(exc).__name__
        raise ServohilError(f"cannot open bus {spec!r}: {reason}"
                            + _hint(kwargs, exc, reason)) from exc


def _lean_multicast(kwargs: dict[str, object]) -> can.BusABC:
    """python-can's udp_multicast bus with the lean frame path (`udp_wire`), configured
    as ``can.Bus`` configures it (python-can's config sources fill in what is missing)."""
    config = dict(can.util.load_config(config=dict(kwargs)))
    del config["interface"]
    channel = config.pop("channel", None)
    return (LeanUdpMulticastBus(**config) if channel is None
            else LeanUdpMulticastBus(channel, **config))


def _did_you_mean(word: str, choices: Iterable[str]) -> str:
    close = difflib.get_close_matches(word, sorted(choices), n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _hint(kwargs: dict[str, object], exc: BaseException, reason: str) -> str:
    """What to do about a bus that did not open, where the cause is a common one."""
    if "msgpack" in reason:
        return " (udp_multicast needs python-can[multicast])"
    if kwargs.get("interface") != "socketcan":
        return ""
    code = getattr(exc, "errno", None) or getattr(exc.__cause__, "errno", None)
    channel = kwargs.get("channel")
    vcan = str(channel).startswith("vcan")
    setup = (VCAN_SETUP.replace("vcan0", str(channel)) if vcan
             else f"sudo ip link set {channel} up type can bitrate 1000000")
    if code == errno.EAFNOSUPPORT or "Address family not supported" in reason:
        load = setup if vcan else f"sudo modprobe can_raw, then {setup}"
        return (f"; this kernel offers no SocketCAN (not loaded, or a container without "
                f"it): {load}; or leave --bus out for the host-local udp_multicast bus")
    if code == errno.ENODEV or "No such device" in reason:
        return f"; no interface {channel!r}: {setup}"
    if code == errno.ENETDOWN or "Network is down" in reason:
        return f"; {channel} is down: sudo ip link set up {channel}"
    return ""


@functools.cache
def known_options(interface: str) -> frozenset[str] | None:
    """The keyword arguments python-can's ``interface`` takes: its bus class's ``__init__``
    parameters and the keys it reads from ``**kwargs``, found in its source (nothing is
    imported: many interfaces load vendor libraries on import); with `SERVOHIL_OPTIONS`
    and BusABC's ``can_filters``.  None where the source cannot tell (the class passes
    ``**kwargs`` on to code of its own, or reads keys it computes)."""
    found = _init_of(*can.interfaces.BACKENDS[interface])
    if found is None:
        return None
    init = found
    args = init.args
    keys: set[object] = {a.arg for a in args.args[1:] + args.kwonlyargs}
    kw = args.kwarg.arg if args.kwarg else None
    for node in ast.walk(init):
        if isinstance(node, ast.Call):
            f = node.func
            if (isinstance(f, ast.Attribute) and isinstance(f.value, ast.Name)
                    and f.value.id == kw and f.attr in ("get", "pop", "setdefault")):
                if not (node.args and isinstance(node.args[0], ast.Constant)):
                    return None
                keys.add(node.args[0].value)
            for k in node.keywords:
                if (k.arg is None and isinstance(k.value, ast.Name) and k.value.id == kw
                        and not _is_super_init(f)):
                    return None
        elif (isinstance(node, ast.Subscript) and isinstance(node.value, ast.Name)
              and node.value.id == kw):
            if not isinstance(node.slice, ast.Constant):
                return None
            keys.add(node.slice.value)
        elif (isinstance(node, ast.Compare) and isinstance(node.left, ast.Constant)
              and any(isinstance(c, ast.Name) and c.id == kw for c in node.comparators)):
            keys.add(node.left.value)
    if "timing" in keys:  # python-can builds `timing` from these (util._dict2timing)
        keys |= set(can.typechecking.BitTimingDict.__annotations__)
        keys |= set(can.typechecking.BitTimingFdDict.__annotations__)
    return frozenset(k for k in keys if isinstance(k, str)) | {"can_filters"} | SERVOHIL_OPTIONS


def _init_of(module: str, cls: str) -> ast.FunctionDef | None:
    """The ``__init__`` of class ``cls`` as written in ``module``'s source (or, for a
    package, in one of its files); None if not found."""
    spec = importlib.util.find_spec(module)
    if spec is None or spec.origin is None:
        return None
    origin = Path(spec.origin)
    files = sorted(origin.parent.glob("*.py")) if spec.submodule_search_locations else [origin]
    for path in files:
        try:
            tree = ast.parse(path.read_text(encoding="utf-8"))
        except (OSError, SyntaxError, UnicodeDecodeError):
            continue
        for node in tree.body:
            if isinstance(node, ast.ClassDef) and node.name == cls:
                for item in node.body:
                    if isinstance(item, ast.FunctionDef) and item.name == "__init__":
                        return item
                return None
    return None


def _is_super_init(f: ast.expr) -> bool:
    """Whether a call's function is ``super().__init__`` (kwargs handed to BusABC)."""
    return (isinstance(f, ast.Attribute) and f.attr == "__init__"
            and isinstance(f.value, ast.Call) and isinstance(f.value.func, ast.Name)
            and f.value.func.id == "super")


LOCKSTEP_SPIN_S = 2e-4
"""How long a lockstep loop polls for the other side's answer before it blocks: longer
than a turnaround (~0.1 ms), short enough to let go of a core soon when the other side
is away (`Poller` stops polling while it goes unanswered)."""
MAX_POLL_BACKOFF = 64
"""At most this many receives block without polling after a poll that went unanswered."""
CONTENTION_WINDOW = 256
"""Receives between two looks at how long the receiving thread waited for a core."""
CONTENDED_WAIT = 0.2
"""More than this share of a window's runnable time spent waiting for a core: the core
is shared, the next window does not poll (`Poller`)."""


def spin_recv(bus: can.BusABC, spin: float) -> can.Message | None:
    """A frame that arrives within ``spin`` seconds, polled for without blocking; None
    otherwise.  For lockstep, where each loop waits for the other's answer: a blocked
    process on this VM takes tens of µs to wake (the other side's send pays for the
    wake-up too), a polling one none.  Never for long: a poller holds its core."""
    end = time.perf_counter() + spin
    ready = waiting_check(bus)
    while True:
        msg = waiting_frame(bus, ready)
        if msg is not None or time.perf_counter() >= end:
            return msg


def waiting_check(bus: can.BusABC) -> Callable[[], bool] | None:
    """The bus's cheap look for a waiting frame (`LeanUdpMulticastBus.ready`), if it has
    one; None: only a `recv(0)` can tell."""
    ready = getattr(bus, "ready", None)
    return ready if callable(ready) else None


def waiting_frame(bus: can.BusABC, ready: Callable[[], bool] | None) -> can.Message | None:
    """A frame already waiting, without blocking (None: none); `ready` looks first."""
    return bus.recv(0.0) if ready is None or ready() else None


class Poller:
    """``bus.recv(timeout)``, polled for first for up to ``spin`` (`spin_recv`; 0: not),
    while polling pays.  It does not while the core is shared: a poller that spent more
    than `CONTENDED_WAIT` of its runnable time in `CONTENTION_WINDOW` receives waiting
    for a core (the scheduler's own count, `_schedstat`: a loaded machine) only spends
    the CPU time the other side waits for, and a blocked receiver is woken ahead of busy
    tasks.  Neither preemptions nor the machine's runnable tasks tell that: a side that
    blocks is woken by the other's send onto the sender's core and preempts it there,
    and a recording's writer processes (at SCHED_IDLE) are runnable and take a core now
    and then, which costs a loop a few per cent of its time, not the half a busy
    machine takes.
    Nor while the other side is not running: after a poll of the whole ``spin`` that no
    frame answered, the next receives block at once, twice as many after each further
    such poll, up to `MAX_POLL_BACKOFF`; a poll that a frame answers ends the back-off."""

    def __init__(self, idle: Callable[[], bool] | None = None) -> None:
        self.idle = idle
        """Other work, one short piece a call (False: none left), done while no frame is
        waiting before the receive waits (the recording's, in lockstep)."""
        self.skip = 0
        """Receives left that block without polling."""
        self.backoff = 0
        """How many the next unanswered poll makes block."""
        self.contended = False
        """The last window found the core shared."""
        self._count = 0
        self._sched: tuple[int, int] | None = None  # at the window's start

    def recv(self, bus: can.BusABC, timeout: float, spin: float) -> can.Message | None:
        if self.idle is not None:  # a frame waiting first, then a piece of work, …
            end = time.perf_counter() + timeout
            ready = waiting_check(bus)
            while True:
                msg = waiting_frame(bus, ready)
                if msg is not None:
                    return msg
                if time.perf_counter() >= end:
                    return None
                if not self.idle():
                    break
            timeout = max(0.0, end - time.perf_counter())
        if spin <= 0.0:
            return bus.recv(timeout)
        self._count += 1
        if self._count >= CONTENTION_WINDOW:
            sched = _schedstat()
            if sched is not None and self._sched is not None:
                ran, waited = sched[0] - self._sched[0], sched[1] - self._sched[1]
                self.contended = waited > CONTENDED_WAIT * (ran + waited)
            self._count, self._sched = 0, sched
        if self.contended:
            return bus.recv(timeout)
        if self.skip:
            self.skip -= 1
            return bus.recv(timeout)
        window = min(spin, timeout)
        msg = spin_recv(bus, window)
        if msg is not None:
            self.backoff = 0
            return msg
        if window >= spin:  # polled the whole spin, unanswered (not a timeout's end)
            self.backoff = min(max(1, 2 * self.backoff), MAX_POLL_BACKOFF)
            self.skip = self.backoff
        return bus.recv(timeout)


def _schedstat() -> tuple[int, int] | None:
    """(ns on a core, ns runnable waiting for one) of the calling thread so far (Linux's
    /proc/thread-self/schedstat); None where not known."""
    try:
        fd = os.open("/proc/thread-self/schedstat", os.O_RDONLY)
    except OSError:
        return None
    try:
        ran, waited, *_ = os.read(fd, 128).split()
        return int(ran), int(waited)
    except (OSError, ValueError):
        return None
    finally:
        os.close(fd)
