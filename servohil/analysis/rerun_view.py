"""`diagnose --rerun / --rerun-save FILE.rrd`: the report's series streamed to rerun.

Entities per axis A: ``diagnose/A/residual_mnm/model`` and ``.../with_findings`` (the
torque residual), ``diagnose/A/position_counts/measured`` and ``.../reference``,
``diagnose/A/prediction_error_counts``; ``diagnose/A/waterfall_mnm`` (the axis' torque
residual after each round of claims, a bar chart, static).
Timeline ``t``: seconds from the start of the log.  The stream itself (file, spawned
viewer) is the telemetry's `rerun_view.stream`.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from servohil.analysis.report import waterfall_axes
from servohil.errors import ServohilError

if TYPE_CHECKING:
    from servohil.analysis.diagnose import Diagnosis

MAX_POINTS = 50_000


def stream(d: Diagnosis, spawn: bool = False, save: str | None = None) -> None:
    try:
        import rerun as rr

        from servohil.telemetry.rerun_view import stream as open_stream
    except ImportError:
        raise ServohilError("--rerun needs rerun-sdk (pip install rerun-sdk)") from None
    rec = open_stream("servohil diagnose", "diagnose", save=save, spawn=spawn)

    def series(entity, t, values):
        rec.send_columns(entity, indexes=[rr.TimeColumn("t", duration=t)],
                         columns=rr.Scalars.columns(scalars=np.asarray(values, float)))

    first, last = d.rounds[0], d.final
    for name, sig in d.signals.items():
        i = first.contexts[name].idx
        i = i[:: max(1, -(-i.size // MAX_POINTS))]
        t = sig.t[i]
        series(f"diagnose/{name}/residual_mnm/model", t, first.contexts[name].r[i] * 1e3)
        series(f"diagnose/{name}/residual_mnm/with_findings", t, last.contexts[name].r[i] * 1e3)
        cpr = d.measurement.model.axis(name).encoder_counts / (2 * math.pi)
        series(f"diagnose/{name}/position_counts/measured", t, sig.theta[i] * cpr)
        ref = d.measurement.axes[name].reference
        if ref is not None and ref.size == sig.n:
            series(f"diagnose/{name}/position_counts/reference", t, ref[i] * cpr)
        ends, pred = first.figures[name]["_prediction"]
        series(f"diagnose/{name}/prediction_error_counts", sig.t[ends],
               (sig.theta[ends] - pred) * cpr)
    water = waterfall_axes(d)
    for name in d.signals:
        rec.log(f"diagnose/{name}/waterfall_mnm",
                rr.BarChart([w["axes"][name]["torque_rms_mnm"] for w in water]), static=True)
    rec.flush()
