"""Diagnose many recorded runs through the sweep engine: which effects were claimed how often.

`diagnose_all(paths)` runs `analysis.diagnose` on each log (a run directory or a
controller ``.mcap``), on the local cores or a Dask cluster as `engine.run_all` does, and
`claimed_counts` tallies the claimed (significant) effects per axis over the logs that
were diagnosed.  A log that cannot be read or diagnosed is that log's error, not the
batch's.  For ``servohil diagnose DIRECTORY``: `run_logs(directory)` lists the logs.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from servohil.sweep import engine
from servohil.telemetry.run_dir import CONTROLLER_FILE


@dataclass(frozen=True)
class LogTask:
    """One log to diagnose; ``model_text`` (TOML) overrides the model the log recorded."""

    path: str
    model_text: str | None = None
    options: dict[str, Any] = field(default_factory=dict)  # analysis.diagnose.Options fields


def run_logs(directory: str | Path) -> list[Path]:
    """The run directories (holding a controller log) under ``directory``, sorted."""
    root = Path(directory)
    return sorted({p.parent for p in root.rglob(CONTROLLER_FILE)})


def diagnose_one(task: LogTask) -> dict[str, Any]:
    """The diagnosis of one log as `Diagnosis.to_json` gives it (runs in a worker)."""
    from servohil.analysis.diagnose import Options, diagnose
    from servohil.analysis.logs import measurement_from_log
    from servohil.plant import machine

    model = machine.parse(task.model_text, "model") if task.model_text else None
    return diagnose(measurement_from_log(task.path, model), Options(**task.options)).to_json()


def diagnose_all(paths: Sequence[str | Path], model_text: str | None = None,
                 options: dict[str, Any] | None = None,
                 **where: Any) -> list[engine.Outcome]:
    """Every log diagnosed; ``where``: `engine.run_all`'s workers, scheduler, progress."""
    tasks = [LogTask(str(p), model_text, dict(options or {})) for p in paths]
    return engine.run_all(diagnose_one, tasks, **where)


def claimed_counts(outcomes: list[engine.Outcome]) -> dict[str, Any]:
    """How many logs claimed each (effect, axis), out of how many were diagnosed."""
    counts: Counter[tuple[str, str]] = Counter()
    for o in outcomes:
        if o.error is None:
            counts.update({(f["effect"], f["axis"]) for f in o.value["findings"]
                           if f["significant"]})
    return {"logs": len(outcomes), "diagnosed": sum(o.error is None for o in outcomes),
            "failed": {o.index: o.error for o in outcomes if o.error is not None},
            "claimed": [{"effect": e, "axis": a, "logs": n}
                        for (e, a), n in sorted(counts.items(), key=lambda kv: (-kv[1], kv[0]))]}
