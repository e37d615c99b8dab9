"""A sweep's rows: the CSV table (and Parquet with pyarrow), the summary and its plot."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

SUMMARY_METRICS = (("x_rms_counts", "axis x RMS error [counts]"),
                   ("y_rms_counts", "axis y RMS error [counts]"),
                   ("contour_rms_um", "contour RMS error [µm]"))


def columns(varied: list[str], metrics: tuple[str, ...]) -> list[str]:
    return ["run", "seed", "controller", *varied, *metrics, "error"]


def _cell(v: Any) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return ""
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, list | tuple | dict):
        return json.dumps(v)
    return str(v)


def write_csv(path: Path, names: list[str], rows: list[dict[str, Any]]) -> None:
    """One line per run; floats exactly (repr), lists as JSON, missing or NaN empty."""
    with path.open("w", newline="", encoding="utf-8") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(names)
        for row in rows:
            w.writerow([_cell(row.get(n)) for n in names])


def write_parquet(path: Path, names: list[str], rows: list[dict[str, Any]]) -> bool:
    """The same table as Parquet, if pyarrow is installed (False if not)."""
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return False
    data = {n: [_parquet_value(r.get(n)) for r in rows] for n in names}
    pq.write_table(pa.table(data), path)
    return True


def _parquet_value(v: Any) -> Any:
    if isinstance(v, list | tuple | dict):
        return json.dumps(v)  # one type per column, whatever the values are
    return v


def summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Runs and failures per controller, and each error's median, 90th percentile and max."""
    out: dict[str, Any] = {"runs": len(rows), "failed": sum(bool(r["error"]) for r in rows),
                           "by_controller": {}}
    for label in dict.fromkeys(r["controller"] for r in rows):
        mine = [r for r in rows if r["controller"] == label]
        ok = [r for r in mine if not r["error"]]
        entry: dict[str, Any] = {"runs": len(mine), "failed": len(mine) - len(ok)}
        for metric, _title in SUMMARY_METRICS:
            v = np.array([r[metric] for r in ok], dtype=float)
            v = v[np.isfinite(v)]
            if v.size:
                entry[metric] = {"median": float(np.median(v)),
                                 "p90": float(np.percentile(v, 90)), "max": float(v.max())}
        out["by_controller"][label] = entry
    return out


def plot(path: Path, rows: list[dict[str, Any]], title: str) -> None:
    """Box plots of each error per controller (failed runs left out, counted in the label)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = list(dict.fromkeys(r["controller"] for r in rows))
    shown = [(m, t) for m, t in SUMMARY_METRICS
             if any(not r["error"] and math.isfinite(r[m]) for r in rows)]
    fig, axes = plt.subplots(len(shown) or 1, 1, figsize=(max(6.0, 1.6 * len(labels)),
                                                          2.8 * max(len(shown), 1)),
                             squeeze=False)
    for ax, (metric, name) in zip(axes[:, 0], shown, strict=False):
        data = [[r[metric] for r in rows if r["controller"] == lab and not r["error"]
                 and math.isfinite(r[metric])] for lab in labels]
        ax.boxplot([d or [math.nan] for d in data], showfliers=True)
        ax.set_xticks(range(1, len(labels) + 1))
        ax.set_xticklabels([_tick(lab, rows) for lab in labels], fontsize=8)
        ax.set_ylabel(name)
        if all(d and min(d) > 0 for d in data):
            ax.set_yscale("log")
        ax.grid(True, alpha=0.3)
    axes[0, 0].set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _tick(label: str, rows: list[dict[str, Any]]) -> str:
    mine = [r for r in rows if r["controller"] == label]
    failed = sum(bool(r["error"]) for r in mine)
    text = label.replace(", ", "\n")
    return f"{text}\n({len(mine)} runs" + (f", {failed} failed)" if failed else ")")
