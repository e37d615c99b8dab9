"""The catalogue's effects as candidate explanations of the torque residual.

Each candidate has a parameter vector θ and gives the residual the model would leave
with the effect added, r_θ (`new_residual`), plus the model with it (`apply`).  With
r = S[u] − S[need] (`residual`), the candidates that are linear in θ are exact:

- load_torque τ:         r_θ = r + τ/g                        (need gains −τ/g)
- torque_gain g' = 1/(1+θ): r_θ = r − θ·S[need]             (need/g' = need·(1+θ))
- inertia Δm:            r_θ = r − R²Δm·ω̇/g                  (Jt = J + R²(M+Δm))
- viscous Δσ2:           r_θ = r − R²Δσ2·S[ω]/g               (F gains Δσ2·v, eq. (2))
- cogging a_h, b_h:      r_θ = r + S[a_h sin hθ + b_h cos hθ]/g

The others change the LuGre state or the timing, so r_θ is recomputed with the model
changed (`residual.residual`), started from a linearisation: asymmetric_friction (the
negative-direction levels of eq. (5); in sliding F ≈ sign(v)·g(v) + σ2·v, so a level
change Δg shows as −R·Δg/g for v < 0), stribeck (fs, vs), position_friction (g scaled
by s(x), ΔF ≈ (s − 1)(F − σ2 v)), delay (u shifted, scanned), encoder_cyclic_error
(θ_m = θ + e(θ): the model then needs Jt·ë more).  Not candidates: compliance and
backlash (their residual around reversals is left to `unexplained`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from servohil.analysis.residual import (
    Residual,
    Signals,
    derivatives,
    friction_residual,
    lowpass,
    residual,
    shifted,
)
from servohil.plant import params as P
from servohil.plant.effects import (
    Cogging,
    Delay,
    EncoderCyclicError,
    Inertia,
    LoadTorque,
    PositionFriction,
    TorqueGain,
)
from servohil.plant.effects.delay import MAX_DELAY_S
from servohil.plant.machine import Axis

MAX_ORDERS = 3  # harmonics per cogging / encoder candidate
MAX_ORDER = 200  # highest order looked for [cycles per motor revolution]
POSITION_KNOTS = 5
DELAY_REVERSAL_GUARD_S = 0.05
MAX_ENCODER_ERROR = 2e-3  # rad (0.11°, 80 counts): beyond it the encoder is broken


@dataclass
class Context:
    """One axis under one model: the signals, the model, its residual, the fit samples."""

    name: str
    axis: Axis
    sig: Signals
    base: Residual
    idx: np.ndarray  # indices of the samples the fits use (masked, decimated)
    _orders: tuple | None = None

    @property
    def orders(self) -> tuple[np.ndarray, np.ndarray]:
        """The residual's spectrum against motor angle (`angle_orders`), computed once."""
        if self._orders is None:
            self._orders = angle_orders(self.sig.theta_f[self.idx], self.r[self.idx])
        return self._orders

    @property
    def r(self) -> np.ndarray:
        return self.base.r

    @property
    def gain(self) -> float:
        return self.base.gain

    @property
    def screw(self) -> float:
        return self.axis.screw_constant


