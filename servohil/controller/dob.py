"""The LuGre disturbance observer (seed eq. (11)-(16)): design and the per-cycle update.

Observer state x̂ = [θ̂, ω̂, ẑ].  With α = |Rω| / g(Rω) (eq. (12), misprint mended) the
friction force of eq. (2)-(3) is F = σ1·Rω + (σ0 − σ0σ1α)·z + σ2·Rω; the σ2 part is in
the nominal model A_m, the rest enters through the screw.  Discretised at Ts as the
seed does (eq. (11), (13)):

    A_Ld = [[A_md − B_mgd2·σ1 e₂ᵀ,  −B_mgd1·(σ0 − σ0σ1α)],
            [0, −a_f,                b_f]]

with B_mg1 = [0, R/Jt]ᵀ (force → ω̇), B_mg2 = [0, R²/Jt]ᵀ (velocity-proportional
force → ω̇), b_f = e^{−σ0αTs} and −a_f = (1 − b_f)R/(σ0α) (→ R·Ts as α → 0).  The
seed prints B_mgd1 and B_mgd2 swapped and σ0 for σ1 in A_Ld11; the forms above are
the ones that follow from eq. (1)-(3) and are dimensionally consistent.

Gain: eq. (15)-(16), the steady Kalman predictor gain K = A P Cᵀ (R_Ld + C P Cᵀ)⁻¹ of
the frozen-velocity model, Q_Ld = I₃, R_Ld = 1e9.  Tabulated over ±2 rad/s and fitted
by a 4th-degree polynomial per velocity sign (the seed's implementation), or used
exactly from the table (linear interpolation).  Beyond ±2 rad/s the gain is held.
Mode ``none`` is a plain 2-state Kalman predictor on the nominal model (same weights),
so PTC alone has a velocity estimate; its friction estimate is zero.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from servohil.controller.lq import NominalModel, zoh
from servohil.controller.riccati import predictor_gains
from servohil.numba_start import njit, njit_no_refcount
from servohil.plant import params as P
from servohil.plant.friction import bristle_rate_coefficient
from servohil.plant.machine import Axis, Friction

Q_LD = 1.0  # Q_Ld = Q_LD·I, seed section 5
R_LD = 1e9
GAIN_RANGE = 2.0  # rad/s, seed section 5
POLY_DEGREE = 4
TABLE_POINTS = 401  # per sign, including 0

MODE_NONE, MODE_LUGRE = 0, 1
GAIN_POLY, GAIN_TABLE = 0, 1
DISC_SEED, DISC_EXACT = 0, 1
DISCRETISATIONS = ("seed", "exact")


@dataclass(frozen=True)
class DobDesign:
    """Everything the observer update needs, as arrays the numba kernel takes."""

    mode: int
    gain_kind: int
    disc_kind: int
    fric: np.ndarray  # plant-layout parameter vector of the observer's friction model
    amd: np.ndarray  # (2, 2)
    bmd: np.ndarray  # (2,)
    bmgd1: np.ndarray  # (2,)
    bmgd2: np.ndarray  # (2,)
    ts: float
    q: float  # the weights the gains were designed with: Q_Ld = q·I, R_Ld = r
    r: float
    poly: np.ndarray  # (2, 3, POLY_DEGREE + 1): [0] for ω >= 0, [1] for ω < 0 (np.polyval order)
    grid: np.ndarray  # (2 * TABLE_POINTS - 1,) uniform over [-2, 2]
    table: np.ndarray  # (len(grid), 3) exact gains
    ad_table: np.ndarray  # (len(grid), 3, 3) exact discretisation (DISC_EXACT), else empty
    bd_table: np.ndarray  # (len(grid), 3)

    def a_ld(self, omega: float) -> np.ndarray:
        """A_Ld(ω) of eq. (13), or its exact counterpart."""
        if self.disc_kind == DISC_EXACT:
            return exact_discretisation(omega, self.fric, self.ts)[0]
        return a_ld_matrix(omega, self.fric, self.amd, self.bmgd1, self.bmgd2, self.ts)

    def arrays(self) -> tuple[Any, ...]:
        """The arguments of `observer_update` after (xhat, u, innovation)."""
        return (self.mode, self.gain_kind, self.disc_kind, self.fric, self.amd, self.bmd,
                self.bmgd1, self.bmgd2, self.ts, self.poly, self.grid, self.table,
                self.ad_table, self.bd_table)

    def exact_gain(self, omega: float) -> np.ndarray:
        return riccati_gain(self.a_ld(omega), self.q, self.r)

    def poly_gain(self, omega: np.ndarray) -> np.ndarray:
        """Polynomial gains at each ω (clipped to ±2 rad/s), shape (len, 3)."""
        om = np.clip(np.asarray(omega, dtype=float), -GAIN_RANGE, GAIN_RANGE)
        out = np.empty((om.size, 3))
        for j in range(3):
            out[:, j] = np.where(om >= 0, np.polyval(self.poly[0, j], om),
                                 np.polyval(self.poly[1, j], om))
        return out


@njit(cache=True, inline="always")
def bristle_coefficients(omega, fric, ts):
    """(b_f, −a_f, σ0 − σ0σ1α) of eq. (11)-(13) at velocity ω."""
    r, s0, s1 = fric[P.R], fric[P.S0], fric[P.S1]
    rate = bristle_rate_coefficient(r * omega, fric)  # σ0 α
    x = rate * ts
    neg_af = r * ts if x < 1e-12 else -math.expm1(-x) / rate * r
    return math.exp(-x), neg_af, s0 - s1 * rate


def exact_discretisation(omega: float, fric: np.ndarray,
                         ts: float) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) of the frozen-α linear 3-state model discretised exactly (ZOH) at Ts.

    With α held, eq. (1)-(3) are linear in [θ, ω, z]:
    Jt ω̇ = u − R²(σ1 + σ2) ω − R σ0 (1 − σ1 α) z,  ż = R ω − σ0 α z.
    Our departure from the seed's eq. (13), whose ZOH of frozen z and ω misses the
    77 Hz pre-sliding mode within a 1 ms step (the σ1 damping alone has |λ Ts| ≈ 0.8).
    """
    a, b = exact_discretisations(np.array([omega]), fric, ts)
    return a[0], b[0]


