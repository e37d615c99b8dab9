"""`diagnose --report DIR` (and `identify`'s report): PNG figures and an index.html.

What a reader checks, in order: what was claimed (parameters with units, intervals,
held-out reductions, the prediction before and after), the evidence for each claim (the
residual before and after it against the variable the effect lives in), the waterfall
of the torque residual and of the prediction error after each round of claims (a
prediction that got worse is drawn red and said so), what the run cannot separate
(confounding) or see (unobservable), and per axis what is left and where it lives; then
the figures per axis (the residual against time, velocity, motor angle and table
position; measured against the model's simulation and k-step prediction).  Every figure
names its axis in its title.  The motor angle is wrapped to (−π, π], so a run that
stays near θ = 0 keeps its samples together instead of splitting them between 0 and 2π.
"""

from __future__ import annotations

import html
import itertools
import math
import os

import numpy as np

from servohil.analysis import compare as cmp
from servohil.errors import ServohilError
from servohil.plant.effects import CATALOGUE

MAX_POINTS = 20_000
BINS = 24
DPI = 90

# the variable each effect's residual lives in: (label, function of (context, signals))
_VARIABLES = {
    "load_torque": "velocity", "viscous": "velocity", "asymmetric_friction": "velocity",
    "stribeck": "velocity", "torque_gain": "need", "inertia": "acceleration",
    "cogging": "angle", "encoder_cyclic_error": "angle", "position_friction": "position",
    "delay": "torque_rate",
}
_LABELS = {"velocity": "motor velocity [rad/s]", "need": "torque the model needs [mN·m]",
           "acceleration": "motor acceleration [rad/s²]",
           "angle": "motor angle, wrapped to (−π, π] [rad]", "position": "table position [mm]",
           "torque_rate": "rate of the torque [N·m/s]", "time": "time [s]"}
_NEAR_REST = {"stribeck", "asymmetric_friction"}  # velocity on a symlog axis: they live
# at a creep or a breakaway close to rest
_BY_DIRECTION = {"position_friction"}  # residuals shown times the direction of motion
_FRICTION_UNITS = {"sigma0": "N/m", "sigma1": "N s/m", "sigma2": "N s/m", "fc_pos": "N",
                   "fs_pos": "N", "fc_neg": "N", "fs_neg": "N", "vs": "m/s"}


def wrap_angle(theta: np.ndarray) -> np.ndarray:
    """θ wrapped to (−π, π]."""
    return math.pi - np.mod(math.pi - theta, 2 * math.pi)


def variable(kind: str, ctx, sig) -> np.ndarray:
    """The full-length series of one of `_LABELS`' variables, in its label's unit."""
    if kind == "velocity":
        return sig.omega
    if kind == "need":
        return ctx.base.need * 1e3
    if kind == "acceleration":
        return sig.alpha
    if kind == "angle":
        return wrap_angle(sig.theta_f)
    if kind == "position":
        return ctx.screw * sig.theta_f * 1e3
    if kind == "torque_rate":
        return np.gradient(sig.u_f, sig.ts)
    return sig.t


def unit(effect: str, key: str) -> str:
    """The SI unit of a parameter, as the catalogue (or the friction table) gives it."""
    base = key.split("[")[0]
    if base in _FRICTION_UNITS:
        return _FRICTION_UNITS[base]
    for p in CATALOGUE[effect].params if effect in CATALOGUE else ():
        if p.name == base:
            return p.unit
    return ""


# the unit a reader sees, and its factor from SI: torques of a few mN·m, knots along a
# travel of millimetres, delays of milliseconds, a gain without a unit
_SHOWN = {"N m": ("mN·m", 1e3), "m": ("mm", 1e3), "m/s": ("mm/s", 1e3), "s": ("ms", 1e3),
          "1": ("", 1.0)}
_SHOWN_PARAMETER = {("encoder_cyclic_error", "amplitude"): ("µrad", 1e6)}


def shown_unit(effect: str, key: str) -> tuple[str, float]:
    """(the unit a parameter is shown in, its factor from the SI value)."""
    base = key.split("[")[0]
    if (effect, base) in _SHOWN_PARAMETER:
        return _SHOWN_PARAMETER[effect, base]
    u = unit(effect, key)
    return _SHOWN.get(u, (u, 1.0))


