"""The discrete algebraic Riccati equation for a stack of systems at once, by doubling.

    X = AᵀXA − AᵀXB (R + BᵀXB)⁻¹ BᵀXA + Q

is solved by the structure-preserving doubling algorithm (Chu, Fan, Lin, Wang 2004):
with A₀ = A, G₀ = B R⁻¹ Bᵀ, H₀ = Q and W = I + G_k H_k,

    A_{k+1} = A_k W⁻¹ A_k,   G_{k+1} = G_k + A_k W⁻¹ G_k A_kᵀ,   H_{k+1} = H_k + A_kᵀ H_k W⁻¹ A_k,

H_k converges quadratically to the stabilising X (A_k to zero as the closed loop's
powers 2^k).  Every step is a batched 3×3 (or n×n) product and solve in numpy, so the
observer's 801-point gain table costs a few dozen batched operations instead of one
QZ-based `scipy.linalg.solve_discrete_are` per point; on the observer's weights
(Q = I, R = 1e9) its residual is smaller than scipy's.
"""

from __future__ import annotations

import numpy as np

MAX_ITERATIONS = 64
TOLERANCE = 1e-15  # relative change of X between steps, in every entry's scale


class RiccatiError(ArithmeticError):
    """The doubling did not converge (no stabilising solution, or one out of reach)."""


def solve_dare(a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray) -> np.ndarray:
    """X for each A of a stack ``a`` of shape (..., n, n); b (n, m) or (..., n, m); q, r fixed."""
    a = np.asarray(a, dtype=float)
    b = np.broadcast_to(np.asarray(b, dtype=float), (*a.shape[:-1], np.shape(b)[-1]))
    g = b @ np.linalg.solve(np.asarray(r, dtype=float), np.swapaxes(b, -1, -2))
    h = np.broadcast_to(np.asarray(q, dtype=float), a.shape).copy()
    n = a.shape[-1]
    eye = np.eye(n)
    for _ in range(MAX_ITERATIONS):
        w_ag = np.linalg.solve(eye + g @ h, np.concatenate([a, g], axis=-1))
        w_a, w_g = w_ag[..., :n], w_ag[..., n:]
        a_t = np.swapaxes(a, -1, -2)
        h_next = h + a_t @ h @ w_a
        g = g + a @ w_g @ a_t
        a = a @ w_a
        scale = np.max(np.abs(h_next), axis=(-2, -1), keepdims=True)
        done = np.all(np.abs(h_next - h) <= TOLERANCE * scale)
        h = h_next
        if done:
            return 0.5 * (h + np.swapaxes(h, -1, -2))
    raise RiccatiError(f"Riccati doubling did not converge in {MAX_ITERATIONS} steps")


def predictor_gains(a: np.ndarray, q: np.ndarray, r: float) -> np.ndarray:
    """Steady Kalman predictor gains K = A P Cᵀ (r + C P Cᵀ)⁻¹, C = e₁ᵀ (position measured).

    P solves the filter Riccati equation, the dual of `solve_dare` (Aᵀ, Cᵀ); ``a`` is a
    stack (..., n, n); returns (..., n).
    """
    a = np.asarray(a, dtype=float)
    c_t = np.zeros((a.shape[-1], 1))
    c_t[0, 0] = 1.0
    p = solve_dare(np.swapaxes(a, -1, -2), c_t, q, np.array([[r]]))
    return (a @ p[..., :, 0:1])[..., 0] / (r + p[..., 0, 0])[..., None]
