"""LuGre friction of the ball-screw nut, seed eq. (2)-(5), as numba kernels.

Units: table velocity v [m/s], bristle deflection z [m], force [N].
Parameter vector layout is `servohil.plant.params` (indices ``S0 .. VS``).

The seed leaves the Stribeck velocity out (its printed value is a copy of sigma2);
``vs`` is a parameter with the documented default 1e-3 m/s.
"""

from __future__ import annotations

import math

import numpy as np

from servohil.numba_start import njit
from servohil.plant.params import FCN, FCP, FSN, FSP, S0, S1, S2, VS


@njit(cache=True, inline="always")
def stribeck_g(v: float, p: np.ndarray) -> float:
    """g(v) of eq. (5); with fc_neg = fc_pos and fs_neg = fs_pos it is eq. (4).

    At v = 0 eq. (5) gives (Fs+ + Fs-)/2.
    """
    if v > 0.0:
        return float(p[FCP] + (p[FSP] - p[FCP]) * math.exp(-v / p[VS]))
    if v < 0.0:
        return float(p[FCN] + (p[FSN] - p[FCN]) * math.exp(v / p[VS]))
    return float(0.5 * (p[FSP] + p[FSN]))


@njit(cache=True, inline="always")
def bristle_rate_coefficient(v: float, p: np.ndarray) -> float:
    """sigma0 |v| / g(v): the decay rate [1/s] of z in eq. (3) at velocity v."""
    if v == 0.0 or p[S0] == 0.0:
        return 0.0
    return float(p[S0] * abs(v) / stribeck_g(v, p))


@njit(cache=True, inline="always")
def relax(z: float, v: float, a: float, h: float) -> float:
    """Exact solution of eq. (3) over h with v held, given the decay rate a = σ0|v|/g(v).

    For frozen v eq. (3) is linear in z: z relaxes exponentially to the sliding
    deflection v/a = sign(v) g/σ0.  Exact for any a·h, so the stiff bristle state
    never limits the step.
    """
    if a * h < 1e-9:
        return z + v * h * (1.0 - 0.5 * a * h)
    e = math.expm1(-a * h)
    return z + e * z - v * e / a


@njit(cache=True, inline="always")
def bristle_advance(z: float, v: float, h: float, p: np.ndarray) -> float:
    """Eq. (3), dz/dt = v − σ0|v| z / g(v), advanced exactly over h with v held."""
    return relax(z, v, bristle_rate_coefficient(v, p), h)


@njit(cache=True, inline="always")
def lugre_force(z: float, v: float, p: np.ndarray) -> float:
    """F = sigma0 z + sigma1 dz/dt + sigma2 v, eq. (2) with dz/dt from eq. (3)."""
    dz = v - bristle_rate_coefficient(v, p) * z
    return float(p[S0] * z + p[S1] * dz + p[S2] * v)
