"""`diagnose --report DIR`: PNG plots and an index.html that ties them to the numbers.

Plots per axis: the torque residual against time, velocity, motor angle (mod 2π) and
table position, before and after the findings; measured against the model's
simulation and k-step prediction; and the error waterfall over all axes.
"""

from __future__ import annotations

import html
import json
import math
import os

import numpy as np

from servohil.errors import ServohilError

MAX_POINTS = 20_000


def write(d, directory: str, rounds: list[dict] | None = None) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    try:
        os.makedirs(directory, exist_ok=True)
    except OSError as exc:
        raise ServohilError(f"{directory}: cannot create the report directory: "
                            f"{exc.strerror}") from None
    out = d.to_json()
    figs: list[tuple[str, str]] = []

    def save(fig, name, caption):
        fig.tight_layout()
        fig.savefig(os.path.join(directory, name), dpi=90)
        plt.close(fig)
        figs.append((name, caption))

    first, last = d.rounds[0], d.final
    for name, sig in d.signals.items():
        ctx0, ctx1 = first.contexts[name], last.contexts[name]
        i = ctx0.idx[:: max(1, -(-ctx0.idx.size // MAX_POINTS))]
        r0, r1 = ctx0.r[i] * 1e3, ctx1.r[i] * 1e3
        keys = [("time [s]", sig.t[i]), ("motor velocity [rad/s]", sig.omega[i]),
                ("motor angle mod 2π [rad]", np.mod(sig.theta_f[i], 2 * math.pi)),
                ("table position [mm]", ctx0.screw * sig.theta_f[i] * 1e3)]
        fig, axs = plt.subplots(2, 2, figsize=(11, 7))
        for ax, (label, x) in zip(axs.ravel(), keys, strict=True):
            kw = {"s": 2, "alpha": 0.5} if not label.startswith("time") else {}
            plot = ax.scatter if kw else ax.plot
            plot(x, r0, label="model as given", **(kw or {"lw": 0.7}))
            if d.added:
                plot(x, r1, label="with the findings", **(kw or {"lw": 0.7}))
            ax.set_xlabel(label)
            ax.set_ylabel("torque residual [mN·m]")
            ax.grid(alpha=0.3)
        axs[0, 0].legend()
        save(fig, f"residual_{name}.png", f"axis {name}: torque residual (recorded minus the "
             "model's need) against time, velocity, motor angle and table position")
        fig, axs = plt.subplots(2, 1, figsize=(11, 6), sharex=True)
        cpr = d.measurement.model.axis(name).encoder_counts / (2 * math.pi)
        t = sig.t
        sim = first.figures[name]["_simulation"]
        ends, pred = first.figures[name]["_prediction"]
        axs[0].plot(t, sig.theta * cpr, label="measured", lw=0.8)
        axs[0].plot(t, sim * cpr, label="model simulation", lw=0.8)
        axs[0].set_ylabel("counts")
        axs[0].legend()
        axs[1].plot(t[ends], (sig.theta[ends] - pred) * cpr, lw=0.6,
                    label=f"{d.options.horizon}-step prediction error, model as given")
        if d.added:
            e1, p1 = last.figures[name]["_prediction"]
            axs[1].plot(t[e1], (sig.theta[e1] - p1) * cpr, lw=0.6, label="with the findings")
        axs[1].set_ylabel("counts")
        axs[1].set_xlabel("time [s]")
        axs[1].legend()
        for ax in axs:
            ax.grid(alpha=0.3)
        save(fig, f"trajectory_{name}.png", f"axis {name}: measured against the model driven "
             "by the recorded torque (simulation and k-step prediction)")
    w = out["waterfall"]
    fig, ax = plt.subplots(figsize=(8, 4))
    labels = [x["added"] or "model as given" for x in w]
    ax.bar(range(len(w)), [x["torque_rms_mnm"] for x in w])
    ax.set_xticks(range(len(w)), labels, rotation=15)
    ax.set_ylabel("torque residual RMS [mN·m]")
    ax.grid(alpha=0.3, axis="y")
    save(fig, "waterfall.png", "the error after each finding added")
    _html(directory, out, figs, rounds)
    return directory


def _rounds(rounds: list[dict] | None) -> str:
    """`servohil identify`'s rounds: claims and RMS tracking error per axis."""
    if not rounds:
        return ""
    e = html.escape
    names = list(rounds[0]["axes"])
    head = "".join(f"<th>RMS error {e(n)} [counts]</th>" for n in names)
    rows = "".join(
        f"<tr><td>{r['round']}</td><td>{e(r['model'])}</td>"
        + "".join(f"<td>{r['axes'][n]['rms_error_counts']:.1f}</td>" for n in names)
        + f"<td>{e(', '.join(r['claims']) or 'none')}</td></tr>" for r in rounds)
    return (f"<h2>Identification rounds</h2><table border=1><tr><th>round</th><th>model</th>"
            f"{head}<th>claims</th></tr>{rows}</table>")


def _html(directory: str, out: dict, figs: list[tuple[str, str]],
          rounds: list[dict] | None = None) -> None:
    e = html.escape
    rows = "".join(
        f"<tr><td>{e(f['axis'])}</td><td>{e(f['effect'])}</td><td>{e(json.dumps(f['params']))}"
        f"</td><td>{f['reduction']:.1%}</td><td>{'yes' if f['significant'] else 'no'}</td>"
        f"<td>{e(f['note'])}</td></tr>" for f in out["findings"])
    water = "".join(f"<tr><td>{e(x['added'] or 'model as given')}</td>"
                    f"<td>{x['torque_rms_mnm']:.4f}</td><td>{x['prediction_rms_counts']:.2f}</td>"
                    "</tr>" for x in out["waterfall"])
    b = out["baseline"]
    imgs = "".join(f"<figure><img src='{e(n)}'><figcaption>{e(c)}</figcaption></figure>"
                   for n, c in figs)
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>servohil diagnose</title>
<style>body{{font-family:sans-serif;max-width:1100px;margin:auto}}td,th{{padding:2px 8px}}
img{{max-width:100%}}</style></head><body>
<h1>diagnose {e(out['settings']['log'])}</h1>
<p>model {e(out['settings']['model'])}, {out['settings']['duration_s']:.1f} s.
Baseline: torque residual {b['torque_rms_mnm']:.4f} mN·m RMS, prediction
{b['prediction_rms_counts']:.2f} counts RMS, fit {b['fit_percent']:.1f} %.</p>
{_rounds(rounds)}
<h2>Findings (held-out reduction, best first)</h2>
<table border=1><tr><th>axis</th><th>effect</th><th>parameters</th><th>reduction</th>
<th>claimed</th><th>note</th></tr>{rows}</table>
<h2>Waterfall</h2><table border=1><tr><th>added</th><th>torque RMS [mN·m]</th>
<th>prediction RMS [counts]</th></tr>{water}</table>
<h2>Unexplained</h2><pre>{e(json.dumps(out['unexplained'], indent=1))}</pre>
{imgs}</body></html>"""
    with open(os.path.join(directory, "index.html"), "w", encoding="utf-8") as f:
        f.write(page)
