"""The catalogue's effects as candidate explanations of the torque residual.

Each candidate has a parameter vector θ (zero: the model as it is), the residual the
model would leave with the effect added, r_θ (`new_residual`), its Jacobian
X = −∂r_θ/∂θ (`jacobian`), and the model with it (`apply`).  With
r = S[u] − S[need] (`residual`), the candidates that are linear in θ are exact:

- load_torque τ:         r_θ = r + τ/g                        (need gains −τ/g)
- torque_gain g' = 1/(1+θ): r_θ = r − θ·S[need]             (need/g' = need·(1+θ))
- inertia Δm:            r_θ = r − R²Δm·ω̇/g                  (Jt = J + R²(M+Δm))
- viscous Δσ2:           r_θ = r − S[R²Δσ2·v̄]/g               (F gains Δσ2·v, eq. (2))
- cogging a_h, b_h:      r_θ = r + S[a_h sin hθ + b_h cos hθ]/g
- encoder_cyclic_error:  θ_m = θ + e(θ), the model then needs Jt·ë more (first order)

The others change the LuGre state or the timing, so r_θ is recomputed with the model
changed; their Jacobian comes from the tangent-linear pass of `residual.friction_along`
along the same reconstructed motion: asymmetric_friction (the negative-direction levels
of eq. (5), or one shift of both), stribeck (the static level(s) and the Stribeck
velocity, in log), position_friction (a friction scale s(x) at knots over the travel
seen), delay (the applied torque delayed).  Not candidates: compliance and backlash (their residual
around reversals is left to `unexplained`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from servohil.analysis import residual as res_mod
from servohil.analysis.motion import SUBSTEPS, Motion
from servohil.analysis.residual import (
    Residual,
    Signals,
    delayed_torque,
    derivatives,
    friction_torque,
    lowpass,
    residual,
)
from servohil.plant.effects import (
    Cogging,
    Delay,
    Effect,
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
MIN_FIT_SAMPLES = 200  # fit samples an axis needs to be analysed


@dataclass
class Context:
    """One axis under one model: the signals, the motion, the residual, the fit samples."""

    name: str
    axis: Axis
    sig: Signals
    base: Residual
    idx: np.ndarray  # indices of the samples the fits use (masked, decimated)
    _orders: tuple | None = None
    _sens: tuple | None = None
    cache: dict = field(default_factory=dict)  # figures computed once under this model

    @property
    def orders(self) -> tuple[np.ndarray, np.ndarray]:
        """The residual's spectrum against motor angle (`angle_orders`), computed once."""
        if self._orders is None:
            self._orders = angle_orders(self.sig.theta_f[self.idx], self.r[self.idx])
        return self._orders

    @property
    def knots(self) -> np.ndarray:
        """Table positions of the friction scale: the model's own, else spread over the
        travel seen."""
        xs = res_mod.scale_points(self.axis.kernel_params()[1])[0]
        if xs.size:
            return xs
        x = self.screw * self.sig.theta_f[self.idx]
        return np.linspace(x.min(), x.max(), POSITION_KNOTS)

    def friction_jacobian(self) -> np.ndarray:
        """−∂r/∂q for the friction sensitivities q of `residual.friction_along` at the
        model (full length, filtered), computed once."""
        if self._sens is None:
            p, tab = self.axis.kernel_params()
            _f, _z, df = res_mod.friction_along(self.motion, p, tab, self.knots, True)
            self._sens = (friction_torque(self.sig, df, p),)
        return self._sens[0]

    @property
    def motion(self) -> Motion:
        return self.base.motion

    @property
    def usable(self) -> bool:
        """Enough samples with a known bristle state to fit anything (an axis that never
        moves keeps its unknown start: nothing can be said about it)."""
        return self.idx.size >= MIN_FIT_SAMPLES

    @property
    def unusable_because(self) -> tuple[str, str]:
        """Why an axis that is not `usable` is not (a sentence about axis ``name``), and
        what would reveal it: too few of its cycles fit for analysis at all (missing, of
        irregular length, near a cut, or near one of those), or too few of them with a
        known bristle state (it did not move enough)."""
        sig = self.sig
        if fit_samples(sig, sig.mask).size >= MIN_FIT_SAMPLES:
            return (f"axis {self.name} did not move enough on this run for its bristle state "
                    "to be known (while an axis sticks, a constant torque and a bristle "
                    "deflection are the same thing)", "a move of the axis in both directions")
        missing = int(np.count_nonzero(~np.isfinite(sig.measured)))
        irregular = int(np.count_nonzero(res_mod.irregular(sig.dt, sig.ts)))
        return (f"axis {self.name}: only {int(np.count_nonzero(sig.mask))} of its {sig.n} "
                f"cycles can be analysed on this run ({missing} missing, {irregular} of "
                "irregular length; the filter's reach around each of them is left out too)",
                "a log with fewer missing and irregular cycles")

    @property
    def r(self) -> np.ndarray:
        return self.base.r

    @property
    def gain(self) -> float:
        return self.base.gain

    @property
    def screw(self) -> float:
        return self.axis.screw_constant