def number(v: float, sigma: float | None = None) -> str:
    """``v`` to the digits its 1-σ supports (two significant digits of σ), else 4."""
    if v is None or not math.isfinite(v):
        return "?"
    if sigma is not None and math.isfinite(sigma) and sigma > 0:
        digits = max(0, 1 - math.floor(math.log10(sigma)))
        if abs(v) < 1e5 and digits <= 8:
            return _no_minus_zero(f"{v:.{digits}f}")
    return _no_minus_zero(f"{v:.4g}")


def _no_minus_zero(text: str) -> str:
    """``-0`` or ``-0.00`` (a small negative value rounded away) shown as ``0``."""
    return text[1:] if text.startswith("-") and not text.strip("-0.") else text


def counts(v: float | None) -> str:
    """An error in encoder counts: whole counts (thin-spaced thousands) from 100 up, else
    three significant digits."""
    if v is None or not math.isfinite(v):
        return "?"
    if abs(v) >= 100:
        return f"{v:,.0f}".replace(",", "\u2009")
    return f"{v:#.3g}"


def _value(effect: str, key: str, v: float, sigma: float | None) -> str:
    """One value in its shown unit; a fixed one (σ = 0: knot positions, harmonics) to the
    resolution that names it."""
    u, fac = shown_unit(effect, key)
    if sigma == 0:
        return f"{v * fac:.0f}" if key == "harmonic" else (
            f"{v * fac:.3f}" if u == "mm" else f"{v * fac:.4g}")
    return number(v * fac, None if sigma is None else sigma * fac)


def parameters(f: dict) -> str:
    """A finding's parameters as ``name = value ± σ unit`` in the units a reader uses (lists
    element by element; a parameter the run does not determine says so)."""
    out = []
    unc = f.get("uncertainty") or {}
    loose = set(f.get("not_determined") or ())
    for k, v in (f.get("params") or {}).items():
        u = shown_unit(f["effect"], k)[0]
        s = unc.get(k)
        tail = f" {u}" if u else ""
        if isinstance(v, list):
            ss = s if isinstance(s, list) else [None] * len(v)
            vals = ", ".join(_value(f["effect"], k, x, y) for x, y in zip(v, ss, strict=False))
            out.append(f"{k} = [{vals}]{tail}")
        elif k in loose or s is None:
            out.append(f"{k} = {_value(f['effect'], k, v, None)}{tail} (not determined by this "
                       "run)")
        else:
            fac = shown_unit(f["effect"], k)[1]
            out.append(f"{k} = {_value(f['effect'], k, v, s)} ± {number(s * fac, s * fac)}"
                       f"{tail}")
    return "; ".join(out)


def main_label(f: dict) -> str:
    """The main parameter's name as a reader knows it: ``scale at 0.836 mm`` for a knot of
    position friction, ``amplitude of order 6`` for a cogging harmonic."""
    name = (f.get("main") or {}).get("name", "")
    if "[" not in name:
        return name
    key, i = name.rstrip("]").split("[")
    params = f.get("params") or {}
    try:
        if "position" in params:
            return f"{key} at {params['position'][int(i)] * 1e3:.3f} mm"
        if "harmonic" in params:
            return f"{key} of order {params['harmonic'][int(i)]:.0f}"
    except (IndexError, ValueError, TypeError):
        pass
    return name


def main_value(f: dict) -> tuple[str, str]:
    """(``value unit``, ``[lo, hi] unit``) of the main parameter in its shown unit; the
    interval empty when there is none."""
    m = f.get("main") or {}
    u, fac = shown_unit(f["effect"], m.get("name", ""))
    s = m.get("sigma")
    s = s * fac if isinstance(s, float | int) and math.isfinite(s) else None
    tail = f" {u}" if u else ""
    val = f"{number(m['value'] * fac, s)}{tail}"
    iv = m.get("interval_95")
    if not iv or None in iv[:2]:
        if s is None:
            return val, ""
        iv = (m["value"] - 1.96 * s / fac, m["value"] + 1.96 * s / fac)
    return val, f"[{number(iv[0] * fac, s)}, {number(iv[1] * fac, s)}]{tail}"


