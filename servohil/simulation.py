"""`servohil simulate`: the closed loop of both axes in one process, no bus.

Each axis runs the control law of `controller.law` against its plant from
`plant.dynamics`, sample by sample at Ts: encoder counts in, torque out, the torque
reaching the plant ``delay`` cycles later as on a bus with synchronous PDOs.  The axes
are mechanically independent, so each axis' loop is one numba call; the contour error
joins them afterwards.  The loop releases the GIL, so the two axes run on two
threads.  Deterministic: same inputs, same arrays.
"""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from servohil.controller import references
from servohil.controller.contour import contour_error
from servohil.controller.law import TS, AxisLaw, Settings, law_step
from servohil.plant import dynamics
from servohil.plant.machine import Axis, Machine

SUBSTEPS = 10  # plant sub-steps per Ts (100 µs); see tests/test_plant.py for convergence


@njit(cache=True, nogil=True)
def _closed_loop(n, state, pp, cog, nsub, ts, xhat, pend, qerr, out, rec,
                 u0, x0, flq, r, tmax, delay, quantum, shaped,
                 mode, gain_kind, disc_kind, fric, amd, bmd, bmgd1, bmgd2, dts, poly, grid, table,
                 ad_table, bd_table):
    cpr = pp[dynamics.CPR]
    q = 2.0 * math.pi / cpr
    applied = np.zeros(delay + 1)
    for k in range(n):
        counts = dynamics.encoder_counts(state[0], pp)
        cmd = law_step(counts * q, k, xhat, pend, qerr, out, u0, x0, flq, r, tmax, delay,
                       quantum, shaped, mode, gain_kind, disc_kind, fric, amd, bmd, bmgd1,
                       bmgd2, dts, poly, grid, table, ad_table, bd_table)
        if delay == 0:
            torque = cmd
        else:
            torque = applied[0]
            for j in range(delay - 1):
                applied[j] = applied[j + 1]
            applied[delay - 1] = cmd
        rec[k, 0] = counts
        rec[k, 1] = torque
        rec[k, 2] = out[1]
        rec[k, 3] = out[2]
        rec[k, 4] = out[3]
        rec[k, 5] = out[4]
        rec[k, 6] = state[0]
        rec[k, 7] = state[1]
        rec[k, 8] = state[2]
        rec[k, 9] = cmd
        dynamics.advance(state, torque, ts, nsub, pp, cog)


COLUMNS = ("counts", "torque", "fhat", "theta_hat", "omega_hat", "z_hat",
           "theta", "omega", "z", "command")


@dataclass
class AxisRun:
    t: np.ndarray
    ref: np.ndarray  # rad
    cpr: int
    data: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def ref_counts(self) -> np.ndarray:
        return self.ref * self.cpr / (2 * math.pi)

    @property
    def error_counts(self) -> np.ndarray:
        """Tracking error r − θ_measured in encoder counts."""
        return self.ref_counts - self.data["counts"]


@dataclass
class Run:
    axes: dict[str, AxisRun]
    contour_um: np.ndarray | None
    contour_counts: np.ndarray | None

    def summary(self) -> dict:
        out: dict = {"axes": {}}
        for name, a in self.axes.items():
            e = a.error_counts
            out["axes"][name] = {"rms_error_counts": float(np.sqrt(np.mean(e**2))),
                                 "max_error_counts": float(np.max(np.abs(e)))}
        if self.contour_um is not None:
            out["contour"] = {"rms_um": float(np.sqrt(np.mean(self.contour_um**2))),
                              "max_um": float(np.max(self.contour_um)),
                              "rms_counts": float(np.sqrt(np.mean(self.contour_counts**2))),
                              "max_counts": float(np.max(self.contour_counts))}
        return out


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

    def run(self) -> AxisRun:
        law = self.law
        rec = np.zeros((self.t.size, len(COLUMNS)))
        _closed_loop(self.t.size, self.state, self.pp, self.cog, self.nsub, self.ts,
                     law.xhat, law.pend, law.qerr, law.out, rec,
                     *law.kernel_args())
        return AxisRun(t=self.t, ref=self.ref, cpr=self.cpr,
                       data={c: rec[:, i].copy() for i, c in enumerate(COLUMNS)})


def prepare_axis(plant: Axis, model: Axis, settings: Settings, t: np.ndarray, ref_of,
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
    return _AxisJob(law, np.zeros(3), pp, cog, nsub, settings.ts, ref, t, plant.encoder_counts)


def run_axis(plant: Axis, model: Axis, settings: Settings, t: np.ndarray, ref_of,
             column: int, nsub: int = SUBSTEPS) -> AxisRun:
    """Closed loop of one axis."""
    return prepare_axis(plant, model, settings, t, ref_of, column, nsub).run()


def simulate(plant: Machine, model: Machine, reference: references.Reference,
             settings_by_axis: dict[str, Settings], duration: float,
             nsub: int = SUBSTEPS) -> Run:
    n = round(duration / TS)
    t = np.arange(n) * TS
    jobs = {name: prepare_axis(plant.axis(name), model.axis(name), settings_by_axis[name], t,
                               reference.at, column, nsub)
            for column, name in enumerate(("x", "y"))
            if name in plant.axes and name in model.axes}
    with ThreadPoolExecutor(max_workers=len(jobs) or 1) as pool:
        futures = {name: pool.submit(job.run) for name, job in jobs.items()}
        axes = {name: f.result() for name, f in futures.items()}
    contour_um = contour_counts = None
    if set(axes) == {"x", "y"}:
        ref_xy = reference.at(t)[0]
        cpr = plant.axis("x").encoder_counts
        meas = np.column_stack([axes["x"].data["counts"], axes["y"].data["counts"]])
        d_rad = contour_error(meas * 2 * math.pi / cpr, ref_xy)
        contour_um = d_rad * plant.axis("x").screw_constant * 1e6
        contour_counts = d_rad * cpr / (2 * math.pi)
    return Run(axes=axes, contour_um=contour_um, contour_counts=contour_counts)
