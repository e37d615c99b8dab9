"""What both processes' recordings share: run directory, time base, frames, metadata.

Time: ``log_time`` is wall-clock ns since the Unix epoch at which a sample was taken.
In lockstep the run has no wall-clock timeline of its own, so a sample's time is the
run's start plus the simulated time: start + (index of the latest SYNC) × period, the
same in both processes, so their logs line up and repeat run after run.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from collections.abc import Callable
from importlib import metadata as importlib_metadata
from typing import TYPE_CHECKING, Any

import can
import numpy as np

from servohil.telemetry import schemas

if TYPE_CHECKING:
    from servohil.plant.machine import Machine
    from servohil.telemetry.writer import Recorder, Translate

PACKAGES = {"servohil": "servohil", "numpy": "numpy", "scipy": "scipy", "numba": "numba",
             "python-can": "can", "mcap": "mcap", "rerun-sdk": "rerun"}
"""The distributions whose versions a recording notes, and the module each installs."""


class TimeBase:
    """Turns (monotonic time, SYNCs seen) into a log_time in ns since the Unix epoch."""

    def __init__(self, lockstep: bool, period_s: float, start_ns: int | None = None,
                 clock: Callable[[], float] = time.perf_counter) -> None:
        self.lockstep = lockstep
        self.period_ns = round(period_s * 1e9)
        self.start_ns = time.time_ns() if start_ns is None else start_ns
        self.offset_ns = time.time_ns() - round(clock() * 1e9)  # wall - monotonic

    def at(self, t_mono: float, syncs: int) -> int:
        if self.lockstep:
            return self.start_ns + max(syncs - 1, 0) * self.period_ns
        return self.offset_ns + round(t_mono * 1e9)

    def at_many(self, t_mono: np.ndarray, syncs: np.ndarray) -> np.ndarray:
        """`at` of each pair, int64 ns: the same values (``round`` and ``np.rint`` both
        round half to even)."""
        if self.lockstep:
            return self.start_ns + np.maximum(syncs.astype(np.int64) - 1, 0) * self.period_ns
        return self.offset_ns + np.rint(t_mono * 1e9).astype(np.int64)


FrameRecord = tuple[int, bool, bool, bool, int, bytes, float]
"""(id, is_rtr, is_extended, is_error, dlc, data, timestamp): a frame as the loops hand it
to the recorder; it pickles ~10x faster than a can.Message (0.3 against 3.5 µs)."""


def frame_record(msg: can.Message) -> FrameRecord:
    return (msg.arbitration_id, msg.is_remote_frame, msg.is_extended_id, msg.is_error_frame,
            msg.dlc, bytes(msg.data), msg.timestamp)


def frame_message(r: FrameRecord) -> can.Message:
    """The can.Message again (in the writer process, for the frame decoders)."""
    return can.Message(arbitration_id=r[0], is_remote_frame=r[1], is_extended_id=r[2],
                       is_error_frame=r[3], dlc=r[4], data=r[5], timestamp=r[6], check=False)


def message_payload(msg: can.Message) -> bytes:
    """A frame in the CanFrame schema (the fields of can_msgs/Frame; the data field's
    ``8s`` pads and cuts to 8 bytes)."""
    return schemas.CAN_FRAME.struct.pack(msg.arbitration_id, msg.is_remote_frame,
                                         msg.is_extended_id, msg.is_error_frame, msg.dlc,
                                         msg.data)


def bus_time_ns(timestamp: float, fallback: int) -> int:
    """The bus's own timestamp of a frame (python-can, seconds since the epoch) in ns."""
    return round(timestamp * 1e9) if timestamp and timestamp > 1e9 else fallback


def versions() -> dict[str, str]:
    """Python's, the platform's and `PACKAGES`' versions: a module loaded already says
    its own (``__version__``, the same string), the others' distributions are looked up
    (a few ms each, in every recorded process's start)."""
    out = {"python": platform.python_version(), "platform": platform.platform()}
    for name, module in PACKAGES.items():
        version = getattr(sys.modules.get(module), "__version__", None)
        if isinstance(version, str):
            out[name] = version
            continue
        try:
            out[name] = importlib_metadata.version(name)
        except importlib_metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def run_metadata(process: str, run_id: str, args: argparse.Namespace,
                 time_base: TimeBase) -> dict[str, Any]:
    """The "run" metadata record: who wrote this file, how it was started, its clock."""
    settings = {k: v for k, v in vars(args).items() if k != "func"}
    return {"run_id": run_id, "process": process, "command_line": sys.argv,
            "settings": settings, "clock": "lockstep" if time_base.lockstep else "realtime",
            "period_ns": time_base.period_ns, "start_ns": time_base.start_ns,
            "versions": versions(), "pid": os.getpid()}


def machine_metadata(machine: Machine) -> dict[str, Any]:
    """The machine description used, as its source and its TOML text."""
    return {"source": machine.source, "toml": machine.text,
            "axes": {n: {"node_id": a.node_id, "encoder_counts": a.encoder_counts,
                         "rated_torque": a.rated_torque, "screw_constant": a.screw_constant,
                         "effects": [e.type for e in a.effects]}
                     for n, a in machine.axes.items()}}


def open_recorder(path: str, process: str, translate: Translate | None, run_id: str,
                  args: argparse.Namespace, machine: Machine, time_base: TimeBase,
                  counts: Callable[[], dict[str, Any]] | None = None,
                  encode_here: bool | None = None, end_item: tuple | None = None
                  ) -> tuple[Recorder, int, int]:
    """A Recorder with the run and machine metadata and the two frame channels
    registered; returns (recorder, tx channel id, rx channel id).  Items are translated
    in the loop's process (``encode_here``) by default in lockstep, where the loop polls
    (see writer)."""
    from servohil.telemetry.writer import Recorder

    rec = Recorder(path, f"servohil {process}", translate, counts=counts,
                   encode_here=time_base.lockstep if encode_here is None else encode_here,
                   end_item=end_item)
    rec.metadata("run", run_metadata(process, run_id, args, time_base))
    rec.metadata("machine", machine_metadata(machine))
    return rec, rec.channel("/can/tx", schemas.CAN_FRAME), rec.channel("/can/rx",
                                                                        schemas.CAN_FRAME)


def add_log_arguments(p: argparse.ArgumentParser) -> None:
    """--log-dir, --run-id, --run-start-ns, --no-record, for `control` and `emulate`."""
    p.add_argument("--log-dir", default=None,
                   help="directory for the recording (default: logs/<run-id>/)")
    p.add_argument("--run-id", default=None, help="run id (default: date-time-random)")
    p.add_argument("--run-start-ns", type=int, default=None,
                   help="lockstep timeline origin, ns since the epoch (default: now)")
    p.add_argument("--no-record", action="store_true", help="write no recording")
