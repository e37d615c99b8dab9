"""The plant axis behind a drive: the motor and mechanics (`plant.dynamics`), integrated
from SYNC to SYNC with the torque the drive applies, and its encoder.

The interval is one cycle in lockstep and the wall time in realtime (clock.py); in
realtime a torque change mid-interval first integrates the old torque up to it.  The
state (at rest at 0 at power-on) survives NMT resets: the machine does not stop
existing when its drive resets.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from servohil.plant import dynamics
from servohil.plant.machine import Axis

from .clock import MAX_REALTIME_STEP_S, Clock
from .events import EventLog

Reading = tuple[int, int, int]
"""What the drive reads off a plant state: (encoder counts, 0x6064, 0x606C)."""


class PlantAxis:
    def __init__(self, axis: Axis, clock: Clock, events: EventLog,
                 read: Callable[[np.ndarray], Reading]) -> None:
        self.axis = axis
        self.clock = clock
        self.events = events
        self.read = read
        """The drive's reading of a state (its units: `DriveNode.reading`)."""
        self.p, self.cog = axis.kernel_params()
        self.state = dynamics.initial_state()
        """[θ, ω, z, table side, time, commands] (dynamics' layout)."""
        self.time = 0.0
        """Plant time integrated so far [s]."""
        self.torque = 0.0
        """The torque on the shaft from now on [N m]."""
        self.wall: float | None = None
        """Wall time the plant is integrated up to (None before the first SYNC)."""
        self._ahead: tuple[tuple[float, float, int], np.ndarray, Reading] | None = None
        """`integrate_ahead`'s ((torque, dt, substeps), state one period on, its reading)."""
        self.warm_up()

    def warm_up(self) -> None:
        """Compile (or load from cache) the plant kernels before the first SYNC."""
        scratch = dynamics.initial_state()
        dynamics.advance(scratch, 0.0, 1e-3, 1, self.p, self.cog)
        dynamics.read_encoder(scratch, self.p, self.cog)

    def encoder(self, state: np.ndarray | None = None) -> int:
        """The encoder's multi-turn reading of a state (the current one by default)."""
        return int(dynamics.read_encoder(self.state if state is None else state, self.p,
                                         self.cog))

    def advance_to(self, now: float, cycle_us: int) -> Reading | None:
        """Integrate from the last SYNC (realtime: or torque change) up to `now`; the
        drive's reading of the new state when `integrate_ahead` had it ready."""
        if self.wall is None:
            self.wall = now  # the first SYNC: the interval starts here
            return None
        elapsed = now - self.wall
        if elapsed < 0.0 and self.clock.realtime:  # stamped before the last step: no step
            return None
        dt, nsub = self.clock.interval(cycle_us, elapsed)
        if self.clock.realtime and elapsed > MAX_REALTIME_STEP_S:
            self.events.record(now, "plant_gap", round(elapsed, 6))
        ahead, self._ahead = self._ahead, None
        reading = None
        if dt > 0.0:
            if ahead is not None and ahead[0] == (self.torque, dt, nsub):
                self.state[:] = ahead[1]
                reading = ahead[2]
            else:
                dynamics.advance(self.state, self.torque, dt, nsub, self.p, self.cog)
            self.time += dt
        self.wall = now
        return reading

    def integrate_ahead(self, cycle_us: int) -> None:
        """Lockstep: integrate the next period and read it as the drive will, now, while
        the master computes, off the SYNC -> TPDO path.  The plant's only input over the
        period is the torque (the interval is the nominal period whatever the wall time), so
        `advance_to` takes the result when torque and interval are still the ones used,
        and integrates itself otherwise: the same arithmetic either way, bit for bit."""
        if self.clock.realtime or self.wall is None:
            return
        dt, nsub = self.clock.interval(cycle_us, 0.0)
        if dt > 0.0:
            state = self.state.copy()
            dynamics.advance(state, self.torque, dt, nsub, self.p, self.cog)
            self._ahead = ((self.torque, dt, nsub), state, self.read(state))

    def discard_ahead(self) -> None:
        """The drive's reading changed (its units): `integrate_ahead`'s is stale."""
        self._ahead = None

    def set_torque(self, torque: float, now: float, cycle_us: int, *, integrate: bool) -> None:
        """The torque from `now` on (realtime, with `integrate`: the old one acted until
        now)."""
        if torque != self.torque and integrate and self.clock.realtime:
            self.advance_to(now, cycle_us)
        self.torque = torque
