"""Locate: where the residual lives, as the fraction of it each conditioning explains.

For each conditioning the residual is replaced by its conditional mean (per bin, or a
Fourier series for the motor angle) and ``explained = 1 − Σ(r − m)²/Σ r²``; the
``adjusted`` figure charges each bin as a parameter against n_eff samples, so a fine
partition does not win by its size.  Conditionings: constant (the mean alone), time
segment, velocity band and sign, motor angle mod 2π (Fourier orders), table position,
time from the nearest velocity reversal, acceleration.
"""

from __future__ import annotations

import math

import numpy as np

from servohil.analysis import stats
from servohil.analysis.candidates import angle_orders, pick_orders
from servohil.analysis.residual import Signals

BINS = 16
REVERSAL_WINDOW_S = 0.1


def _binned(r: np.ndarray, key: np.ndarray, edges: np.ndarray) -> tuple[np.ndarray, dict]:
    b = np.clip(np.searchsorted(edges, key, side="right") - 1, 0, edges.size - 2)
    cnt = np.bincount(b, minlength=edges.size - 1)
    s = np.bincount(b, weights=r, minlength=edges.size - 1)
    mean = np.divide(s, cnt, out=np.zeros_like(s), where=cnt > 0)
    centre = 0.5 * (edges[1:] + edges[:-1])
    return mean[b], {"centre": centre.tolist(), "mean": mean.tolist(), "count": cnt.tolist()}


def _quantile_edges(x: np.ndarray, k: int) -> np.ndarray:
    e = np.unique(np.quantile(x, np.linspace(0, 1, k + 1)))
    return e if e.size > 1 else np.array([x.min() - 1, x.max() + 1])


def locate(sig: Signals, r: np.ndarray, screw: float, idx: np.ndarray,
           orders: tuple[np.ndarray, np.ndarray] | None = None) -> dict:
    """Explained fractions per conditioning, best first, with the profiles for plots."""
    rr = r[idx]
    sst = float(rr @ rr)
    n_eff = rr.size / stats.correlation_time(rr - rr.mean())
    th = sig.theta_f[idx]
    om = sig.omega[idx]
    out: dict[str, dict] = {}

    def add(name, fitted, nbins, profile):
        sse = float(np.sum((rr - fitted) ** 2))
        expl = 1.0 - sse / sst if sst > 0 else 0.0
        adj = 1.0 - (sse / max(n_eff - nbins, 1.0)) / (sst / n_eff) if sst > 0 else 0.0
        out[name] = {"explained": expl, "adjusted": adj, "bins": nbins, "profile": profile}

    add("constant", np.full(rr.size, rr.mean()), 1, {"mean": float(rr.mean())})
    t = sig.t[idx]
    add("time", *_bin_fit(rr, t, np.linspace(t[0], t[-1] + 1e-9, 21)))
    neg, pos = om[om < 0], om[om > 0]
    edges = np.concatenate([_quantile_edges(neg, BINS // 2) if neg.size > BINS else [om.min()],
                            [0.0],
                            _quantile_edges(pos, BINS // 2) if pos.size > BINS else [om.max()]])
    edges = np.unique(edges)
    add("velocity", *_bin_fit(rr, om, edges))
    add("direction", *_bin_fit(rr, om, np.array([-np.inf, 0.0, np.inf])))
    spectrum, amp = angle_orders(th, rr) if orders is None else orders
    top = pick_orders(spectrum, amp, 4)
    if top:
        cols = [np.ones(rr.size)]
        for h in top:
            cols += [np.sin(h * th), np.cos(h * th)]
        x = np.column_stack(cols)
        beta = np.linalg.lstsq(x, rr, rcond=None)[0]
        add("motor_angle", x @ beta, x.shape[1],
            {"orders": top, "amplitude_nm": [float(math.hypot(beta[1 + 2 * i], beta[2 + 2 * i]))
                                             for i in range(len(top))],
             "spectrum_orders": spectrum.tolist(), "spectrum_nm": amp.tolist()})
    x = screw * th
    if np.ptp(x) > 0:
        add("position", *_bin_fit(rr, x, np.linspace(x.min(), x.max() + 1e-12, BINS + 1)))
    if sig.reversals.size:
        rev_t = sig.reversals * sig.ts
        j = np.clip(np.searchsorted(rev_t, t), 1, rev_t.size - 1) if rev_t.size > 1 else \
            np.zeros(t.size, int)
        cand = np.stack([t - rev_t[np.maximum(j - 1, 0)], t - rev_t[j]])
        near = cand[np.argmin(np.abs(cand), axis=0), np.arange(t.size)]
        w = REVERSAL_WINDOW_S
        edges = np.concatenate([[-np.inf], np.linspace(-w, w, 21), [np.inf]])
        add("reversal", *_bin_fit(rr, near, edges))
    al = sig.alpha[idx]
    add("acceleration", *_bin_fit(rr, al, _quantile_edges(al, BINS)))
    ranked = dict(sorted(out.items(), key=lambda kv: -kv[1]["adjusted"]))
    return {"n_eff": n_eff, "best": next(iter(ranked)), "conditionings": ranked}


def _bin_fit(rr, key, edges):
    fitted, profile = _binned(rr, key, edges)
    return fitted, int(np.count_nonzero(profile["count"])), profile


def summary(loc: dict) -> dict[str, float]:
    """conditioning -> explained fraction (the JSON's short form)."""
    return {k: round(v["explained"], 4) for k, v in loc["conditionings"].items()}
