"""The nominal linear axis model, its exact discretisation and the discrete LQ feedback.

Seed eq. (1) with the misprint mended: the damping entry of A_m is
the viscous term −R²σ2/Jt, and Jt = J + R²M.  Eq. (6): zero-order-hold discretisation
at Ts.  Eq. (7)-(8): discrete LQ, u = F x with
F = −(R_cd + BᵀPB)⁻¹ BᵀPA, P from the discrete algebraic Riccati equation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from servohil.plant.machine import Axis

Q_CD = np.diag([10.0, 1.0])  # seed section 5
R_CD = np.array([[1.0]])


def zoh(a: np.ndarray, b: np.ndarray, ts: float) -> tuple[np.ndarray, np.ndarray]:
    """(e^{A Ts}, ∫₀^Ts e^{Aτ} dτ B) from one matrix exponential of the augmented system.

    ``a`` (..., n, n) and ``b`` (..., n, m) may be stacks; each system's result is the
    same, bit for bit, as discretising it alone.
    """
    from scipy.linalg import expm  # imported here: a cached design needs no scipy.linalg

    n, m = a.shape[-1], b.shape[-1]
    aug = np.zeros((*np.broadcast_shapes(a.shape[:-2], b.shape[:-2]), n + m, n + m))
    aug[..., :n, :n] = a
    aug[..., :n, n:] = b
    e = expm(aug * ts)
    return e[..., :n, :n], e[..., :n, n:]


@dataclass(frozen=True)
class NominalModel:
    """x = [θ, ω]; ẋ = A_m x + B_m T (seed eq. (1), σ2 damping)."""

    r: float  # screw constant [m/rad]
    jt: float  # total inertia [N m s²]
    sigma2: float

    @classmethod
    def of(cls, axis: Axis) -> NominalModel:
        return cls(axis.screw_constant, axis.total_inertia, axis.friction.sigma2)

    @property
    def a(self) -> np.ndarray:
        return np.array([[0.0, 1.0], [0.0, -self.r**2 * self.sigma2 / self.jt]])

    @property
    def b(self) -> np.ndarray:
        return np.array([[0.0], [1.0 / self.jt]])

    def discrete(self, ts: float) -> tuple[np.ndarray, np.ndarray]:
        """(A_md, B_md) of eq. (6)."""
        return zoh(self.a, self.b, ts)


def lq_gain(amd: np.ndarray, bmd: np.ndarray, q: np.ndarray = Q_CD,
            r: np.ndarray = R_CD) -> np.ndarray:
    """State feedback F (1×2) of eq. (7)-(8): u = F x minimises Σ xᵀQx + uᵀRu."""
    from scipy.linalg import solve_discrete_are

    p = solve_discrete_are(amd, bmd, q, r)
    return -np.linalg.solve(r + bmd.T @ p @ bmd, bmd.T @ p @ amd)