def context(name: str, axis: Axis, sig: Signals, max_samples: int = 200_000) -> Context:
    base = residual(sig, axis)
    idx = np.flatnonzero(sig.mask)
    step = max(1, round(1.0 / (4.0 * sig.fc * sig.ts)), -(-idx.size // max_samples))
    return Context(name, axis, sig, base, idx[::step])


def angle_orders(theta: np.ndarray, r: np.ndarray, max_order: int = MAX_ORDER,
                 max_points: int = 10_000) -> tuple[np.ndarray, np.ndarray]:
    """(orders, amplitude) of r against motor angle: |LS projection on e^{ihθ}|, h = 1..max."""
    step = max(1, -(-theta.size // max_points))
    th, rr = theta[::step], r[::step] - r[::step].mean()
    span = float(np.ptp(th))
    h_min = max(1, math.ceil(2 * 2 * math.pi / span)) if span > 0 else max_order + 1
    orders = np.arange(h_min, max_order + 1)
    if orders.size == 0:
        return orders, np.zeros(0)
    amp = np.empty(orders.size)
    for i in range(0, orders.size, 50):
        h = orders[i:i + 50]
        e = np.exp(-1j * np.outer(th, h))
        amp[i:i + 50] = 2 * np.abs(rr @ e) / rr.size
    return orders, amp


def pick_orders(orders: np.ndarray, amp: np.ndarray, k: int = MAX_ORDERS) -> list[int]:
    """The strongest orders: the peak and those within a quarter of it, at most k."""
    if amp.size == 0:
        return []
    top = np.argsort(amp)[::-1][:k]
    return [int(orders[i]) for i in top if amp[i] >= 0.25 * amp[top[0]]]


class Candidate:
    """Base: a linear candidate sets `design`; a nonlinear one overrides `new_residual`."""

    effect: str
    scale: tuple[float, ...]  # typical size of each θ component (finite differences, starts)
    linear = True

    def __init__(self, ctx: Context) -> None:
        self.ctx = ctx
        self.X = self.design()

    def applicable(self) -> bool:
        return True

    @property
    def idx(self) -> np.ndarray:
        """The samples this candidate is fitted and scored on."""
        return self.ctx.idx

    def design(self) -> np.ndarray:
        """Full-length regressors X: r_θ = r − Xθ (exact if linear, a start if not)."""
        raise NotImplementedError

    def start(self) -> np.ndarray:
        i = self.ctx.idx
        return np.linalg.lstsq(self.X[i], self.ctx.r[i], rcond=None)[0]

    def new_residual(self, theta: np.ndarray) -> np.ndarray:
        return self.ctx.r - self.X @ theta

    def apply(self, axis: Axis, theta: np.ndarray) -> Axis:
        raise NotImplementedError

    def params(self, theta: np.ndarray) -> dict:
        """The effect's parameters as in the TOML, from θ."""
        raise NotImplementedError

    def main(self, params: dict) -> tuple[str, float]:
        """(name, value) of the parameter that says how big the effect is."""
        k = next(iter(params))
        v = params[k]
        return k, float(v[0] if isinstance(v, list) else v)

    def check(self, theta: np.ndarray) -> str | None:
        """Why θ is not physical (then the finding is dropped), or None."""
        return None


def _with_effect(axis: Axis, effect) -> Axis:
    return replace(axis, effects=(*axis.effects, effect))


class LoadTorqueC(Candidate):
    effect = "load_torque"
    scale = (1e-3,)

    def design(self):
        return np.full((self.ctx.sig.n, 1), -1.0 / self.ctx.gain)

    def apply(self, axis, theta):
        return _with_effect(axis, LoadTorque({"torque": float(theta[0])}))

    def params(self, theta):
        return {"torque": float(theta[0])}


class TorqueGainC(Candidate):
    effect = "torque_gain"
    scale = (0.01,)

    def design(self):
        return self.ctx.base.need[:, None]

    def apply(self, axis, theta):
        return _with_effect(axis, TorqueGain({"gain": 1.0 / (1.0 + float(theta[0]))}))

    def params(self, theta):
        return {"gain": 1.0 / (1.0 + float(theta[0]))}

    def check(self, theta):
        return None if theta[0] > -0.9 else "gain out of range"


class InertiaC(Candidate):
    effect = "inertia"
    scale = (0.5,)

    def design(self):
        c = self.ctx
        return (c.screw**2 * c.sig.alpha / c.gain)[:, None]

    def apply(self, axis, theta):
        return _with_effect(axis, Inertia({"added_mass": float(theta[0])}))

    def params(self, theta):
        return {"added_mass": float(theta[0])}

    def check(self, theta):
        a = self.ctx.axis
        if a.table_mass + a.terms().added_mass + theta[0] < 0:
            return "table mass would be negative"
        return None


class ViscousC(Candidate):
    effect = "viscous"
    scale = (100.0,)

    def design(self):
        c = self.ctx
        return (c.screw**2 * c.sig.omega / c.gain)[:, None]

    def apply(self, axis, theta):
        return replace(axis, friction=replace(axis.friction,
                                              sigma2=axis.friction.sigma2 + float(theta[0])))

    def params(self, theta):
        return {"sigma2": self.ctx.axis.friction.sigma2 + float(theta[0])}

    def check(self, theta):
        return None if self.ctx.axis.friction.sigma2 + theta[0] >= 0 else "sigma2 < 0"


class _Harmonics(Candidate):
    """Shared by cogging and the encoder error: a few orders, a sin and cos term each."""

    def __init__(self, ctx: Context) -> None:
        self.orders = pick_orders(*ctx.orders)
        super().__init__(ctx)

    @property
    def scale(self):
        return (1e-4,) * (2 * len(self.orders))

    def applicable(self):
        return bool(self.orders)

    def _amp_phase(self, theta):
        a, b = theta[0::2], theta[1::2]
        return np.hypot(a, b), np.arctan2(b, a)

    def params(self, theta):
        amp, ph = self._amp_phase(theta)
        return {"amplitude": [float(x) for x in amp], "harmonic": [float(h) for h in self.orders],
                "phase": [float(x) for x in ph]}

    def _effect_values(self, theta):
        return self.params(theta)


class CoggingC(_Harmonics):
    effect = "cogging"

    def design(self):
        c = self.ctx
        th = c.sig.theta_f
        cols = []
        for h in self.orders:
            cols += [np.sin(h * th), np.cos(h * th)]
        if not cols:
            return np.zeros((c.sig.n, 0))
        return -lowpass(np.column_stack(cols), c.sig.fc, c.sig.ts) / c.gain

    def apply(self, axis, theta):
        return _with_effect(axis, Cogging(self._effect_values(theta)))


class EncoderErrorC(_Harmonics):
    """θ_m = θ + a sin hθ + b cos hθ: the model, reading θ_m, needs Jt·ë too, r = −Jt ë/g."""

    effect = "encoder_cyclic_error"
    linear = False

    @property
    def scale(self):
        return (1e-5,) * (2 * len(self.orders))

    def design(self):
        c = self.ctx
        s = c.sig
        th = s.theta_f
        jt = c.axis.total_inertia
        cols = []
        for h in self.orders:
            for f in (np.sin, np.cos):
                e = f(h * th)
                cols.append(-jt * derivatives(e, s.ts)[1] / c.gain)
        if not cols:
            return np.zeros((s.n, 0))
        return np.column_stack(cols)

    def new_residual(self, theta):
        return residual(self.ctx.sig, self.apply(self.ctx.axis, theta)).r

    def apply(self, axis, theta):
        return _with_effect(axis, EncoderCyclicError(self._effect_values(theta)))

    def check(self, theta):
        amp = self._amp_phase(theta)[0]
        return None if (amp <= MAX_ENCODER_ERROR).all() else "reading error beyond any encoder"


class _FrictionC(Candidate):
    """Nonlinear in the LuGre state: recompute the friction with the changed model."""

    linear = False

    def new_residual(self, theta):
        c = self.ctx
        if (c.axis.kernel_params()[1][:, 0] == P.TAB_ENCODER).any():
            return residual(c.sig, self.apply(c.axis, theta)).r
        return friction_residual(c.sig, c.base, self.apply(c.axis, theta))

    def _sliding(self):
        """sign(v) and the Stribeck weight e = exp(−|v|/vs) along the motion."""
        v = self.ctx.screw * self.ctx.sig.omega
        return np.sign(v), np.exp(-np.abs(v) / self.ctx.axis.friction.vs)

    def _neg(self):
        f = self.ctx.axis.friction
        return (f.fc_pos if f.fc_neg is None else f.fc_neg,
                f.fs_pos if f.fs_neg is None else f.fs_neg)


class AsymmetricC(_FrictionC):
    """The negative-direction levels of eq. (5); ``shift`` moves both by one Δ (low speed)."""

    effect = "asymmetric_friction"

    def __init__(self, ctx: Context, shift: bool) -> None:
        self.shift = shift
        super().__init__(ctx)

    @property
    def scale(self):
        return (1.0,) if self.shift else (1.0, 1.0)

    def applicable(self):
        return bool((self.ctx.sig.omega[self.ctx.idx] < 0).mean() > 0.05)

    def design(self):
        c = self.ctx
        sgn, e = self._sliding()
        neg = (sgn < 0).astype(float) * -c.screw / c.gain
        cols = [neg] if self.shift else [neg * (1 - e), neg * e]
        return lowpass(np.column_stack(cols), c.sig.fc, c.sig.ts)

    def levels(self, theta):
        fc, fs = self._neg()
        dc, ds = (theta[0], theta[0]) if self.shift else (theta[0], theta[1])
        return float(fc + dc), float(fs + ds)

    def apply(self, axis, theta):
        fc, fs = self.levels(theta)
        return replace(axis, friction=replace(axis.friction, fc_neg=fc, fs_neg=fs))

    def params(self, theta):
        fc, fs = self.levels(theta)
        return {"fc_neg": fc, "fs_neg": fs}

    def main(self, params):
        return "fs_neg", params["fs_neg"]

    def check(self, theta):
        fc, fs = self.levels(theta)
        return None if 0 < fc <= fs else f"fc_neg {fc:.3g}, fs_neg {fs:.3g} not 0 < fc <= fs"


class StribeckC(_FrictionC):
    """θ = (ln(vs/vs_model), Δfs+[, Δfs− when the model is asymmetric])."""

    effect = "stribeck"

    @property
    def scale(self):
        return (0.1, 1.0, 1.0) if self.ctx.axis.friction.asymmetric else (0.1, 1.0)

    def design(self):
        c = self.ctx
        sgn, e = self._sliding()
        w = c.screw * sgn * e / c.gain
        cols = [np.zeros_like(w)]
        cols += [w * (sgn > 0), w * (sgn < 0)] if c.axis.friction.asymmetric else [w]
        return lowpass(np.column_stack(cols), c.sig.fc, c.sig.ts)

    def start(self):
        i = self.ctx.idx
        ds = np.linalg.lstsq(self.X[i, 1:], self.ctx.r[i], rcond=None)[0]
        return np.concatenate([[0.0], ds])

    def apply(self, axis, theta):
        f = axis.friction
        vs = f.vs * math.exp(float(theta[0]))
        kw = {"fs_pos": f.fs_pos + float(theta[1]), "vs": vs}
        if f.asymmetric:
            kw["fs_neg"] = f.fs_neg + float(theta[2])
        return replace(axis, friction=replace(f, **kw))

    def params(self, theta):
        f = self.apply(self.ctx.axis, theta).friction
        out = {"fs_pos": f.fs_pos, "vs": f.vs}
        if f.asymmetric:
            out["fs_neg"] = f.fs_neg
        return out

    def check(self, theta):
        if not abs(theta[0]) < 5:
            return "Stribeck velocity out of range"
        f = self.apply(self.ctx.axis, theta).friction
        ok = f.fs_pos >= f.fc_pos and (not f.asymmetric or f.fs_neg >= f.fc_neg)
        return None if ok else "static level below Coulomb level"


class PositionFrictionC(_FrictionC):
    """s(x) at POSITION_KNOTS points over the travel seen, θ = s − 1."""

    effect = "position_friction"
    scale = (0.05,) * POSITION_KNOTS

    def __init__(self, ctx: Context) -> None:
        x = ctx.screw * ctx.sig.theta_f[ctx.idx]
        self.knots = np.linspace(x.min(), x.max(), POSITION_KNOTS)
        super().__init__(ctx)

    def applicable(self):
        has = any(e.type == self.effect for e in self.ctx.axis.effects)
        return not has and float(np.ptp(self.knots)) > 1e-4

    def design(self):
        c = self.ctx
        x = c.screw * c.sig.theta_f
        g = c.base.friction - c.axis.friction.sigma2 * c.screw * c.sig.omega
        eye = np.eye(POSITION_KNOTS)
        hats = np.column_stack([np.interp(x, self.knots, eye[j]) for j in range(POSITION_KNOTS)])
        return lowpass(hats * (c.screw * g / c.gain)[:, None], c.sig.fc, c.sig.ts)

    def apply(self, axis, theta):
        return _with_effect(axis, PositionFriction(self.params(theta)))

    def params(self, theta):
        return {"position": [float(x) for x in self.knots],
                "scale": [float(1.0 + t) for t in theta]}

    def main(self, params):
        s = np.array(params["scale"])
        i = int(np.argmax(np.abs(s - 1)))
        return f"scale[{i}]", float(s[i])

    def check(self, theta):
        return None if (1 + np.asarray(theta) > 0.05).all() else "scale <= 0"


class DelayC(Candidate):
    """Extra transport delay d of the torque: r_d = S[u](t − d_model − d) − S[need]."""

    effect = "delay"
    scale = (1e-3,)
    linear = False

    def design(self):
        return np.zeros((self.ctx.sig.n, 1))

    @property
    def idx(self):
        """Away from reversals: there the smoothing's friction error mimics a delay."""
        c = self.ctx
        rev = c.sig.reversals
        if rev.size == 0:
            return c.idx
        j = np.clip(np.searchsorted(rev, c.idx), 1, rev.size) - 1
        d = np.minimum(np.abs(c.idx - rev[j]), np.abs(c.idx - rev[np.minimum(j + 1, rev.size - 1)]))
        far = c.idx[d * c.sig.ts > DELAY_REVERSAL_GUARD_S]
        return far if far.size > 0.2 * c.idx.size else c.idx

    def _u(self):
        return self.ctx.sig.u_f, self.ctx.axis.terms().delay / self.ctx.sig.ts

    def new_residual(self, theta):
        c = self.ctx
        u, d0 = self._u()
        return shifted(u, d0 + theta[0] / c.sig.ts) - (u if d0 == 0 else shifted(u, d0)) + c.r

    def start(self):
        c = self.ctx
        i = self.idx
        u, d0 = self._u()
        base = c.r[i] - shifted(u, d0)[i]
        grid = np.arange(0.5, MAX_DELAY_S * 1e3 + 1e-9, 0.5) * 1e-3  # Gauss-Newton refines
        sse = [np.sum((base + np.interp(i - d0 - d / c.sig.ts, np.arange(u.size), u)) ** 2)
               for d in grid]
        return np.array([grid[int(np.argmin(sse))]])

    def apply(self, axis, theta):
        return _with_effect(axis, Delay({"delay": float(theta[0])}))

    def params(self, theta):
        return {"delay": float(theta[0])}

    def check(self, theta):
        d = self.ctx.axis.terms().delay + theta[0]
        return None if theta[0] > 0 and d <= MAX_DELAY_S else "delay out of range"


NOT_CANDIDATES = {
    "compliance": "two-mass resonance: its residual is reported under unexplained",
    "backlash": "dead band at reversals: its residual is reported under unexplained",
}


def candidates(ctx: Context) -> list[Candidate]:
    """Every catalogue candidate that the data of this axis can speak to."""
    out: list[Candidate] = [LoadTorqueC(ctx), TorqueGainC(ctx), InertiaC(ctx), ViscousC(ctx),
                            CoggingC(ctx), EncoderErrorC(ctx), AsymmetricC(ctx, shift=True),
                            AsymmetricC(ctx, shift=False), StribeckC(ctx),
                            PositionFrictionC(ctx), DelayC(ctx)]
    return [c for c in out if c.applicable()]


def model_torque_scale(ctx: Context) -> float:
    """RMS of the torque the model needs on the fit samples [N m] (a size to compare to)."""
    return float(np.sqrt(np.mean(ctx.base.need[ctx.idx] ** 2)))


__all__ = ["Candidate", "Context", "P", "candidates", "context"]
