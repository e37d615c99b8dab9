"""`servohil paper`: the seed's figures 4-7 and a table of tracking errors, from our own runs.

Figures 4/5: the exact Riccati observer gains against velocity and their 4th-degree
polynomial fits, both velocity signs, for the symmetric and the asymmetric design.
Figures 6/7: motor angle and reference, and each controller's error in a panel of its own
(counts and µm), for paper1 and paper2, in the seed's case (delay 0, continuous torque)
and the bus's (delay 1, per-mille torque).  Fig. 8 (ours): the circle's contour error as
a ballbar plots it, the radial deviation from the nominal circle on a polar chart.
The table: RMS and max tracking error in counts for DOB none/sym/asym × paper1/paper2 ×
delay 0/1, with continuous torque (the seed) and with the bus's per-mille torque
quantisation, plant always the asymmetric truth; plus the circle's contour error.
"""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.axes import Axes

from servohil import simulation
from servohil.commands import progress
from servohil.controller import dob as dobmod
from servohil.controller import references
from servohil.controller.law import TS, Settings
from servohil.controller.tracking import Run
from servohil.errors import ServohilError
from servohil.plant import machine

FIGURES = ("fig4_5_observer_gain.png", "fig6_paper1.png", "fig7_paper2.png",
           "fig8_circle_contour.png")
DOBS = ("none", "sym", "asym")
REFS = ("paper1", "paper2")
DELAYS = (0, 1)
QUANT = ("none", "shaped")


def _run(plant: machine.Machine, model: machine.Machine, ref: str, dob: str, delay: int,
         quantize: str, duration: float, discretisation: str = "exact") -> Run:
    s = Settings(dob=dob, delay=delay, quantize=quantize, discretisation=discretisation)
    return simulation.simulate(plant, model, references.get(ref), {"x": s, "y": s}, duration)


GAINS = (("K1, position", "[rad/rad]", 1.0), ("K2, velocity", "[1/s]", 1.0),
         ("K3, bristle", "[µm/rad]", 1e6))
"""The observer gain's entries: innovation θ − θ̂ [rad] to each state's correction."""
SEED, BUS = (0, "none"), (1, "shaped")  # (delay, quantize): the seed's case, the bus's
CASES = {SEED: "seed: delay 0, continuous torque", BUS: "bus: delay 1, per-mille torque"}
STYLE = {("sym", SEED): ("tab:blue", "-"), ("sym", BUS): ("tab:cyan", "--"),
         ("asym", SEED): ("tab:orange", "-"), ("asym", BUS): ("tab:brown", "--")}
"""Colour and line per (controller, case): the seed's case is drawn first, the bus's dashed
line on top (the seed's continuous torque chatters into a band that would hide it)."""
ORDER = (("sym", SEED), ("sym", BUS), ("asym", SEED), ("asym", BUS))