def interval(f: dict) -> str:
    iv = main_value(f)[1]
    return f"{main_label(f)} ∈ {iv}" if iv else ""


def claim_summary(f: dict) -> str:
    """``asymmetric_friction (x) fs_neg = 27.02 N, 95 % [26.85, 27.20] N``."""
    val, iv = main_value(f)
    return (f"{f['effect']} ({f['axis']}) {main_label(f)} = {val}"
            + (f", 95 % {iv}" if iv else ""))


def _robust_xlim(ax, x: np.ndarray) -> None:
    """The 0.5-99.5 % range of x (a few differentiated outliers no longer set the scale)."""
    x = x[np.isfinite(x)]
    if x.size > 100:
        lo, hi = np.percentile(x, [0.5, 99.5])
        if hi > lo:
            pad = 0.03 * (hi - lo)
            ax.set_xlim(lo - pad, hi + pad)


def _turns(theta: np.ndarray) -> bool:
    """Whether the motor turned a revolution or more (its angle then fills (−π, π];
    otherwise the panel shows the range it covered)."""
    return bool(np.ptp(theta[np.isfinite(theta)]) >= 2 * math.pi) if theta.size else False


def _binned(x: np.ndarray, r: np.ndarray, bins: int = BINS) -> tuple[np.ndarray, np.ndarray]:
    ok = np.isfinite(x) & np.isfinite(r)
    x, r = x[ok], r[ok]
    if x.size < 2 * bins or np.ptp(x) == 0:
        return np.zeros(0), np.zeros(0)
    edges = np.unique(np.quantile(x, np.linspace(0, 1, bins + 1)))
    which = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, edges.size - 2)
    count = np.bincount(which, minlength=edges.size - 1)
    keep = count > 0
    xm = np.bincount(which, x, edges.size - 1)[keep] / count[keep]
    rm = np.bincount(which, r, edges.size - 1)[keep] / count[keep]
    return xm, rm


def _steps(d) -> list[list]:
    """The claims made in each round of the diagnosis (one per round where it made one)."""
    steps = getattr(d, "steps", None)
    return steps if steps else [[f] for f in d.added]


class _Writer:
    def __init__(self, directory: str) -> None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        self.plt = plt
        self.dir = directory
        self.figs: list[tuple[str, str, str]] = []  # (section, file, caption)

    def save(self, fig, name: str, caption: str, section: str) -> None:
        fig.tight_layout()
        fig.savefig(os.path.join(self.dir, name), dpi=DPI)
        self.plt.close(fig)
        self.figs.append((section, name, caption))

    def section(self, section: str) -> str:
        e = html.escape
        return "".join(f"<figure><img src='{e(n)}' alt='{e(c)}'><figcaption>{e(c)}"
                       "</figcaption></figure>" for s, n, c in self.figs if s == section)


