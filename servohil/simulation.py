"""`servohil simulate`: the closed loop of both axes in one process, no bus.

Each axis runs the control law of `controller.law` against its plant from
`plant.dynamics`, sample by sample at Ts: encoder counts in, torque out, the torque
reaching the plant ``delay`` cycles later as on a bus with synchronous PDOs.  The axes
are mechanically independent, so each axis' loop is one numba call; the contour error
joins them afterwards.  The loop releases the GIL, so the two axes run on two
threads; on one thread (a sweep's worker) two rigid axes run as one loop that advances
their plants side by side (`dynamics.advance_pair`).  Deterministic: same inputs, same
arrays, whichever way the axes run.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np

from servohil.controller import references
from servohil.controller.law import TS, AxisLaw, Settings, law_step
from servohil.controller.tracking import AxisRun, Run
from servohil.numba_start import njit, njit_no_refcount
from servohil.plant import dynamics
from servohil.plant.machine import AXIS_NAMES, Axis, Machine

RefOf = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]
"""times -> (positions, velocities) of both axes' reference, shape (len(times), 2) each."""

SUBSTEPS = dynamics.SUBSTEPS


@njit(cache=True, inline="always")
def _control(k, ax):
    """Cycle k of one axis up to its plant: the encoder read, the law's step, the command
    queued ``delay`` cycles, the cycle's signals into ``rec``; returns the torque acting
    over the cycle.  ``ax`` is `_AxisJob.kernel_args`."""
    (state, pp, cog, _nsub, _ts, xhat, pend, qerr, out, applied, rec, u0, x0, flq, r, tmax,
     delay, quantum, shaped, mode, gain_kind, disc_kind, fric, amd, bmd, bmgd1, bmgd2, dts,
     poly, grid, table, ad_table, bd_table) = ax
    counts = dynamics.read_encoder(state, pp, cog)
    # the angle as the master computes it (`protocol.scaling.Scale.rad`), to the last bit
    cmd = law_step(counts * math.tau / pp[dynamics.CPR], k, xhat, pend, qerr, out, u0, x0,
                   flq, r, tmax, delay, quantum, shaped, mode, gain_kind, disc_kind, fric, amd,
                   bmd, bmgd1, bmgd2, dts, poly, grid, table, ad_table, bd_table)
    if delay == 0:
        torque = cmd
    else:
        torque = applied[0]
        for j in range(delay - 1):
            applied[j] = applied[j + 1]
        applied[delay - 1] = cmd
    rec[0, k] = counts
    rec[1, k] = torque
    rec[2, k] = out[1]
    rec[3, k] = out[2]
    rec[4, k] = out[3]
    rec[5, k] = out[4]
    rec[6, k] = state[0]
    rec[7, k] = state[1]
    rec[8, k] = state[2]
    rec[9, k] = cmd
    return torque


# The loops allocate nothing, so they are compiled without numba's reference counting,
# which would otherwise cost atomic counter updates per array argument of every call.

@njit_no_refcount(cache=True, nogil=True)
def _closed_loop(n, ax):
    """``n`` cycles of one axis."""
    state, pp, cog, nsub, ts = ax[0], ax[1], ax[2], ax[3], ax[4]
    for k in range(n):
        dynamics.advance(state, _control(k, ax), ts, nsub, pp, cog)


@njit_no_refcount(cache=True, nogil=True)
def _closed_loop_pair(n, ax, ay):
    """``n`` cycles of two `dynamics.pairable` axes on one thread, their plants advanced
    together (`dynamics.advance_pair`): the same bits as `_closed_loop` of each."""
    for k in range(n):
        tx = _control(k, ax)
        ty = _control(k, ay)
        dynamics.advance_pair(ax[0], tx, ax[1], ax[2], ay[0], ty, ay[1], ay[2], ax[4], ax[3])


COLUMNS = ("counts", "torque", "fhat", "theta_hat", "omega_hat", "z_hat",
           "theta", "omega", "z", "command")


