"""emulator.mcap: the frames the drives heard and sent, and the plants' ground truth.

Channels:

- ``/can/rx``, ``/can/tx`` (CanFrame): every frame received (except the echoes of the
  nodes' own frames on a multicast bus, counted) and every frame sent;
- ``/emulator/truth/<axis>`` (AxisTruth): per SYNC, the true angle, velocity, bristle
  state, LuGre force, encoder reading and the torque applied from this SYNC on;
- ``/emulator/effects/<axis>`` (EffectTorques_<axis>): per SYNC, the torque of each
  extra effect that acts as one (load, cogging, torque gain, two-mass coupling);
- ``/emulator/events`` (Event): every EventLog entry (NMT, CiA 402, faults, EMCY,
  timeouts, shutdown);
- metadata ``run``, ``machine`` (the true plant), ``summary``.

Ground truth is for tests and for checking models; analysis must not read it to
diagnose.  The loop packs every message itself as it happens (`Recorder.add`: one
struct call and a record), except that a SYNC and the frames its turnaround
sends are held until the TPDOs are out (`flush`, in the order they passed), and the
plant's truth comes after them; the writer process only compresses and writes.  In
lockstep the emulator has almost no time in which it waits, so a translation left for
later would stall it at the recording's next send (see writer).
"""

from __future__ import annotations

import argparse
import math
import struct
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import can
import numpy as np

from servohil.plant import dynamics
from servohil.plant.effects.base import Terms
from servohil.plant.machine import Axis, Machine
from servohil.protocol import frames
from servohil.telemetry import schemas
from servohil.telemetry.common import (
    TimeBase,
    bus_time_ns,
    message_payload,
    open_recorder,
)

if TYPE_CHECKING:
    from servohil.emulator.process import Emulator

TorqueOf = Callable[[np.ndarray, float, np.ndarray], float]
"""An effect's torque on the shaft [N m] at (plant state, applied torque, parameters)."""


def _torque_effects(axis: Axis) -> list[tuple[str, TorqueOf]]:
    """(name, torque(state, applied torque)) for each effect that is a torque on the shaft."""
    out: list[tuple[str, TorqueOf]] = []
    seen: dict[str, int] = {}
    for effect in axis.effects:
        t = Terms()
        try:
            effect.contribute(t)
        except Exception:  # an effect that needs others to contribute: not a torque here
            continue
        load, gain, cog = t.load_torque, t.torque_gain, list(t.cogging)
        coupled = getattr(t, "compliance", None) is not None or getattr(t, "backlash", 0) > 0
        if load == 0 and gain == 1 and not cog and not coupled:
            continue
        n = seen.get(effect.type, 0)
        seen[effect.type] = n + 1
        name = effect.type if n == 0 else f"{effect.type}_{n + 1}"

        def torque(state: np.ndarray, applied: float, p: np.ndarray, load: float = load,
                   gain: float = gain, cog: list[tuple[float, float, float]] = cog,
                   coupled: bool = coupled) -> float:
            th = state[0]
            tq = load + (gain - 1.0) * applied
            for a, h, ph in cog:
                tq += a * math.sin(h * th + ph)
            if coupled:
                tq += dynamics.coupling_torque(state[dynamics.TH] - state[dynamics.TH_L],
                                               state[dynamics.OM] - state[dynamics.OM_L], p)
            return tq

        out.append((name, torque))
    return out


def _load_kernels(plant: Machine) -> None:
    """Load the numba kernel the truth calls (`friction_force`) before the first SYNC."""
    for axis in plant.axes.values():
        p, tab = axis.kernel_params()
        dynamics.friction_force(dynamics.initial_state(), p, tab)