def exact_discretisations(omegas: np.ndarray, fric: np.ndarray,
                          ts: float) -> tuple[np.ndarray, np.ndarray]:
    """`exact_discretisation` at each ω at once: (len, 3, 3) and (len, 3), the same bits."""
    r, s0, s1, s2, jt = fric[P.R], fric[P.S0], fric[P.S1], fric[P.S2], fric[P.JT]
    rate = np.array([bristle_rate_coefficient(r * w, fric) for w in omegas])
    ac = np.zeros((rate.size, 3, 3))
    ac[:, 0, 1] = 1.0
    ac[:, 1, 1] = -r * r * (s1 + s2) / jt
    ac[:, 1, 2] = -r * (s0 - s1 * rate) / jt
    ac[:, 2, 1] = r
    ac[:, 2, 2] = -rate
    a, b = zoh(ac, np.array([[0.0], [1.0 / jt], [0.0]]), ts)
    return a, b[..., 0]


def a_ld_matrix(omega: float, fric: np.ndarray, amd: np.ndarray, bmgd1: np.ndarray,
                bmgd2: np.ndarray, ts: float) -> np.ndarray:
    bf, neg_af, cz = bristle_coefficients(omega, fric, ts)
    a = np.zeros((3, 3))
    a[:2, :2] = amd
    a[:2, 1] -= bmgd2 * fric[P.S1]
    a[:2, 2] = -bmgd1 * cz
    a[2, 1] = neg_af
    a[2, 2] = bf
    return a


def riccati_gain(a: np.ndarray, q: float = Q_LD, r: float = R_LD) -> np.ndarray:
    """Predictor gain of eq. (15) from the filter Riccati equation (16), Q = q·I, R = r.

    ``a`` may be a stack (..., n, n) of A_Ld; returns (..., n).  Solved by doubling
    (`riccati`), all grid points at once: each gain agrees with the QZ solution of
    `scipy.linalg.solve_discrete_are` to within 1e-7 of its peak over the grid.
    """
    return predictor_gains(a, q * np.eye(a.shape[-1]), r)


