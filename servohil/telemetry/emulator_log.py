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
diagnose.  The bus loop only copies a few floats per node per SYNC; friction and
effect torques are computed where the recording translates (the writer process; in
lockstep the loop itself, while it waits).
"""

from __future__ import annotations

import argparse
import math
import struct
import time
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from servohil.plant import dynamics
from servohil.plant.effects.base import Terms
from servohil.plant.machine import Axis, Machine
from servohil.protocol import frames
from servohil.telemetry import schemas
from servohil.telemetry.common import (
    TimeBase,
    bus_time_ns,
    frame_payload,
    frame_record,
    open_recorder,
)
from servohil.telemetry.writer import Message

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
    """Load the numba kernel the writer process calls (`_truth`) before it is forked: it
    inherits the kernel loaded instead of starting numba itself at idle priority, behind
    the loops, which left a backlog for the emulator's exit to wait for."""
    for axis in plant.axes.values():
        p, tab = axis.kernel_params()
        dynamics.friction_force(dynamics.initial_state(), p, tab)


class EmulatorLog:
    """The recorder of `servohil emulate`; attach with `attach(emulator)`."""

    def __init__(self, path: str, run_id: str, args: argparse.Namespace, plant: Machine,
                 time_base: TimeBase) -> None:
        self.tb = time_base
        self.rec, self.c_tx, self.c_rx = open_recorder(path, "emulator", self._translate,
                                                       run_id, args, plant, time_base)
        ch = self.rec.channel
        self.c_event = ch("/emulator/events", schemas.EVENT)
        self.axes: dict[int, tuple] = {}
        for axis in sorted(plant.axes.values(), key=lambda a: a.node_id):
            effects = _torque_effects(axis)
            c_eff = (ch(f"/emulator/effects/{axis.name}",
                        schemas.effect_torques(axis.name, [n for n, _ in effects]))
                     if effects else None)
            self.axes[axis.node_id] = (ch(f"/emulator/truth/{axis.name}", schemas.AXIS_TRUTH),
                                       c_eff, effects, axis.screw_constant)
        self.syncs = 0
        self.echoes = 0
        self.emulator: Emulator | None = None
        self.params: dict[int, tuple] = {}  # node id -> (plant parameters, tables)
        self.put = self.rec.put
        _load_kernels(plant)
        self.rec.start()

    def attach(self, emulator: Emulator) -> None:
        """Hook into the emulator's frames, SYNCs and node events."""
        self.emulator = emulator
        self.rec.update(params={n.node_id: (n.p, n.cog) for n in emulator.node_list})

        def on_frame(direction, msg, now, put=self.put):
            if direction == "rx" and msg.arbitration_id in emulator.produced:
                self.echoes += 1  # our own frame, looped back by a multicast bus
                return
            put((direction, now, frame_record(msg)))

        def on_sync(now, put=self.put, nodes=emulator.node_list, kick=self.rec.kick):
            put(("sync", now, tuple((n.node_id, n.syncs, n.plant_time, n.plant.tolist(),
                                     n.torque_nm, n.torque_permille,
                                     n.encoder_counts) for n in nodes)))
            kick()

        emulator.on_frame = on_frame
        emulator.on_sync = on_sync
        emulator.recorder = self.rec
        for node in emulator.node_list:
            node.events.listeners.append(self._on_event)

    def _on_event(self, node_id: int, entry: list) -> None:
        t = self.emulator.t0 + entry[0] if self.emulator is not None else time.monotonic()
        self.put(("event", t, node_id, str(entry[1]), str(entry[2])))

    def close(self, summary: dict | None) -> dict:
        """Finish the file; the recording's own counts (messages, drops, echoes)."""
        return {**self.rec.close(summary), "echoes_not_logged": self.echoes}

    # --- the translation (writer process, or the lockstep loop while it waits) ---------

    def _translate(self, item: tuple[Any, ...]) -> Sequence[Message]:
        kind = item[0]
        if kind == "rx" or kind == "tx":
            _, now, r = item
            if kind == "rx" and r[0] == frames.SYNC_COB_ID:
                self.syncs += 1
            lt = self.tb.at(now, self.syncs)
            pub = lt if self.tb.lockstep else bus_time_ns(r, lt)
            return [(self.c_rx if kind == "rx" else self.c_tx, lt, pub, frame_payload(r))]
        if kind == "sync":
            return self._truth(item)
        if kind == "event":
            _, now, node, name, detail = item
            lt = self.tb.at(now, self.syncs)
            return [(self.c_event, lt, lt, schemas.EVENT.encode(node, name, detail))]
        return ()

    def _truth(self, item: tuple[Any, ...]) -> list[Message]:
        _, now, nodes = item
        lt = self.tb.at(now, self.syncs)
        out = []
        for node_id, syncs, plant_time, values, torque, permille, counts in nodes:
            state = np.asarray(values, dtype=float)
            c_truth, c_eff, effects, _r = self.axes[node_id]
            p, tab = self.params[node_id]
            try:
                friction = float(dynamics.friction_force(state, p, tab))
            except Exception:
                friction = math.nan
            out.append((c_truth, lt, lt, schemas.AXIS_TRUTH.struct.pack(
                syncs, plant_time, state[0], state[1], state[2], friction, counts, torque,
                permille)))
            if c_eff is not None:
                vals = [fn(state, torque, p) for _n, fn in effects]
                out.append((c_eff, lt, lt, _pack(vals)))
        return out


def _pack(values: list[float]) -> bytes:
    return struct.pack(f"<{len(values)}d", *values)
