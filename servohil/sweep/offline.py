"""One run of a sweep: the plant and model with the run's values, the offline loop, its errors.

A task carries everything the run needs (the machine descriptions as TOML documents,
the reference, the settings), so a worker on another host needs no file of ours.  The
plant and model with the run's values are parsed as a description file would be: a
value out of range is the run's error, in the words `servohil simulate` would use.
"""

from __future__ import annotations

import copy
import json
import math
from dataclasses import dataclass
from typing import Any

from servohil import simulation
from servohil.controller import references
from servohil.controller.law import settings_for
from servohil.errors import ServohilError
from servohil.plant import machine
from servohil.sweep import spec as specmod

METRICS = ("x_rms_counts", "x_max_counts", "y_rms_counts", "y_max_counts", "contour_rms_um",
           "contour_max_um")


@dataclass(frozen=True)
class Task:
    """A run as a worker receives it."""

    index: int
    seed: int
    values: dict[str, Any]
    settings: dict[str, Any]  # every run setting, the run's values applied
    docs: dict[str, dict]  # plant, model: TOML documents, the run's values applied
    reference: references.Reference
    source: str


def tasks(spec: specmod.Spec, runs: list[specmod.Run]) -> list[Task]:
    """The runs as tasks: files and references resolved here, once."""
    refs: dict[str, references.Reference] = {}
    out = []
    for run in runs:
        settings = {n: run.values.get(n, spec.setting(n)) for n in specmod.SETTINGS}
        docs = {m: copy.deepcopy(spec.base_docs[m]) for m in specmod.MACHINES}
        for name, value in run.values.items():
            if name in specmod.SETTINGS:
                continue
            m, axis, path = specmod.split_parameter(name)
            for a in specmod.axes_of(docs[m], axis):
                specmod.assign(docs[m]["axes"][a], path, value)
        ref_name = settings["reference"]
        if ref_name not in refs:
            refs[ref_name] = references.get(ref_name)
        out.append(Task(run.index, run.seed, run.values, settings, docs, refs[ref_name],
                        spec.source))
    return out


def run(task: Task) -> dict[str, float]:
    """The run's tracking and contour errors (`METRICS`; NaN where an axis is absent)."""
    s = task.settings
    where = f"{task.source} run {task.index}"
    plant = machine.parse(to_toml(task.docs["plant"]), f"{where}: plant")
    model = machine.parse(to_toml(task.docs["model"]), f"{where}: model")
    common = [a for a in machine.AXIS_NAMES if a in plant.axes and a in model.axes]
    if not common:
        raise ServohilError(f"{where}: the plant and the model share no axis")
    extra = {k: tuple(float(v) for v in s[k]) for k in ("lq_weights", "dob_weights") if s[k]}
    try:
        settings = {name: settings_for(model.axis(name), model.source, s["dob"],
                                       exact_gain=s["dob_gain"] == "exact", delay=s["delay"],
                                       quantize=s["quantize"],
                                       discretisation=s["dob_discretisation"], **extra)
                    for name in common}
    except (TypeError, ValueError) as exc:
        raise ServohilError(f"{where}: {exc}") from None
    duration, substeps = float(s["duration"]), int(s["substeps"])
    if not (duration > 0 and math.isfinite(duration) and substeps > 0):
        raise ServohilError(f"{where}: duration and substeps must be > 0")
    result = simulation.simulate(plant, model, task.reference, settings, duration, substeps,
                                 threads=1)
    summary = result.summary()
    out = dict.fromkeys(METRICS, math.nan)
    for name, a in summary["axes"].items():
        out[f"{name}_rms_counts"] = a["rms_error_counts"]
        out[f"{name}_max_counts"] = a["max_error_counts"]
    if "contour" in summary:
        out["contour_rms_um"] = summary["contour"]["rms_um"]
        out["contour_max_um"] = summary["contour"]["max_um"]
    return out


def controller_label(values: dict[str, Any], settings: dict[str, Any]) -> str:
    """The run's controller in a few words: its DOB and the controller settings that vary."""
    parts = [f"dob {settings['dob'] or 'default'}"]
    parts += [f"{n} {_text(values[n])}" for n in specmod.CONTROLLER if n in values and n != "dob"]
    return ", ".join(parts)


def _text(v: Any) -> str:
    return json.dumps(v) if isinstance(v, list | dict) else str(v)


def to_toml(doc: dict, prefix: str = "") -> str:
    """A machine description document as TOML text (tables, arrays of tables, values)."""
    lines = [f"{k} = {_value(v)}" for k, v in doc.items() if not _is_table(v)]
    for k, v in doc.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            lines += ["", f"[{name}]", to_toml(v, f"{name}.")]
        elif _is_table(v):
            for entry in v:
                lines += ["", f"[[{name}]]", to_toml(entry, f"{name}.")]
    return "\n".join(lines)


def _is_table(v: Any) -> bool:
    return isinstance(v, dict) or (isinstance(v, list) and bool(v)
                                   and all(isinstance(e, dict) for e in v))


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_value(e) for e in v) + "]"
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ("nan" if v != v else ("inf" if v > 0 else
                                                                         "-inf"))
    return repr(v)