def fit_samples(sig: Signals, mask: np.ndarray, max_samples: int = 200_000) -> np.ndarray:
    """The masked samples, decimated to about four per period of the filter's cut-off."""
    idx = np.flatnonzero(mask)
    step = max(1, round(1.0 / (4.0 * sig.fc * sig.ts)), -(-idx.size // max_samples))
    return idx[::step]


def context(name: str, axis: Axis, sig: Signals, motion: Motion,
            max_samples: int = 200_000) -> Context:
    base = residual(sig, axis, motion)
    return Context(name, axis, sig, base, fit_samples(sig, sig.mask & base.determined,
                                                      max_samples))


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


def pick_orders(orders: np.ndarray, amp: np.ndarray, k: int = MAX_ORDERS,
                taken: tuple[float, ...] = ()) -> list[int]:
    """The strongest orders: the peak and those within a quarter of it, at most k, each
    resolvable from the others and from those ``taken`` already: over the angle span
    seen, orders closer than the lowest order searched (two beats over the span) are
    one peak spread by the span's window."""
    if amp.size == 0:
        return []
    res = int(orders[0])
    out: list[int] = []
    peak = None
    for i in np.argsort(amp)[::-1]:
        h = int(orders[i])
        if any(abs(h - t) < res for t in (*taken, *out)):
            continue
        if peak is None:
            peak = amp[i]
        if amp[i] < 0.25 * peak or len(out) == k:
            break
        out.append(h)
    return out


class Candidate:
    """Base: a linear candidate sets `design`; a nonlinear one overrides `new_residual`
    and, where it can do better than finite differences, `jacobian`."""

    effect: str
    scale: tuple[float, ...]  # typical size of each θ component (finite differences)
    linear = True
    searched = 1  # alternatives the candidate's form was chosen from (for the test's size)
    resolution: tuple[float, ...] | None = None  # per θ: the step the method resolves
    derived: frozenset[str] = frozenset()  # parameters moved with θ, not determined by it
    chord = False  # Gauss-Newton keeps the first Jacobian (each one costs passes of its own)

    def __init__(self, ctx: Context) -> None:
        self.ctx = ctx
        self.X = self.design()

    def applicable(self) -> bool:
        return True

    def rebind(self, ctx: Context) -> Candidate:
        """The same candidate (same form, orders, knots) on another context."""
        return type(self)(ctx)

    def rebind_claimed(self, ctx: Context) -> Candidate:
        """The candidate that refines, on ``ctx``, what the model there has of this effect."""
        return self.rebind(ctx)

    @property
    def idx(self) -> np.ndarray:
        """The samples this candidate is fitted and scored on."""
        return self.ctx.idx

    @property
    def size(self) -> int:
        return self.X.shape[1]

    def design(self) -> np.ndarray:
        """Full-length regressors X: r_θ = r − Xθ (exact if linear, at θ = 0 if not)."""
        raise NotImplementedError

    def new_residual(self, theta: np.ndarray) -> np.ndarray:
        return self.ctx.r - self.X @ theta

    def jacobian(self, theta: np.ndarray) -> np.ndarray:
        """X at θ (full length); the chord X of θ = 0 unless overridden."""
        return self.X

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
        """Why θ is not physical (then the fit is not used), or None."""
        return None


def _with_effect(axis: Axis, effect: Effect) -> Axis:
    return replace(axis, effects=(*axis.effects, effect))


def _replace_effect(axis: Axis, kind: str, make: Callable[[Effect | None], Effect]) -> Axis:
    """The axis with its effect of type ``kind`` replaced by make(old) (old None: added)."""
    old = next((e for e in axis.effects if e.type == kind), None)
    new = make(old)
    if old is None:
        return _with_effect(axis, new)
    return replace(axis, effects=tuple(new if e is old else e for e in axis.effects))


class LoadTorqueC(Candidate):
    effect = "load_torque"
    scale = (1e-3,)

    def design(self):
        return np.full((self.ctx.sig.n, 1), -1.0 / self.ctx.gain)

    def _total(self, theta):
        return self.ctx.axis.terms().load_torque + float(theta[0])

    def apply(self, axis, theta):
        t = float(theta[0])
        return _replace_effect(axis, self.effect, lambda old: LoadTorque(
            {"torque": t + (old.values["torque"] if old else 0.0)}))

    def params(self, theta):
        return {"torque": self._total(theta)}


class TorqueGainC(Candidate):
    effect = "torque_gain"
    scale = (0.01,)

    def design(self):
        return self.ctx.base.need[:, None]

    def apply(self, axis, theta):
        f = 1.0 / (1.0 + float(theta[0]))
        return _replace_effect(axis, self.effect, lambda old: TorqueGain(
            {"gain": f * (old.values["gain"] if old else 1.0)}))

    def params(self, theta):
        return {"gain": self.ctx.axis.terms().torque_gain / (1.0 + float(theta[0]))}

    def check(self, theta):
        return None if theta[0] > -0.9 else "gain out of range"


class InertiaC(Candidate):
    effect = "inertia"
    scale = (0.5,)

    def design(self):
        c = self.ctx
        return (c.screw**2 * c.sig.alpha / c.gain)[:, None]

    def apply(self, axis, theta):
        m = float(theta[0])
        return _replace_effect(axis, self.effect, lambda old: Inertia(
            {"added_mass": m + (old.values["added_mass"] if old else 0.0)}))

    def params(self, theta):
        return {"added_mass": self.ctx.axis.terms().added_mass + float(theta[0])}

    def check(self, theta):
        a = self.ctx.axis
        if a.table_mass + a.terms().added_mass + theta[0] < 0:
            return "table mass would be negative"
        return None


class ViscousC(Candidate):
    effect = "viscous"
    scale = (100.0,)

    def design(self):
        return self.ctx.friction_jacobian()[:, [res_mod.SENS_SIGMA2]]

    def apply(self, axis, theta):
        return replace(axis, friction=replace(axis.friction,
                                              sigma2=axis.friction.sigma2 + float(theta[0])))

    def params(self, theta):
        return {"sigma2": self.ctx.axis.friction.sigma2 + float(theta[0])}

    def check(self, theta):
        return None if self.ctx.axis.friction.sigma2 + theta[0] >= 0 else "sigma2 < 0"


class _Harmonics(Candidate):
    """Shared by cogging and the encoder error: a few orders, a sin and cos term each."""

    def __init__(self, ctx: Context, orders: list[int] | None = None) -> None:
        if orders is None:
            mine = self._modelled(ctx.axis)
            self.orders = pick_orders(*ctx.orders)
            if mine and self.orders and min(abs(self.orders[0] - h) for h in mine) < \
                    int(ctx.orders[0][0]):
                self.orders = [int(h) for h in mine]  # the peak is a modelled one: refine
            else:
                self.orders = pick_orders(*ctx.orders, taken=tuple(mine))
            self.searched = max(int(ctx.orders[0].size), 1)
        else:
            self.orders = list(orders)
        super().__init__(ctx)

    def _modelled(self, axis: Axis) -> list[float]:
        old = next((e for e in axis.effects if e.type == self.effect), None)
        return list(old.values["harmonic"]) if old is not None else []

    def rebind(self, ctx):
        return type(self)(ctx, self.orders)

    def rebind_claimed(self, ctx):
        """The candidate of every harmonic the model on ``ctx`` has of this kind."""
        return type(self)(ctx, [int(h) for h in self._modelled(ctx.axis)] or self.orders)

    @property
    def scale(self):
        return (1e-4,) * (2 * len(self.orders))

    def applicable(self):
        return bool(self.orders)

    def _amp_phase(self, theta):
        a, b = theta[0::2], theta[1::2]
        return np.hypot(a, b), np.arctan2(b, a)

    def main(self, params):
        """The largest harmonic's amplitude."""
        amp = params["amplitude"]
        i = int(np.argmax(amp))
        return f"amplitude[{i}]", float(amp[i])

    def _own(self, theta):
        amp, ph = self._amp_phase(theta)
        return {"amplitude": [float(x) for x in amp], "harmonic": [float(h) for h in self.orders],
                "phase": [float(x) for x in ph]}

    def params(self, theta):
        """The axis' harmonics of this kind with the fit's added."""
        old = next((e for e in self.ctx.axis.effects if e.type == self.effect), None)
        return self._merged(old, theta, dict)

    def _merged(self, old, theta, cls):
        """The old harmonics with this fit added (same order: the phasors summed)."""
        mine = self._own(theta)
        rows: dict[float, complex] = {}
        if old is not None:
            v = old.values
            for a, h, ph in zip(v["amplitude"], v["harmonic"], v["phase"], strict=True):
                rows[h] = rows.get(h, 0j) + a * complex(math.cos(ph), math.sin(ph))
        for a, h, ph in zip(mine["amplitude"], mine["harmonic"], mine["phase"], strict=True):
            rows[h] = rows.get(h, 0j) + a * complex(math.cos(ph), math.sin(ph))
        hs = sorted(rows)
        return cls({"amplitude": [abs(rows[h]) for h in hs], "harmonic": [float(h) for h in hs],
                    "phase": [math.atan2(rows[h].imag, rows[h].real) for h in hs]})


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
        return _replace_effect(axis, self.effect, lambda old: self._merged(old, theta, Cogging))


class EncoderErrorC(_Harmonics):
    """θ_m = θ + a sin hθ + b cos hθ: the model, reading θ_m, needs Jt·ë too, r = −Jt ë/g."""

    effect = "encoder_cyclic_error"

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
                cols.append(-jt * derivatives(f(h * th), s.ts)[1] / c.gain)
        if not cols:
            return np.zeros((s.n, 0))
        return np.column_stack(cols)

    def apply(self, axis, theta):
        return _replace_effect(axis, self.effect,
                               lambda old: self._merged(old, theta, EncoderCyclicError))

    def check(self, theta):
        amp = self._amp_phase(theta)[0]
        return None if (amp <= MAX_ENCODER_ERROR).all() else "reading error beyond any encoder"


class _FrictionC(Candidate):
    """Nonlinear in the LuGre state: the friction recomputed along the same motion, its
    Jacobian from the same pass (the tangent-linear recursion)."""

    linear = False
    exact_jacobian = True
    columns: tuple[tuple[int, ...], ...]  # friction sensitivities summed into each θ_i
    _memo: tuple | None = None

    def design(self):
        j = self.ctx.friction_jacobian()
        return np.column_stack([j[:, list(c)].sum(axis=1) for c in self.columns])

    def _eval(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """(r_θ, X_θ) full length, from one pass (the last θ asked is remembered)."""
        key = np.asarray(theta, dtype=np.float64).tobytes()
        if self._memo is not None and self._memo[0] == key:
            return self._memo[1], self._memo[2]
        c = self.ctx
        p, tab = self.apply(c.axis, theta).kernel_params()
        f, _z, df = res_mod.friction_along(c.motion, p, tab, c.knots, self.exact_jacobian)
        r = c.r + c.base.friction_f - friction_torque(c.sig, f, p)
        x = None
        if self.exact_jacobian:
            j = friction_torque(c.sig, df, p)
            x = np.column_stack([j[:, list(cols)].sum(axis=1) for cols in self.columns])
        self._memo = (key, r, x)
        return r, x

    def new_residual(self, theta):
        return self.ctx.r if not np.any(theta) else self._eval(theta)[0]

    def jacobian(self, theta):
        if not np.any(theta) or not self.exact_jacobian:
            return self.X
        return self._eval(theta)[1]

    def _neg(self):
        f = self.ctx.axis.friction
        return (f.fc_pos if f.fc_neg is None else f.fc_neg,
                f.fs_pos if f.fs_neg is None else f.fs_neg)


class AsymmetricC(_FrictionC):
    """The negative-direction levels of eq. (5); ``shift`` moves both by one Δ."""

    effect = "asymmetric_friction"

    def __init__(self, ctx: Context, shift: bool) -> None:
        self.shift = shift
        self.derived = frozenset({"fc_neg"}) if shift else frozenset()
        s = res_mod
        self.columns = (((s.SENS_FC_NEG, s.SENS_FS_NEG),) if shift else
                        ((s.SENS_FC_NEG,), (s.SENS_FS_NEG,)))
        super().__init__(ctx)

    @property
    def scale(self):
        return (1.0,) if self.shift else (1.0, 1.0)

    def applicable(self):
        return bool((self.ctx.sig.omega[self.ctx.idx] < 0).mean() > 0.05)

    def rebind(self, ctx):
        return AsymmetricC(ctx, self.shift)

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
    """θ = (ln(vs/vs_model), Δfs+): the static peak of the positive direction and the
    Stribeck velocity (a symmetric model's static level is one for both directions; an
    asymmetric model's negative one is asymmetric_friction's)."""

    effect = "stribeck"
    scale = (0.1, 1.0)

    def __init__(self, ctx: Context) -> None:
        s = res_mod
        both = () if ctx.axis.friction.asymmetric else (s.SENS_FS_NEG,)
        self.columns = ((s.SENS_LOG_VS,), (s.SENS_FS_POS, *both))
        super().__init__(ctx)

    def apply(self, axis, theta):
        f = axis.friction
        return replace(axis, friction=replace(f, fs_pos=f.fs_pos + float(theta[1]),
                                              vs=f.vs * math.exp(float(theta[0]))))

    def params(self, theta):
        f = self.apply(self.ctx.axis, theta).friction
        return {"fs_pos": f.fs_pos, "vs": f.vs}

    def main(self, params):
        return "fs_pos", params["fs_pos"]

    def check(self, theta):
        if not abs(theta[0]) < 5:
            return "Stribeck velocity out of range"
        f = self.apply(self.ctx.axis, theta).friction
        ok = f.fs_pos >= f.fc_pos and (not f.asymmetric or f.fs_neg >= f.fc_neg)
        return None if ok else "static level below Coulomb level"


class PositionFrictionC(_FrictionC):
    """A friction scale at knots over the travel seen, θ = s − 1 there (multiplying the
    model's own scale, if it has one)."""

    effect = "position_friction"

    def __init__(self, ctx: Context) -> None:
        self.knots = ctx.knots
        k = self.knots.size
        self.columns = tuple((res_mod.N_SENS_LUGRE + i,) for i in range(k))
        super().__init__(ctx)

    @property
    def scale(self):
        return (0.05,) * self.knots.size

    def applicable(self):
        return float(np.ptp(self.knots)) > 1e-4

    exact_jacobian = False  # the chord: sensitivities at the model's own scale

    def _scales(self, theta):
        xs, ss = res_mod.scale_points(self.ctx.axis.kernel_params()[1])
        base = ss if xs.size else np.ones(self.knots.size)
        return base * (1.0 + np.asarray(theta, dtype=float))

    def apply(self, axis, theta):
        s = self._scales(theta)
        eff = PositionFriction({"position": [float(x) for x in self.knots],
                                "scale": [float(v) for v in s]})
        return _replace_effect(axis, self.effect, lambda old: eff)

    def params(self, theta):
        return {"position": [float(x) for x in self.knots],
                "scale": [float(v) for v in self._scales(theta)]}

    def main(self, params):
        s = np.array(params["scale"])
        i = int(np.argmax(np.abs(s - 1)))
        return f"scale[{i}]", float(s[i])

    def check(self, theta):
        return None if (self._scales(theta) > 0.05).all() else "scale <= 0"


class DelayC(Candidate):
    """Extra transport delay d of the torque: r_d = S[u](t − d_model − d) − S[need]."""

    effect = "delay"
    scale = (1e-3,)
    linear = False
    _u0: np.ndarray | None = None  # S[u] at the model's own delay, once computed

    @property
    def resolution(self):
        """The integration's sub-step: a plant that switches its torque on sub-steps
        has its delay known to one of them."""
        return (self.ctx.sig.ts / SUBSTEPS,)

    def design(self):
        return self.jacobian(np.array([self.start_delay()]))

    @property
    def idx(self):
        """Away from reversals: there what is left of the friction mimics a delay."""
        c = self.ctx
        rev = c.sig.reversals
        if rev.size == 0:
            return c.idx
        j = np.clip(np.searchsorted(rev, c.idx), 1, rev.size) - 1
        d = np.minimum(np.abs(c.idx - rev[j]), np.abs(c.idx - rev[np.minimum(j + 1, rev.size - 1)]))
        far = c.idx[d * c.sig.ts > DELAY_REVERSAL_GUARD_S]
        return far if far.size > 0.2 * c.idx.size else c.idx

    def _u(self, delay: float) -> np.ndarray:
        """S[the torque acting with this delay] (the model's own delay's, computed once)."""
        s = self.ctx.sig
        d0 = self.ctx.axis.terms().delay
        if delay == d0 and self._u0 is not None:
            return self._u0
        u = s.u_f if delay == 0 else lowpass(delayed_torque(s.applied, delay, s.ts), s.fc,
                                              s.ts)
        if delay == d0:
            self._u0 = u
        return u

    def new_residual(self, theta):
        c = self.ctx
        d0 = c.axis.terms().delay
        return self._u(d0 + float(theta[0])) - self._u(d0) + c.r

    def jacobian(self, theta):
        h = 1e-2 * self.scale[0]
        return -((self.new_residual(theta + h) - self.new_residual(theta - h)) / (2 * h))[:, None]

    def start_delay(self) -> float:
        """The grid delay (0.5 ms steps) with the least squared residual (the torque shifted
        by interpolation, a start for the exact fit)."""
        c = self.ctx
        i = self.idx
        d0 = c.axis.terms().delay
        u = self._u(d0)
        base = c.r[i] - u[i]
        grid = np.arange(0.5, MAX_DELAY_S * 1e3 + 1e-9, 0.5) * 1e-3
        k = np.arange(u.size)
        sse = [float(np.sum((base + np.interp(i - d / c.sig.ts, k, u)) ** 2)) for d in grid]
        return float(grid[int(np.argmin(sse))])

    def start(self) -> np.ndarray:
        return np.array([self.start_delay()])

    def apply(self, axis, theta):
        d = float(theta[0])
        return _replace_effect(axis, self.effect, lambda old: Delay(
            {"delay": d + (old.values["delay"] if old else 0.0)}))

    def params(self, theta):
        return {"delay": self.ctx.axis.terms().delay + float(theta[0])}

    def check(self, theta):
        d = self.ctx.axis.terms().delay + theta[0]
        return None if 0 <= d <= MAX_DELAY_S else "delay out of range"


class ProfileC(Candidate):
    """A one-parameter mechanical effect (torque gain, inertia, delay) fitted with the
    motion reconstructed again for each value: the effect changes the vibration the
    quantised torque excites, and so the bristle state, which a residual along a fixed
    motion would leave out.  ``motion_of(axis)`` reconstructs the motion under a model;
    the Jacobian is a central difference of such residuals, taken once (its start is the
    fit along the model's own motion, close to the end)."""

    linear = False
    chord = True

    def __init__(self, inner: Candidate, motion_of: Callable[[Axis], Motion],
                 start: float) -> None:
        self.inner, self.motion_of = inner, motion_of
        self.effect, self.scale, self.searched = inner.effect, inner.scale, inner.searched
        self.resolution, self.derived = inner.resolution, inner.derived
        self._start = float(start)
        self._memo: dict[float, Residual] = {}
        super().__init__(inner.ctx)

    def _res(self, theta: np.ndarray) -> Residual:
        key = float(theta[0])
        if key not in self._memo:
            if len(self._memo) > 8:
                self._memo.clear()
            axis = self.inner.apply(self.ctx.axis, np.array([key]))
            self._memo[key] = residual(self.ctx.sig, axis, self.motion_of(axis))
        return self._memo[key]

    def design(self):
        return self.jacobian(np.array([self._start]))

    def start(self):
        return np.array([self._start])

    def new_residual(self, theta):
        return self._res(theta).r

    def jacobian(self, theta):
        h = getattr(self.inner, "profile_step", 1e-2 * self.scale[0])
        up, down = self.new_residual(theta + h), self.new_residual(theta - h)
        return -((up - down) / (2 * h))[:, None]

    def motion(self, theta: np.ndarray) -> Motion:
        return self._res(theta).motion

    def z(self, theta: np.ndarray) -> np.ndarray:
        return self._res(theta).z

    def rebind(self, ctx):
        return self.inner.rebind(ctx)

    def apply(self, axis, theta):
        return self.inner.apply(axis, theta)

    def params(self, theta):
        return self.inner.params(theta)

    def main(self, params):
        return self.inner.main(params)

    def check(self, theta):
        return self.inner.check(theta)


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


__all__ = ["Candidate", "Context", "candidates", "context"]