def design(axis: Axis, mode: str, ts: float, exact_gain: bool = False,
           discretisation: str = "seed", friction: Friction | None = None,
           q: float = Q_LD, r: float = R_LD) -> DobDesign:
    """Design the observer for an axis of the model; ``mode`` is none, sym or asym.

    ``sym`` uses eq. (4) with the positive-direction levels for both directions (the
    seed: "let F_c and F_s be F_c+ and F_s+"); ``asym`` uses eq. (5).  ``q``, ``r``:
    the weights of eq. (16), Q_Ld = q·I and R_Ld = r.
    """
    f = friction or axis.friction
    if mode == "asym" and not f.asymmetric:
        raise ValueError("dob asym needs fc_neg and fs_neg in the model's friction")
    if mode == "sym":
        f = f.symmetric()
    fric, _cog = axis.kernel_params(f)
    key = (fric.tobytes(), mode, ts, exact_gain, discretisation, q, r)
    if key not in _DESIGNS:
        _DESIGNS[key] = _design(axis, fric, mode, ts, exact_gain, discretisation, (q, r))
        while len(_DESIGNS) > _REMEMBERED:
            _DESIGNS.pop(next(iter(_DESIGNS)))
    return _DESIGNS[key]


_DESIGNS: dict[tuple, DobDesign] = {}  # axes often share a design
_REMEMBERED = 8  # the last designs kept (a sweep's worker designs many)


def _design(axis: Axis, fric: np.ndarray, mode: str, ts: float, exact_gain: bool,
            discretisation: str, weights: tuple[float, float]) -> DobDesign:
    nominal = NominalModel.of(axis)
    amd, bmd = nominal.discrete(ts)
    r, jt = axis.screw_constant, axis.total_inertia
    _, bmgd1 = zoh(nominal.a, np.array([[0.0], [r / jt]]), ts)
    _, bmgd2 = zoh(nominal.a, np.array([[0.0], [r * r / jt]]), ts)
    grid = np.linspace(-GAIN_RANGE, GAIN_RANGE, 2 * TABLE_POINTS - 1)
    poly = np.zeros((2, 3, POLY_DEGREE + 1))
    exact = discretisation == "exact" and mode != "none"
    ad_table = np.zeros((grid.size if exact else 1, 3, 3))
    bd_table = np.zeros((grid.size if exact else 1, 3))
    if exact:
        ad_table, bd_table = exact_discretisations(grid, fric, ts)
    if mode == "none":
        k2 = riccati_gain(amd, *weights)
        table = np.tile(np.r_[k2, 0.0], (grid.size, 1))
        poly[:, :, -1] = np.r_[k2, 0.0]
    else:
        mats = ad_table if exact else np.array(
            [a_ld_matrix(w, fric, amd, bmgd1[:, 0], bmgd2[:, 0], ts) for w in grid])
        table = riccati_gain(mats, *weights)
        mid = TABLE_POINTS - 1
        for side, sl in ((0, slice(mid, None)), (1, slice(None, mid + 1))):
            for j in range(3):
                poly[side, j] = np.polyfit(grid[sl], table[sl, j], POLY_DEGREE)
    return DobDesign(
        mode=MODE_NONE if mode == "none" else MODE_LUGRE,
        gain_kind=GAIN_TABLE if exact_gain else GAIN_POLY,
        disc_kind=DISC_EXACT if exact else DISC_SEED,
        fric=fric, amd=amd, bmd=bmd[:, 0], bmgd1=bmgd1[:, 0], bmgd2=bmgd2[:, 0], ts=ts,
        q=weights[0], r=weights[1], poly=poly, grid=grid, table=table, ad_table=ad_table,
        bd_table=bd_table,
    )


@njit(cache=True, inline="always")
def _grid_position(omega, grid):
    """(index, fraction) of ω (held within the grid) for linear interpolation."""
    w = min(max(omega, grid[0]), grid[-1])
    x = (w - grid[0]) / (grid[1] - grid[0])
    i = min(int(x), grid.shape[0] - 2)
    return i, x - i


