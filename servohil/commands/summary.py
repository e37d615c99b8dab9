"""The run summaries of `control` and `run`, as text for a person."""

from __future__ import annotations


def summary_text(s: dict) -> str:
    """The controller's summary (as `control --json` prints it) in a few lines for a person."""
    lines = [f"{s['settings']['reference']}, {s['settings']['clock']}, bus {s['settings']['bus']}"]
    for name, a in s.get("axes", {}).items():
        lines.append(f"  axis {name}: RMS error {a['rms_error_counts']:.2f} counts, "
                     f"max {a['max_error_counts']:.1f} counts")
    if "contour" in s:
        lines.append(f"  contour error: RMS {s['contour']['rms_um']:.4f} um, "
                     f"max {s['contour']['max_um']:.4f} um")
    tm = s.get("timing")
    if tm:
        key = "period_error_us" if tm["clock"] == "realtime" else "period_us"
        lines.append(f"  {tm['cycles']} cycles, {key} p50 {tm[key]['p50']:.1f} p99 "
                     f"{tm[key]['p99']:.1f} max {tm[key]['max']:.1f}, compute p99 "
                     f"{tm['compute_us']['p99']:.1f} us, missed {tm['missed_cycles']}, "
                     f"{tm['speed_vs_realtime'] or 0:.1f}x real time")
    if s.get("bus_load"):
        b = s["bus_load"]
        lines.append(f"  bus load {100 * b['load']:.1f} % of {b['bitrate'] / 1000:g} kbit/s "
                     f"({b['bitrate_source']}, worst-case bit stuffing)")
    if s.get("stop_reason"):
        lines.append(f"  stopped: {s['stop_reason']}")
    return "\n".join(lines)