def gain_figure(model: machine.Machine, path: Path) -> dict:
    """Fig. 4/5; returns the worst polynomial-fit error per gain relative to its peak."""
    axis = model.axis("x")
    fig, axes = plt.subplots(3, 2, figsize=(11, 8), sharex=True)
    worst: dict = {}
    for col, mode in enumerate(("sym", "asym")):
        d = dobmod.design(axis, mode, TS)
        fit = d.poly_gain(d.grid)
        for j, (label, unit, scale) in enumerate(GAINS):
            ax = axes[j, col]
            ax.plot(d.grid, d.table[:, j] * scale, "-", label="Riccati eq. (16) (fig. 4)")
            ax.plot(d.grid, fit[:, j] * scale, "--",
                    label="4th-degree polynomial per sign (fig. 5)")
            ax.set_ylabel(f"{label} {unit}")
            ax.grid(True, alpha=0.3)
            err = np.max(np.abs(fit[:, j] - d.table[:, j])) / np.max(np.abs(d.table[:, j]))
            worst[f"{mode}_K{j + 1}"] = float(err)
        name = "symmetric" if mode == "sym" else "asymmetric"
        axes[0, col].set_title(f"{name} DOB (seed eq. (13) model)")
        axes[2, col].set_xlabel("motor velocity ω̂ [rad/s]")
    axes[0, 0].legend(fontsize=8)
    fig.suptitle("Figs. 4–5: observer gain K_Ld(ω̂) against velocity, the Riccati solution "
                 "(fig. 4) and its fit (fig. 5); axis x of the model", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return worst


def _um_axis(ax: Axes, um_per_count: float) -> None:
    """A right-hand axis in µm of table travel beside one in encoder counts."""
    ax.secondary_yaxis("right", functions=(lambda c: np.multiply(c, um_per_count),
                                            lambda u: np.divide(u, um_per_count))).set_ylabel(
        "error [µm of table travel]")


def tracking_figure(runs: dict, ref: str, number: int, path: Path, um_per_count: float) -> None:
    """Fig. 6/7: motor angle vs reference, then each controller's error in a panel of its
    own (the asymmetric one's is hundreds of times smaller), the seed's case and the
    bus's, in counts and µm."""
    fig, (top, mid, bottom) = plt.subplots(3, 1, figsize=(10, 9.5), sharex=True,
                                           gridspec_kw={"height_ratios": [1.2, 1, 1]})
    first = runs[("sym", SEED)].axes["x"]
    top.plot(first.t, first.ref, "k-", lw=2.5, alpha=0.35, label="reference")
    for dob, case in ORDER:
        a = runs[(dob, case)].axes["x"]
        color, style = STYLE[(dob, case)]
        label = f"{dob} controller, {CASES[case]}"
        top.plot(a.t, a.data["counts"] * 2 * np.pi / a.cpr, style, color=color, lw=1.2,
                 label=label)
        (mid if dob == "sym" else bottom).plot(a.t, a.error_counts, style, color=color,
                                               lw=0.7, alpha=0.85, label=label)
    top.set_ylabel("motor angle θ [rad]")
    top.set_title(f"Fig. {number}: {ref}, axis x, asymmetric plant (the shipped truth)")
    mid.set_title("symmetric controller (friction model from the positive levels)",
                  fontsize=10)
    bottom.set_title("asymmetric controller", fontsize=10)
    for ax in (mid, bottom):
        ax.set_ylabel("tracking error r − θ [counts]")
        ax.axhline(0.0, color="k", lw=0.5)
        _um_axis(ax, um_per_count)
    bottom.set_xlabel("t [s]")
    for ax in (top, mid, bottom):
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def circle_figure(runs: dict, circle: references.Circle, screw: float, path: Path) -> None:
    """The circle as a ballbar shows it: the measured path's radial deviation from the
    nominal circle [µm] against the angle around its centre, a polar panel per
    controller (their scales differ a hundredfold), the seed's case and the bus's."""
    fig, axes = plt.subplots(1, 2, figsize=(12, 7.2), subplot_kw={"projection": "polar"})
    ref = np.linspace(0, 2 * np.pi, 361)
    for ax, dob in zip(axes, ("sym", "asym"), strict=True):
        deviations = {}
        for case in (SEED, BUS):
            x, y = runs[(dob, case)].axes["x"], runs[(dob, case)].axes["y"]
            # X = A sin ωt, Y = A (1 − cos ωt): the centre is (0, A), the radius A
            px = x.data["counts"] * 2 * np.pi / x.cpr
            py = y.data["counts"] * 2 * np.pi / y.cpr - circle.amplitude
            deviations[case] = (np.arctan2(py, px),
                                (np.hypot(px, py) - circle.amplitude) * screw * 1e6)
        span = max(float(np.max(np.abs(d))) for _phi, d in deviations.values()) * 1.15
        ax.set_rorigin(-2.0 * span)  # the nominal circle halfway out: both signs show
        ax.set_ylim(-span, span)
        ax.plot(ref, np.zeros_like(ref), "k-", lw=0.8, label="nominal circle (0 µm)")
        for case, (phi, d) in deviations.items():
            color, style = STYLE[(dob, case)]
            ax.plot(phi, d, style, color=color, lw=0.7, alpha=0.85, label=CASES[case])
        ax.set_theta_zero_location("E")
        ticks = [r for r in ax.get_yticks() if -span <= r <= span]
        ax.set_yticks(ticks, labels=[])  # labelled below, on a white ground over the trace
        for r in ticks:
            ax.text(np.deg2rad(112.5), r, f"{r:g}", fontsize=8, ha="center", va="center",
                    zorder=5, bbox={"facecolor": "white", "alpha": 0.8, "edgecolor": "none",
                                    "pad": 0.5})
        name = "symmetric" if dob == "sym" else "asymmetric"
        ax.set_title(f"{name} controller: radial deviation [µm]", pad=22)
        ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.06))
    fig.suptitle(f"Circle of radius {circle.amplitude * screw * 1e6:.0f} µm of table "
                 "travel, counter-clockwise from the bottom (270°), one turn in "
                 f"{2 * np.pi / circle.omega:.0f} s: the contour error as a ballbar plots it "
                 "(outward positive)", fontsize=10)
    fig.tight_layout(rect=(0, 0.03, 1, 0.95))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _cases(duration: float) -> list[tuple]:
    """Every simulation of the table: (kind, reference, dob, delay, quantize, disc)."""
    out = []
    for ref in REFS:
        for dob in DOBS:
            for delay in DELAYS:
                out += [("tracking", ref, dob, delay, q, "exact") for q in QUANT]
                out.append(("tracking", ref, dob, delay, "none", "seed"))
    for dob in DOBS:
        for delay in DELAYS:
            out += [("circle", "circle", dob, delay, q, "exact") for q in QUANT]
    return out