def _sample(idx: np.ndarray) -> np.ndarray:
    return idx[:: max(1, -(-idx.size // MAX_POINTS))]


def _claim_figures(w: _Writer, d) -> None:
    """Per claim: the residual of its axis before and after it, against its variable."""
    plt = w.plt
    for i, step in enumerate(_steps(d)):
        before, after = d.rounds[i], d.rounds[min(i + 1, len(d.rounds) - 1)]
        for f in step:
            ctx0, ctx1 = before.contexts[f.axis], after.contexts[f.axis]
            sig = ctx0.sig
            kind = _VARIABLES.get(f.effect, "time")
            x = variable(kind, ctx0, sig)
            j = _sample(ctx0.idx)
            fig, ax = plt.subplots(figsize=(7.5, 3.6))
            r0, r1 = ctx0.r * 1e3, ctx1.r * 1e3
            ylabel = "torque residual [mN·m]"
            if f.effect in _BY_DIRECTION:  # a friction scale flips with the direction
                r0, r1 = r0 * np.sign(sig.omega), r1 * np.sign(sig.omega)
                ylabel = "torque residual × sign of velocity [mN·m]"
            ax.scatter(x[j], r0[j], s=2, alpha=0.15, color="C0", rasterized=True)
            ax.scatter(x[j], r1[j], s=2, alpha=0.15, color="C1", rasterized=True)
            for r, c, lab in ((r0, "C0", "before the claim"), (r1, "C1", "after it")):
                xm, rm = _binned(x[ctx0.idx], r[ctx0.idx])
                ax.plot(xm, rm, "-o", ms=3, color=c, lw=1.5, label=f"{lab} (binned mean)")
            if kind == "angle" and _turns(sig.theta_f):
                ax.set_xlim(-math.pi, math.pi)
            else:
                _robust_xlim(ax, x[ctx0.idx])
            if kind == "velocity" and f.effect in _NEAR_REST:
                ax.set_xscale("symlog", linthresh=max(1e-3, float(np.percentile(
                    np.abs(x[ctx0.idx]), 5))))
            ax.axhline(0, color="0.5", lw=0.6)
            ax.set_xlabel(_LABELS[kind])
            ax.set_ylabel(ylabel)
            ax.set_title(f"axis {f.axis}: {f.effect} — residual before and after the claim")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8, loc="best")
            w.save(fig, f"claim_{len(w.figs)}_{f.effect}_{f.axis}.png",
                   f"axis {f.axis}: {f.effect} claimed; the torque residual"
                   f"{' (times the sign of the velocity)' if f.effect in _BY_DIRECTION else ''}"
                   f" against {_LABELS[kind].split(' [')[0]} before (blue) and after (orange) "
                   "it",
                   "claims")


def waterfall_axes(d) -> list[dict]:
    """Per round of claims (round 0: the model as given): what was added and, per axis,
    the torque residual [mN·m RMS] and the k-step prediction error [counts RMS]."""
    steps = [None, *_steps(d)]
    return [{"added": None if st is None else ", ".join(f"{f.effect} ({f.axis})" for f in st),
             "axes": {n: {"torque_rms_mnm": fig["torque_rms_mnm"],
                          "prediction_rms_counts": fig["prediction_rms_counts"]}
                      for n, fig in r.figures.items()}}
            for st, r in zip(steps, d.rounds, strict=False)]


def _waterfall(w: _Writer, water: list[dict], floors: dict[str, float]) -> None:
    """Per axis, the error after each round of claims as points joined by a line, on a log
    scale (a fall of 100× and the floor in one view); a point worse than its axis' point of
    the round before is red and says so."""
    plt = w.plt
    labels = [x["added"] or "model as given" for x in water]
    names = list(water[0]["axes"])
    fig, axs = plt.subplots(1, 2, figsize=(12, 4.2))
    for ax, key, ylabel in ((axs[0], "torque_rms_mnm", "torque residual RMS [mN·m]"),
                            (axs[1], "prediction_rms_counts",
                             "10-step prediction error RMS [counts]")):
        for j, name in enumerate(names):
            vals = [x["axes"][name][key] for x in water]
            worse = [False] + [b > a * 1.005 for a, b in itertools.pairwise(vals)]
            ax.plot(range(len(vals)), vals, "-o", color=f"C{j}", label=f"axis {name}",
                    ms=9 - 3 * min(j, 2), lw=2.5 - 0.8 * min(j, 2), zorder=2 + j)
            for i, (x, v, bad) in enumerate(zip(water, vals, worse, strict=True)):
                if bad:
                    ax.plot(i, v, "o", ms=9, mfc="none", mec="C3", mew=2)
                below = sum(x["axes"][n][key] > v for n in names)  # labels stacked down
                ax.annotate((f"{v:.3g}" if key == "torque_rms_mnm" else counts(v))
                            + (" worse" if bad else ""), (i, v), textcoords="offset points",
                            xytext=(7, 3 - 11 * below), fontsize=7,
                            color="C3" if bad else f"C{j}")
            if key == "torque_rms_mnm" and name in floors:
                ax.axhline(floors[name] * 1e3 * 3, color=f"C{j}", ls="--", lw=0.8,
                           label=f"axis {name}: 3× this run's floor")
        ax.set_yscale("log")
        ax.set_xticks(range(len(labels)), [_wrap(lab) for lab in labels], fontsize=8)
        ax.set_xlim(-0.3, len(labels) - 0.4)
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7, loc="best")
    axs[0].set_title("torque residual per axis after each round of claims", fontsize=10)
    axs[1].set_title("prediction error per axis (red: worse than the round before)",
                     fontsize=10)
    w.save(fig, "waterfall.png", "the torque residual and the 10-step prediction error of "
           "each axis after each round of claims (log scale; dashed: 3× the run's noise "
           "floor, what a claim must explain); a point ringed red got worse", "waterfall")


def _wrap(label: str, width: int = 22) -> str:
    words, lines, cur = label.split(), [], ""
    for word in words:
        if cur and len(cur) + 1 + len(word) > width:
            lines.append(cur)
            cur = word
        else:
            cur = f"{cur} {word}".strip()
    return "\n".join([*lines, cur])


SYMLOG_RATIO = 20  # the errors of the two models this far apart: a symlog error axis
WINDOWS = 50  # windowed simulations drawn per axis and model
WINDOW_STEP = 5  # cycles between the points drawn along a window


def window_paths(ctx) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(starts, steps, error [rad]) of the windowed simulations `compare` scores: the model
    of ``ctx`` from its reconstructed state at each start, driven by the recorded torque,
    against the readings ``steps`` cycles on."""
    sig, res = ctx.sig, ctx.base
    window = round(cmp.WINDOW_S / sig.ts)
    ws = cmp.starts_in(sig.mask & res.determined, window, 0, sig.n, 4 * WINDOWS)
    chosen: list[int] = []
    for k in ws:  # windows that do not overlap, spread over the run
        if not chosen or k >= chosen[-1] + window:
            chosen.append(int(k))
    ws = np.array(chosen[:: max(1, -(-len(chosen) // WINDOWS))], np.int64)
    steps = np.unique(np.r_[np.arange(1, window + 1, WINDOW_STEP), window])
    err = np.full((ws.size, steps.size), np.nan)
    for j, h in enumerate(steps):
        err[:, j] = cmp.paths(ctx.axis, res.motion, res.z, sig, ws, int(h))[0]
    return ws, steps, err


def _axis_figures(w: _Writer, d) -> None:
    plt = w.plt
    first, last = d.rounds[0], d.final
    for name, sig in d.signals.items():
        ctx0, ctx1 = first.contexts[name], last.contexts[name]
        claimed = any(f.axis == name for f in d.added)
        i = _sample(ctx0.idx)
        r0, r1 = ctx0.r[i] * 1e3, ctx1.r[i] * 1e3
        keys = [("time", sig.t[i]), ("velocity", sig.omega[i]),
                ("angle", wrap_angle(sig.theta_f[i])),
                ("position", ctx0.screw * sig.theta_f[i] * 1e3)]
        fig, axs = plt.subplots(2, 2, figsize=(11, 7))
        for ax, (kind, x) in zip(axs.ravel(), keys, strict=True):
            if kind == "time":
                ax.plot(x, r0, lw=0.6, label="model as given")
                if claimed:
                    ax.plot(x, r1, lw=0.6, label="with the claims")
            else:
                ax.scatter(x, r0, s=2, alpha=0.3, label="model as given", rasterized=True)
                if claimed:
                    ax.scatter(x, r1, s=2, alpha=0.3, label="with the claims",
                               rasterized=True)
            if kind == "angle" and _turns(sig.theta_f):
                ax.set_xlim(-math.pi, math.pi)
            elif kind != "time":
                _robust_xlim(ax, x)
            ax.locator_params(axis="x", nbins=6)
            ax.set_xlabel(_LABELS[kind])
            ax.set_ylabel("torque residual [mN·m]")
            ax.set_title(f"axis {name}: residual against {_LABELS[kind].split(' [')[0]}",
                         fontsize=10)
            ax.grid(alpha=0.3)
        axs[0, 0].legend(fontsize=8, markerscale=4)
        w.save(fig, f"residual_{name}.png", f"axis {name}: torque residual (recorded minus "
               "what the model needs) against time, velocity, motor angle and table position",
               f"axis {name}")
        fig, axs = plt.subplots(3, 1, figsize=(11, 8), sharex=True)
        cpr = d.measurement.model.axis(name).encoder_counts / (2 * math.pi)
        t = sig.t
        axs[0].plot(t, sig.theta * cpr, label="measured", lw=0.8)
        ref = d.measurement.axes[name].reference
        if ref is not None and ref.size == sig.n:
            axs[0].plot(t, ref * cpr, label="reference", lw=0.8, ls="--")
        axs[0].set_ylabel("position [counts]")
        axs[0].set_title(f"axis {name}: the motion analysed")
        axs[0].legend(fontsize=8)
        models = [("model as given", ctx0)] + ([("with the claims", ctx1)] if claimed else [])
        sizes = []
        for j, (lab, ctx) in enumerate(models):
            starts, steps, err = window_paths(ctx)
            sizes.append(float(np.nanmax(np.abs(err), initial=0.0)) * cpr)
            for i, k in enumerate(starts):
                axs[1].plot(t[k + steps], err[i] * cpr, color=f"C{j}", lw=0.7,
                            label=lab if i == 0 else None)
        axs[1].set_ylabel("error [counts]")
        axs[1].set_title(f"axis {name}: measured minus the model simulated over "
                         f"{cmp.WINDOW_S:g} s windows from the reconstructed state, driven by "
                         "the recorded torque", fontsize=10)
        axs[1].legend(fontsize=8)
        ends, pred = first.figures[name]["_prediction"]
        axs[2].plot(t[ends], (sig.theta[ends] - pred) * cpr, lw=0.6, label="model as given")
        if claimed:
            e1, p1 = last.figures[name]["_prediction"]
            axs[2].plot(t[e1], (sig.theta[e1] - p1) * cpr, lw=0.6, label="with the claims")
        axs[2].set_ylabel("error [counts]")
        axs[2].set_xlabel("time [s]")
        axs[2].set_title(f"axis {name}: {d.options.horizon}-step prediction error", fontsize=10)
        axs[2].legend(fontsize=8)
        if claimed:  # errors of the two models far apart: both readable on a symlog scale
            p1_size = float(np.nanmax(np.abs(sig.theta[e1] - p1), initial=0.0)) * cpr
            p0_size = float(np.nanmax(np.abs(sig.theta[ends] - pred), initial=0.0)) * cpr
            for ax, (a, b) in ((axs[1], sizes), (axs[2], (p0_size, p1_size))):
                if max(a, b) > SYMLOG_RATIO * max(min(a, b), 1.0):  # linear to a decade
                    ax.set_yscale("symlog", linthresh=10.0 ** math.ceil(math.log10(max(
                        min(a, b), 1.0))))
                    ax.set_ylabel("error [counts], symlog")
        for ax in axs:
            ax.grid(alpha=0.3)
        w.save(fig, f"trajectory_{name}.png", f"axis {name}: the motion, and the model "
               "driven by the recorded torque against it (windowed simulations and k-step "
               "prediction)", f"axis {name}")


def write(d, directory: str, rounds: list[dict] | None = None,
          title: str | None = None) -> str:
    """Figures and index.html of a diagnosis (``rounds``: identify's, shown first, each
    linked to its own report where it has one; ``title``: the page's heading, by default
    ``diagnose LOG``)."""
    try:
        os.makedirs(directory, exist_ok=True)
    except OSError as exc:
        raise ServohilError(f"{directory}: cannot create the report directory: "
                            f"{exc.strerror}") from None
    out = d.to_json()
    w = _Writer(directory)
    _claim_figures(w, d)
    water = waterfall_axes(d)
    _waterfall(w, water, d.floors)
    _axis_figures(w, d)
    with open(os.path.join(directory, "index.html"), "w", encoding="utf-8") as f:
        f.write(page(out, w, rounds, water, title, directory))
    return directory


_STYLE = """body{font-family:sans-serif;max-width:1150px;margin:auto;padding:0 1em;color:#222}
table{border-collapse:collapse;margin:0.5em 0 1em}td,th{border:1px solid #bbb;padding:3px 8px;
text-align:left;vertical-align:top;font-size:0.92em}th{background:#eee}td.n{text-align:right;
font-variant-numeric:tabular-nums}.worse{color:#b00;font-weight:bold}.note{color:#555;
font-size:0.9em}img{max-width:100%}figure{margin:0.5em 0 1.5em}figcaption{color:#444;
font-size:0.9em}h2{border-bottom:1px solid #ccc;margin-top:1.5em}"""


def _table(head: list[str], rows: list[list[str]], numeric: set[int] = frozenset()) -> str:
    th = "".join(f"<th>{html.escape(h)}</th>" for h in head)
    body = "".join("<tr>" + "".join(f"<td class='n'>{c}</td>" if i in numeric else f"<td>{c}</td>"
                                    for i, c in enumerate(r)) + "</tr>" for r in rows)
    return f"<table><tr>{th}</tr>{body}</table>"


def _prediction(f: dict) -> str:
    """Held-out prediction error [counts RMS] without → with the claim: k-step, windowed
    simulation (a rise is marked)."""
    p = f.get("prediction") or {}
    parts = []
    for key, what in (("kstep_rms_counts", "k-step"), ("window_rms_counts", "simulation")):
        ab = p.get(key)
        if not ab or None in ab[:2]:
            continue
        a, b = ab[:2]
        cls = " class='worse'" if b > a else ""
        parts.append(f"<span{cls}>{what} {counts(a)} → {counts(b)}</span>")
    return "<br>".join(parts)


def _fit(percent: float, horizon: int) -> str:
    """The fit of the k-step prediction in words: a negative one is worse than none."""
    if not math.isfinite(percent):
        return "no fit figure"
    if percent < 0:
        return (f"worse than predicting no motion at all: a fit of {percent:.0f} % of the "
                f"{horizon}-cycle increments")
    return f"it predicts {percent:.1f} % of the {horizon}-cycle increments"


def _rounds_html(rounds: list[dict] | None, directory: str) -> str:
    """`servohil identify`'s rounds: claims and RMS tracking error per axis; a round with a
    ``report`` (its directory) links to it."""
    if not rounds:
        return ""
    e = html.escape

    def cell(r: dict) -> str:
        if not r.get("report"):
            return str(r["round"])
        href = os.path.relpath(os.path.join(r["report"], "index.html"), directory)
        return f"<a href='{e(href)}'>{r['round']}</a>"

    names = list(rounds[0]["axes"])
    rows = [[cell(r), e(r["model"]),
             *[counts(r['axes'][n]['rms_error_counts']) for n in names],
             e(", ".join(r["claims"]) or "none")] for r in rounds]
    return ("<h2>Identification rounds</h2><p>Each round runs the controller with the "
            "round's model, diagnoses the log and writes the next model.</p>"
            + _table(["round", "model", *[f"RMS tracking error {n} [counts]" for n in names],
                      "claims"], rows, set(range(2, 2 + len(names)))))


def page(out: dict, w: _Writer, rounds: list[dict] | None = None,
         water: list[dict] | None = None, title: str | None = None,
         directory: str = ".") -> str:
    e = html.escape
    s, b = out["settings"], out["baseline"]
    claimed = [f for f in out["findings"] if f.get("significant")]
    others = [f for f in out["findings"] if not f.get("significant")][:10]
    claims = _table(["axis", "effect", "parameters", "95 % interval", "held-out reduction",
                     "held-out prediction [counts]", "note"],
                    [[e(f["axis"]), e(f["effect"]), e(parameters(f)), e(interval(f)),
                      f"{f['reduction']:.1%}", _prediction(f), e(f.get("note", ""))]
                     for f in claimed], {4}) if claimed else "<p>Nothing claimed.</p>"
    rest = _table(["axis", "effect", "parameters", "held-out reduction", "why not claimed"],
                  [[e(f["axis"]), e(f["effect"]), e(parameters(f)), f"{f['reduction']:.1%}",
                    e(f.get("note", ""))] for f in others], {3}) if others else ""
    water = water or [{"added": x["added"], "axes": {}} for x in out["waterfall"]]
    names = list(out["axes"])
    wrows = []
    for i, x in enumerate(water):
        row = [e(x["added"] or "model as given")]
        for key, fmt in (("torque_rms_mnm", lambda v: f"{v:.4f}"),
                         ("prediction_rms_counts", counts)):
            for n in names:
                v = x["axes"].get(n, {}).get(key)
                before = water[i - 1]["axes"].get(n, {}).get(key) if i else None
                cell = "?" if v is None else fmt(v)
                worse = before is not None and v is not None and v > before * 1.005
                row.append(f"<span class='worse'>{cell} (worse)</span>" if worse else cell)
        wrows.append(row)
    water_table = _table(["after", *[f"torque residual {n} [mN·m RMS]" for n in names],
                          *[f"10-step prediction {n} [counts RMS]" for n in names]], wrows,
                         set(range(1, 1 + 2 * len(names))))
    conf = out.get("confounded") or []
    conf_html = (_table(["axis", "effects", "what the run cannot tell apart",
                         "what would separate them"],
                        [[e(c.get("axis", "")), e(", ".join(c.get("effects", []))),
                          e(c.get("message", "")), e(c.get("excitation", ""))] for c in conf])
                 if conf else "<p>No two candidates explain the same part of the residual.</p>")
    unobs = out.get("unobservable") or []
    unobs_html = _table(["axis", "effect", "why", "what would reveal it"],
                        [[e(u.get("axis", "")), e(u.get("effect", "")), e(u.get("message", "")),
                          e(u.get("reveal", ""))] for u in unobs]) if unobs else ""
    u = out["unexplained"]
    left_rows = []
    for n, a in u["axes"].items():
        at_floor = not a["structured"]
        where = ("— (at the floor)" if at_floor else
                 f"{e(a['where'])} ({a['where_explained']:.0%})" if a["where_explained"] >= 0.1
                 else "no conditioning holds it")
        left_rows.append([
            e(n), f"{a['torque_rms_mnm']:.4f}", f"{a['floor_mnm']:.4f}",
            "?" if not math.isfinite(a.get("times_floor", math.nan)) else
            f"{a['times_floor']:.1f}", counts(a["prediction_rms_counts"]),
            counts(a["window_simulation_rms_counts"]),
            e(a.get("note", "")) if not a.get("usable", True) else where,
            "—" if at_floor else ", ".join(f"{x:.2f}" for x in a["spectrum_peaks_hz"][:3]),
            "—" if at_floor else ", ".join(str(int(o)) for o in a.get("angle_orders", [])[:3])])
    left = _table(["axis", "torque residual [mN·m RMS]", "noise floor [mN·m RMS]",
                   "× floor", "10-step prediction [counts RMS]",
                   f"{out['axes'][next(iter(out['axes']))]['window_s']:g} s simulations "
                   "[counts RMS]", "where it lives (share it explains)",
                   "spectrum peaks [Hz]", "motor-angle orders [/rev]"], left_rows,
                  {1, 2, 3, 4, 5})
    info = out.get("information") or {}
    info_html = _table(["axis", "condition of the joint information", "least separable",
                        "correlation"],
                       [[e(n), f"{a.get('condition', math.nan):.3g}",
                         e(" and ".join(a.get("least_separable", {}).get("columns", []))),
                         f"{a.get('least_separable', {}).get('correlation', math.nan):+.2f}"]
                        for n, a in info.items()], {1, 3}) if info else ""
    axes = "".join(f"<h2>Axis {e(n)}</h2>{w.section(f'axis {n}')}" for n in out["axes"])
    span = (f"{s['duration_s']:.1f} s recorded, {s['analysed_s']:.1f} s of it analysed on "
            f"{len(s['segments_s'])} segments" if s.get("segments_s")
            else f"{s['duration_s']:.1f} s analysed")
    return f"""<!doctype html><html><head><meta charset="utf-8">
<title>servohil {e(title or "diagnose " + os.path.basename(str(s['log'])))}</title>
<style>{_STYLE}</style></head><body>
<h1>{e(title or "diagnose " + str(s['log']))}</h1>
<p>Model {e(str(s['model']))}; {e(span)}. The model as given leaves a torque residual of
{b['torque_rms_mnm']:.4f} mN·m RMS and a {s['horizon_cycles']}-step prediction error of
{counts(b['prediction_rms_counts'])} counts RMS ({_fit(b['fit_percent'], s['horizon_cycles'])}).</p>
{_rounds_html(rounds, directory)}
<h2>Claims</h2>{claims}
{w.section('claims')}
<h2>Waterfall</h2>{water_table}
{w.section('waterfall')}
<h2>What this run cannot separate or see</h2>{conf_html}{unobs_html}{info_html}
<h2>What is left</h2><p class='note'>{e(u['note'])}</p>{left}
<h2>Candidates not claimed</h2>{rest or '<p>None.</p>'}
{axes}
</body></html>"""