@njit(cache=True, inline="always")
def _gain(omega, j, gain_kind, poly, grid, table):
    if gain_kind == GAIN_POLY:
        w = min(max(omega, -GAIN_RANGE), GAIN_RANGE)
        side = 0 if w >= 0.0 else 1
        acc = 0.0
        for i in range(poly.shape[2]):  # Horner, indexed in place: no view per call
            acc = acc * w + poly[side, j, i]
        return acc
    i, t = _grid_position(omega, grid)
    return table[i, j] * (1.0 - t) + table[i + 1, j] * t


@njit(cache=True, inline="always")
def friction_estimate(xhat: np.ndarray, mode: int, fric: np.ndarray) -> float:
    """F̂ = σ1·R·ω̂ + (σ0 − σ0σ1α̂)·ẑ (the seed's estimate; the σ2 part is in the nominal model)."""
    if mode == MODE_NONE:
        return 0.0
    r = fric[P.R]
    cz = fric[P.S0] - fric[P.S1] * bristle_rate_coefficient(r * xhat[1], fric)
    return fric[P.S1] * r * xhat[1] + cz * xhat[2]


@njit(cache=True, inline="always")
def _interpolated_row(ad, bd, i, row, s, t, th, om, z, u, correction):
    """Row ``row`` of A(ω̂) x̂ + B(ω̂) u + K ν, A and B interpolated between grid points i, i+1."""
    acc = (bd[i, row] * s + bd[i + 1, row] * t) * u + correction
    acc += (ad[i, row, 0] * s + ad[i + 1, row, 0] * t) * th
    acc += (ad[i, row, 1] * s + ad[i + 1, row, 1] * t) * om
    acc += (ad[i, row, 2] * s + ad[i + 1, row, 2] * t) * z
    return acc


@njit_no_refcount(cache=True)
def observer_update(xhat: np.ndarray, u: float, innovation: float, mode: int, gain_kind: int,
                    disc_kind: int, fric: np.ndarray, amd: np.ndarray, bmd: np.ndarray,
                    bmgd1: np.ndarray, bmgd2: np.ndarray, ts: float, poly: np.ndarray,
                    grid: np.ndarray, table: np.ndarray, ad_table: np.ndarray,
                    bd_table: np.ndarray) -> None:
    """x̂ ← A_Ld(ω̂) x̂ + B_Ld u + K_Ld(ω̂) (θ − θ̂), eq. (13), in place.

    Allocates nothing: compiled without numba's reference counting, as `law.law_step` is.
    """
    th, om, z = xhat[0], xhat[1], xhat[2]
    k0 = _gain(om, 0, gain_kind, poly, grid, table)
    k1 = _gain(om, 1, gain_kind, poly, grid, table)
    if mode == MODE_NONE:
        xhat[0] = amd[0, 0] * th + amd[0, 1] * om + bmd[0] * u + k0 * innovation
        xhat[1] = amd[1, 0] * th + amd[1, 1] * om + bmd[1] * u + k1 * innovation
        return
    k2 = _gain(om, 2, gain_kind, poly, grid, table)
    if disc_kind == DISC_EXACT:
        i, t = _grid_position(om, grid)
        s = 1.0 - t
        n0 = _interpolated_row(ad_table, bd_table, i, 0, s, t, th, om, z, u, k0 * innovation)
        n1 = _interpolated_row(ad_table, bd_table, i, 1, s, t, th, om, z, u, k1 * innovation)
        n2 = _interpolated_row(ad_table, bd_table, i, 2, s, t, th, om, z, u, k2 * innovation)
        xhat[0] = n0
        xhat[1] = n1
        xhat[2] = n2
        return
    s1 = fric[P.S1]
    bf, neg_af, cz = bristle_coefficients(om, fric, ts)
    xhat[0] = (amd[0, 0] * th + (amd[0, 1] - bmgd2[0] * s1) * om - bmgd1[0] * cz * z
               + bmd[0] * u + k0 * innovation)
    xhat[1] = (amd[1, 0] * th + (amd[1, 1] - bmgd2[1] * s1) * om - bmgd1[1] * cz * z
               + bmd[1] * u + k1 * innovation)
    xhat[2] = neg_af * om + bf * z + k2 * innovation