@dataclass
class _AxisJob:
    """One axis' loop, designed and planned, ready to run (on any thread)."""

    law: AxisLaw
    state: np.ndarray
    pp: np.ndarray
    cog: np.ndarray
    nsub: int
    ts: float
    ref: np.ndarray
    t: np.ndarray
    cpr: int

    def kernel_args(self, rec: np.ndarray) -> tuple[Any, ...]:
        """The axis as `_closed_loop` takes it: plant, law state and its arguments, a zeroed
        queue of the commands on their way to the plant, and ``rec`` for the signals."""
        law = self.law
        return (self.state, self.pp, self.cog, self.nsub, self.ts, law.xhat, law.pend,
                law.qerr, law.out, np.zeros(law.settings.delay + 1), rec, *law.kernel_args())

    def signals(self) -> np.ndarray:
        """A fresh ``rec``: one row per column of COLUMNS, one entry per cycle."""
        return np.empty((len(COLUMNS), self.t.size))

    def result(self, rec: np.ndarray) -> AxisRun:
        return AxisRun(t=self.t, ref=self.ref, cpr=self.cpr,
                       data=dict(zip(COLUMNS, rec, strict=True)))

    def run(self) -> AxisRun:
        rec = self.signals()
        _closed_loop(self.t.size, self.kernel_args(rec))
        return self.result(rec)

    def pairs_with(self, other: _AxisJob) -> bool:
        """Whether the two axes' loops can run as one `_closed_loop_pair`."""
        return (self.t.size == other.t.size and self.ts == other.ts and self.nsub == other.nsub
                and dynamics.pairable(self.ts, self.nsub, self.pp, other.pp))


def run_pair(a: _AxisJob, b: _AxisJob) -> tuple[AxisRun, AxisRun]:
    """Two axes' loops on this thread at once (``a.pairs_with(b)``)."""
    rec_a, rec_b = a.signals(), b.signals()
    _closed_loop_pair(a.t.size, a.kernel_args(rec_a), b.kernel_args(rec_b))
    return a.result(rec_a), b.result(rec_b)


def prepare_axis(plant: Axis, model: Axis, settings: Settings, t: np.ndarray, ref_of: RefOf,
                 column: int, nsub: int = SUBSTEPS) -> _AxisJob:
    """Design and plan one axis; ``ref_of(times) -> (pos, vel)`` gives both axes' reference.

    The plant starts at rest at θ = 0 with relaxed bristles, as the emulated drive does
    at boot; the observer starts at its encoder reading.
    """
    law = AxisLaw(model, settings)
    tf = AxisLaw.frame_times(t.size, settings.delay, settings.ts)
    pos, vel = ref_of(tf)
    law.plan(pos[:, column], vel[:, column])
    ref = ref_of(t)[0][:, column]
    pp, cog = plant.kernel_params()
    law.reset(0.0)
    return _AxisJob(law, dynamics.initial_state(), pp, cog, nsub, settings.ts, ref, t,
                    plant.encoder_counts)


def run_axis(plant: Axis, model: Axis, settings: Settings, t: np.ndarray, ref_of: RefOf,
             column: int, nsub: int = SUBSTEPS) -> AxisRun:
    """Closed loop of one axis."""
    return prepare_axis(plant, model, settings, t, ref_of, column, nsub).run()


def _once_per_times(ref_of: RefOf) -> RefOf:
    """``ref_of`` evaluated once per distinct time array (each axis takes its column of the
    same evaluation)."""
    seen: list[tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]] = []

    def at(times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        for known, value in seen:
            if known.shape == times.shape and np.array_equal(known, times):
                return value
        seen.append((times, ref_of(times)))
        return seen[-1][1]

    return at


def simulate(plant: Machine, model: Machine, reference: references.Reference,
             settings_by_axis: dict[str, Settings], duration: float,
             nsub: int = SUBSTEPS, threads: int = 2) -> Run:
    """The closed loop of every axis the plant and model share, on up to ``threads`` threads
    (one per axis; a sweep runs many processes of one thread each, where two rigid axes
    run as one pair, `run_pair`)."""
    n = round(duration / TS)
    t = np.arange(n) * TS
    names = [(column, name) for column, name in enumerate(AXIS_NAMES)
             if name in plant.axes and name in model.axes]
    ref_of = _once_per_times(reference.at)

    def prepared(column: int, name: str) -> _AxisJob:
        return prepare_axis(plant.axis(name), model.axis(name), settings_by_axis[name], t,
                            ref_of, column, nsub)

    if threads <= 1 or len(names) <= 1:
        jobs = [prepared(column, name) for column, name in names]
        runs: tuple[AxisRun, ...]
        if len(jobs) == 2 and jobs[0].pairs_with(jobs[1]):
            runs = run_pair(*jobs)
        else:
            runs = tuple(job.run() for job in jobs)
        axes = {name: run for (_, name), run in zip(names, runs, strict=True)}
    else:  # each axis' loop starts as soon as it is planned, while the next one is planned
        with ThreadPoolExecutor(max_workers=min(threads, len(names))) as pool:
            futures = {name: pool.submit(prepared(column, name).run) for column, name in names}
            axes = {name: f.result() for name, f in futures.items()}
    return Run.of(axes, {name: plant.axis(name).screw_constant for name in axes})
