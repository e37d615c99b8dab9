"""`servohil paper`: the seed's figures 4-7 and a table of tracking errors, from our own runs.

Figures 4/5: the exact Riccati observer gains against velocity and their 4th-degree
polynomial fits, both velocity signs, for the symmetric and the asymmetric design.
Figures 6/7: motor angle and reference (and the error) under the symmetric and the
asymmetric controller for paper1 and paper2.  The table: RMS and max tracking error
in counts for DOB none/sym/asym × paper1/paper2 × delay 0/1, with continuous torque
(the seed) and with the bus's per-mille torque quantisation, plant always the
asymmetric truth; plus the circle's contour error.
"""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from servohil import simulation
from servohil.controller import dob as dobmod
from servohil.controller import references
from servohil.controller.law import TS, Settings
from servohil.errors import ServohilError
from servohil.plant import machine

DOBS = ("none", "sym", "asym")
REFS = ("paper1", "paper2")
DELAYS = (0, 1)
QUANT = ("none", "shaped")


def _run(plant, model, ref: str, dob: str, delay: int, quantize: str, duration: float,
         discretisation: str = "exact"):
    s = Settings(dob=dob, delay=delay, quantize=quantize, discretisation=discretisation)
    return simulation.simulate(plant, model, references.get(ref), {"x": s, "y": s}, duration)


def gain_figure(model: machine.Machine, path: Path) -> dict:
    """Fig. 4/5; returns the worst polynomial-fit error per gain relative to its peak."""
    axis = model.axis("x")
    fig, axes = plt.subplots(3, 2, figsize=(11, 8), sharex=True)
    worst: dict = {}
    for col, mode in enumerate(("sym", "asym")):
        d = dobmod.design(axis, mode, TS)
        fit = d.poly_gain(d.grid)
        for j, label in enumerate(("K1 (position)", "K2 (velocity)", "K3 (bristle)")):
            ax = axes[j, col]
            ax.plot(d.grid, d.table[:, j], "-", label="Riccati eq. (16)")
            ax.plot(d.grid, fit[:, j], "--", label="4th-degree polynomial per sign")
            ax.set_ylabel(label)
            ax.grid(True, alpha=0.3)
            err = np.max(np.abs(fit[:, j] - d.table[:, j])) / np.max(np.abs(d.table[:, j]))
            worst[f"{mode}_K{j + 1}"] = float(err)
        axes[0, col].set_title(f"{mode} DOB observer gain, seed eq. (13) model (fig. 4/5)")
        axes[2, col].set_xlabel("velocity ω̂ [rad/s]")
    axes[0, 0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return worst


def tracking_figure(runs: dict, ref: str, number: int, path: Path) -> None:
    """Fig. 6/7: motor angle vs reference, and the error, for sym and asym controllers."""
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(10, 7), sharex=True)
    first = runs["sym"].axes["x"]
    top.plot(first.t, first.ref, "k-", lw=1.0, label="reference")
    for dob, style in (("sym", "-"), ("asym", "--")):
        a = runs[dob].axes["x"]
        top.plot(a.t, a.data["counts"] * 2 * np.pi / a.cpr, style, label=f"{dob} controller")
        bottom.plot(a.t, a.error_counts, style, label=f"{dob} controller")
    top.set_ylabel("motor angle θ [rad]")
    top.set_title(f"fig. {number}: {ref}, asymmetric plant, delay 0, continuous torque")
    bottom.set_ylabel("tracking error [counts]")
    bottom.set_xlabel("t [s]")
    for ax in (top, bottom):
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def reproduce(out: str, duration: float = 30.0) -> dict:
    out_dir = Path(out)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ServohilError(f"{out}: cannot create output directory: {exc}") from None
    plant = machine.load("plant")
    model = machine.load("model")
    rows = []
    figure_runs: dict[str, dict] = {ref: {} for ref in REFS}
    for ref in REFS:
        for dob in DOBS:
            for delay in DELAYS:
                row = {"reference": ref, "dob": dob, "delay": delay}
                for q in QUANT:
                    run = _run(plant, model, ref, dob, delay, q, duration)
                    s = run.summary()["axes"]["x"]
                    row[f"rms_counts_{q}"] = s["rms_error_counts"]
                    row[f"max_counts_{q}"] = s["max_error_counts"]
                    if delay == 0 and q == "none":
                        figure_runs[ref][dob] = run
                seed = _run(plant, model, ref, dob, delay, "none", duration, "seed")
                row["rms_counts_seed_dob"] = seed.summary()["axes"]["x"]["rms_error_counts"]
                rows.append(row)
    circle = []
    for dob in DOBS:
        for delay in DELAYS:
            row = {"dob": dob, "delay": delay}
            for q in QUANT:
                summary = _run(plant, model, "circle", dob, delay, q, duration).summary()
                row[f"rms_um_{q}"] = summary["contour"]["rms_um"]
                row[f"max_um_{q}"] = summary["contour"]["max_um"]
                row[f"rms_counts_x_{q}"] = summary["axes"]["x"]["rms_error_counts"]
            circle.append(row)
    gain_fit = gain_figure(model, out_dir / "fig4_5_observer_gain.png")
    tracking_figure(figure_runs["paper1"], "paper1", 6, out_dir / "fig6_paper1.png")
    tracking_figure(figure_runs["paper2"], "paper2", 7, out_dir / "fig7_paper2.png")
    table = {"duration_s": duration, "plant": "asymmetric truth (shipped plant)",
             "tracking": rows, "circle_contour": circle,
             "gain_fit_max_error_relative": gain_fit}
    (out_dir / "table.json").write_text(json.dumps(table, indent=2, sort_keys=True))
    (out_dir / "table.md").write_text(markdown(table) + "\n")
    return table


def markdown(table: dict) -> str:
    lines = [
        f"Tracking error [encoder counts], asymmetric plant, {table['duration_s']:g} s runs; "
        "'continuous' = the seed's unquantised torque, 'bus' = per-mille torque steps "
        "with error feedback; DOB model discretised exactly (ours), last column with the "
        "seed's eq. (13) discretisation and continuous torque.",
        "",
        "| reference | DOB | delay | RMS continuous | max continuous | RMS bus | max bus "
        "| RMS seed eq. (13) |",
        "|---|---|---|---:|---:|---:|---:|---:|",
    ]
    for r in table["tracking"]:
        lines.append(f"| {r['reference']} | {r['dob']} | {r['delay']} | "
                     f"{r['rms_counts_none']:.2f} | {r['max_counts_none']:.1f} | "
                     f"{r['rms_counts_shaped']:.2f} | {r['max_counts_shaped']:.1f} | "
                     f"{r['rms_counts_seed_dob']:.2f} |")
    lines += ["", "Circle, contour error [µm of table travel] and X tracking error [counts] "
              "(a table that never moves sits on the circle's start point: its contour error "
              "is small while its tracking error is the circle's size):", "",
              "| DOB | delay | RMS continuous | max continuous | RMS bus | max bus "
              "| X RMS continuous | X RMS bus |",
              "|---|---|---:|---:|---:|---:|---:|---:|"]
    for r in table["circle_contour"]:
        lines.append(f"| {r['dob']} | {r['delay']} | {r['rms_um_none']:.4f} | "
                     f"{r['max_um_none']:.4f} | {r['rms_um_shaped']:.4f} | "
                     f"{r['max_um_shaped']:.4f} | {r['rms_counts_x_none']:.1f} | "
                     f"{r['rms_counts_x_shaped']:.1f} |")
    return "\n".join(lines)