def reproduce(out: str, duration: float = 30.0) -> dict:
    out_dir = Path(out)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ServohilError(f"{out}: cannot create output directory: {exc}") from None
    plant = machine.load("plant")
    model = machine.load("model")
    runs: dict[tuple, Run] = {}
    cases = _cases(duration)
    with progress.ticker(len(cases) + 4, "simulations and figures") as tick:
        for case in cases:
            _kind, ref, dob, delay, q, disc = case
            runs[case] = _run(plant, model, ref, dob, delay, q, duration, disc)
            tick(note=f"{ref}, DOB {dob}, delay {delay}, torque {q}"
                      + (", seed's DOB model" if disc == "seed" else ""))
        rows, circle = [], []
        for ref in REFS:
            for dob in DOBS:
                for delay in DELAYS:
                    row = {"reference": ref, "dob": dob, "delay": delay}
                    for q in QUANT:
                        s = runs[("tracking", ref, dob, delay, q, "exact")].summary()
                        row[f"rms_counts_{q}"] = s["axes"]["x"]["rms_error_counts"]
                        row[f"max_counts_{q}"] = s["axes"]["x"]["max_error_counts"]
                    seed = runs[("tracking", ref, dob, delay, "none", "seed")].summary()
                    row["rms_counts_seed_dob"] = seed["axes"]["x"]["rms_error_counts"]
                    rows.append(row)
        for dob in DOBS:
            for delay in DELAYS:
                row = {"dob": dob, "delay": delay}
                for q in QUANT:
                    summary = runs[("circle", "circle", dob, delay, q, "exact")].summary()
                    row[f"rms_um_{q}"] = summary["contour"]["rms_um"]
                    row[f"max_um_{q}"] = summary["contour"]["max_um"]
                    row[f"rms_counts_x_{q}"] = summary["axes"]["x"]["rms_error_counts"]
                circle.append(row)
        gain_fit = gain_figure(model, out_dir / FIGURES[0])
        tick(note="figs. 4-5")
        x = plant.axis("x")
        um_per_count = x.screw_constant * 2 * np.pi / x.encoder_counts * 1e6
        for number, ref in ((6, "paper1"), (7, "paper2")):
            tracking_figure({(dob, case): runs[("tracking", ref, dob, *case, "exact")]
                             for dob in ("sym", "asym") for case in (SEED, BUS)}, ref, number,
                            out_dir / f"fig{number}_{ref}.png", um_per_count)
            tick(note=f"fig. {number}")
        circle_figure({(dob, case): runs[("circle", "circle", dob, *case, "exact")]
                       for dob in ("sym", "asym") for case in (SEED, BUS)},
                      references.Circle(name="circle"), x.screw_constant,
                      out_dir / FIGURES[3])
        tick(note="the circle")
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
