"""This run's noise floor, and the effects the run cannot see.

The floor is the RMS torque residual that the measurement's own noise leaves with a
perfect model: the encoder's quantisation (uniform, one count wide) through the
inverse dynamics (Jt·D²S[n]/g) and through the reconstructed motion (the observer fed
the noise, the model's friction along what it reconstructs).  It is measured on the
run itself, for this axis' model, filter, observer and counts per revolution: the
reading already carries one draw of quantisation noise; a seeded second draw is
added, the residual computed again, and the RMS difference of the two residuals is
the effect of one draw.  Claims must explain `explain.FLOOR_FACTOR` times the floor.

Unobservable: an encoder's cyclic reading error changes what the controller sees, not
the motion; its only trace in torque is the acceleration the model infers from the
reading error, Jt·d²e/dt² = −Jt·(h·ω)²·a·sin(hθ), and none in position (the reading is
all there is).  Where that trace stays under the claim threshold for any plausible
amplitude, the error is reported as unobservable from torque and position, with what
would reveal it.
"""

from __future__ import annotations

import math
from typing import Any, Protocol

import numpy as np

from servohil.analysis import explain
from servohil.analysis import motion as motion_mod
from servohil.analysis.candidates import MAX_ENCODER_ERROR, MAX_ORDER, Context
from servohil.analysis.residual import Signals, derivatives, residual, rms, signals
from servohil.plant.machine import Axis

FLOOR_SPAN_S = 10.0  # of the run the floor is measured on
SEED = 20240613


def noise_floor(axis: Axis, sig: Signals) -> float:
    """The floor [N m RMS] of the residual on this axis of this run, measured on its first
    `FLOOR_SPAN_S` from its first position on (NaN where none of it can be analysed)."""
    q = 2 * math.pi / axis.encoder_counts
    start = int(np.argmax(np.isfinite(sig.measured)))  # past a leading gap in the log
    n = min(sig.n - start, max(int(FLOOR_SPAN_S / sig.ts), 2000))
    span = slice(start, start + n)
    noise = np.random.default_rng(SEED).uniform(-0.5 * q, 0.5 * q, n)
    p, tab = axis.kernel_params()

    def on_span(theta: np.ndarray) -> Signals:
        return signals(theta, sig.applied[span], sig.ts, sig.fc, sig.dt[span],
                       sig.restart[span])

    sub = on_span(sig.measured[span])
    if not sub.mask.any():  # no sample fit for analysis: no floor either
        return math.nan
    noisy = on_span(sig.measured[span] + noise)
    r = [residual(s, axis, motion_mod.reconstruct(s.measured, s.applied, s.dt, p, tab,
                                                  restart=s.restart)).r for s in (sub, noisy)]
    return rms((r[1] - r[0])[sub.mask])


def encoder_threshold(ctx: Context, floor: float, order: float) -> float:
    """The smallest cyclic reading error [rad] of this order whose torque trace on this
    run would reach the claim threshold."""
    th = ctx.sig.theta_f
    jt = ctx.axis.total_inertia
    trace = jt * derivatives(np.sin(order * th), ctx.sig.ts)[1] / ctx.gain
    rms = float(np.sqrt(np.mean(trace[ctx.idx] ** 2)))
    return explain.FLOOR_FACTOR * floor / rms if rms > 0 else math.inf


def ctx_span(ctx: Context) -> float:
    """The motor angle the axis covered on the fit samples [rad]."""
    return float(np.ptp(ctx.sig.theta_f[ctx.idx])) if ctx.idx.size else 0.0


def lowest_order(ctx: Context) -> int:
    """The lowest motor-angle order with two periods over the angle covered (`candidates`
    searches from there: a lower one is a constant or a slope over the span)."""
    span = ctx_span(ctx)
    return max(1, math.ceil(4 * math.pi / span)) if span > 0 else MAX_ORDER + 1


class _Round(Protocol):
    """What `unobservable` reads of a `diagnose.Round` (which imports this module)."""

    contexts: dict[str, Context]


def unobservable(rnd: _Round, floors: dict[str, float]) -> list[dict]:
    """Effects this run cannot see on each axis, with what would reveal them."""
    out: list[dict[str, Any]] = []
    for name, ctx in rnd.contexts.items():
        if not ctx.usable:
            why, reveal = ctx.unusable_because
            out.append({"effect": "any", "axis": name,
                        "message": f"{why}: nothing is claimed for it", "reveal": reveal})
            continue
        h_min = lowest_order(ctx)
        if h_min > 1:
            out.append({"effect": "cogging", "axis": name, "lowest_order": h_min, "message": (
                f"cogging below order {h_min}/rev: over the {ctx_span(ctx):.2g} rad the motor "
                "turned on this run it looks like a constant torque or a slope along the "
                "travel (a load torque, a friction that varies along the travel)"),
                "reveal": "moves over several motor revolutions"})
        lo = encoder_threshold(ctx, floors[name], 1.0)
        hi = encoder_threshold(ctx, floors[name], float(MAX_ORDER))
        if min(lo, hi) > MAX_ENCODER_ERROR:
            what = (f"unobservable from torque and position on this run: a reading error "
                    f"would need {lo:.2g} rad at order 1 ({hi:.2g} rad at order {MAX_ORDER}) "
                    f"to leave a torque trace above the claim threshold, beyond any working "
                    f"encoder ({MAX_ENCODER_ERROR:g} rad)")
        else:
            what = (f"seen only through its torque trace, from {lo:.2g} rad at order 1 and "
                    f"{hi:.2g} rad at order {MAX_ORDER}; smaller errors are unobservable from "
                    "torque and position on this run")
        out.append({"effect": "encoder_cyclic_error", "axis": name,
                    "threshold_rad": {"order_1": lo, f"order_{MAX_ORDER}": hi},
                    "message": what,
                    "reveal": "an independent measurement of the table position (a linear "
                              "scale, a laser interferometer, a ballbar) against the encoder, "
                              "or fast constant-speed moves, where the trace grows as "
                              "(order × speed)²"})
    return out