class EmulatorLog:
    """The recorder of `servohil emulate`; attach with `attach(emulator)`."""

    def __init__(self, path: str, run_id: str, args: argparse.Namespace, plant: Machine,
                 time_base: TimeBase) -> None:
        self.tb = time_base
        self.rec, self.c_tx, self.c_rx = open_recorder(path, "emulator", None, run_id, args,
                                                       plant, time_base, encode_here=True)
        ch = self.rec.channel
        self.c_event = ch("/emulator/events", schemas.EVENT)
        self.axes: dict[int, tuple] = {}
        for axis in sorted(plant.axes.values(), key=lambda a: a.node_id):
            effects = _torque_effects(axis)
            c_eff = (ch(f"/emulator/effects/{axis.name}",
                        schemas.effect_torques(axis.name, [n for n, _ in effects]))
                     if effects else None)
            self.axes[axis.node_id] = (ch(f"/emulator/truth/{axis.name}", schemas.AXIS_TRUTH),
                                       c_eff, [fn for _n, fn in effects])
        self.syncs = 0
        self.echoes = 0
        self.emulator: Emulator | None = None
        self._held: list[tuple[int, can.Message, float, int]] = []
        """A SYNC and the frames its turnaround sends (channel, frame, time, SYNCs), held
        until the TPDOs are out: recording them would lengthen the turnaround."""
        self._record: Callable[[int, can.Message, float, int], None] = lambda *a: None
        _load_kernels(plant)
        self.rec.start()

    @property
    def lags(self) -> bool:
        """The writer process has fallen behind (`Recorder.lags`)."""
        return self.rec.lags

    @property
    def idle_work(self) -> None:
        """None: every message is packed as it happens, nothing is left for the waits."""
        return None

    def attach(self, emulator: Emulator) -> None:
        """Hook into the emulator's frames, SYNCs and node events."""
        self.emulator = emulator
        add, at, lockstep = self.rec.add, self.tb.at, self.tb.lockstep
        produced, c_rx, c_tx = emulator.produced, self.c_rx, self.c_tx

        held = self._held

        def record(channel: int, msg: can.Message, now: float, syncs: int) -> None:
            lt = at(now, syncs)
            try:
                data = message_payload(msg)
            except Exception as exc:  # a frame no schema holds: counted, the loop goes on
                self.rec.failed(exc)
                return
            add(channel, lt, data, lt if lockstep else bus_time_ns(msg.timestamp, lt))

        self._record = record

        def on_frame(direction, msg, now):
            if direction == "rx":
                cob = msg.arbitration_id
                if cob in produced:
                    self.echoes += 1  # our own frame, looped back by a multicast bus
                    return
                if held:
                    self.flush()
                if cob == frames.SYNC_COB_ID:
                    self.syncs += 1
                    held.append((c_rx, msg, now, self.syncs))
                    return
                record(c_rx, msg, now, self.syncs)
            elif held and now == held[0][2]:  # a frame of the SYNC's own turnaround
                held.append((c_tx, msg, now, self.syncs))
            else:
                if held:
                    self.flush()
                record(c_tx, msg, now, self.syncs)

        truth = [(n, *self.axes[n.node_id], n.p, n.cog) for n in emulator.node_list]
        pack = schemas.AXIS_TRUTH.struct.pack

        def on_sync(now, kick=self.rec.kick):
            if held:
                self.flush()
            lt = at(now, self.syncs)
            for node, c_truth, c_eff, effects, p, tab in truth:
                state = node.plant  # read now: integrate_ahead comes after this
                torque = node.torque_nm
                try:
                    friction = float(dynamics.friction_force(state, p, tab))
                except Exception:
                    friction = math.nan
                try:
                    add(c_truth, lt, pack(node.syncs, node.plant_time, state[0], state[1],
                                          state[2], friction, node.encoder_counts, torque,
                                          node.torque_permille), lt)
                    if c_eff is not None:
                        add(c_eff, lt, _pack([fn(state, torque, p) for fn in effects]), lt)
                except Exception as exc:  # a state no schema holds: counted, the loop goes on
                    self.rec.failed(exc)
            kick()

        emulator.on_frame = on_frame
        emulator.on_sync = on_sync
        emulator.recorder = self
        for node in emulator.node_list:
            node.events.listeners.append(self._on_event)

    def flush(self) -> None:
        """Record the held frames of a SYNC's turnaround, in the order they passed."""
        for frame in self._held:
            self._record(*frame)
        self._held.clear()

    def _on_event(self, node_id: int, entry: list) -> None:
        if self._held:
            self.flush()
        t = self.emulator.t0 + entry[0] if self.emulator is not None else time.monotonic()
        lt = self.tb.at(t, self.syncs)
        self.rec.add(self.c_event, lt, schemas.EVENT.encode(node_id, str(entry[1]),
                                                            str(entry[2])), lt)

    def close(self, summary: dict | None) -> dict:
        """Finish the file; the recording's own counts (messages, drops, echoes)."""
        if self._held:
            self.flush()
        return {**self.rec.close(summary), "echoes_not_logged": self.echoes}


def _pack(values: list[float]) -> bytes:
    return struct.pack(f"<{len(values)}d", *values)
