"""The run summaries of `control` and `run`, as text for a person.

Every figure with its unit (counts of the encoder, µm of table travel, µs, mN·m), the
missed cycles as a count and a share, frames in words, and a warning line for what a
person should not overlook: a SYNC later than a whole period, missed or bridged cycles,
lost or malformed frames.
"""

from __future__ import annotations

import ipaddress
import os

from servohil.errors import ServohilError
from servohil.protocol.bus import parse_bus_spec
from servohil.protocol.multicast import MULTICAST_GROUP_PREFIX

FRAME_NAMES = {"sync": "SYNC", "rpdo1": "RPDO1", "tpdo1": "TPDO1", "nmt": "NMT",
               "sdo_rx": "SDO request", "sdo_tx": "SDO response", "emcy": "EMCY",
               "heartbeat": "heartbeat"}


def _n(count: int, word: str) -> str:
    return f"{count:,} {word}{'' if count == 1 else 's'}"


def _bus(spec: str) -> str:
    """A bus spec as a person reads it (a run's own multicast group is noise)."""
    try:
        interface, channel, _options = parse_bus_spec(spec)
        own = (interface == "udp_multicast" and channel is not None
               and int(ipaddress.IPv6Address(channel)) >> 80 == MULTICAST_GROUP_PREFIX)
    except (ServohilError, ValueError):
        return spec
    return "udp_multicast (its own host-local group)" if own else spec


def _frames(counts: dict) -> str:
    return ", ".join(_n(v, FRAME_NAMES.get(k, k)) for k, v in sorted(counts.items()) if v)


def _settings(s: dict) -> str:
    st = s["settings"]
    dobs = sorted(set(st.get("dob", {}).values()))
    return (f"{st['reference']}, {st.get('duration_s', 0):g} s, {st['clock']} clock; "
            f"model: {st.get('model', '?')}, DOB {'/'.join(dobs) or '?'}, torque "
            f"{st.get('quantize', '?')}")


def _drives(s: dict) -> str:
    """The drives found, those alike in one part: node → axis, resolution, torques."""
    limits = s["settings"].get("torque_limit_nm", {})
    groups: dict[str, list[str]] = {}
    for d in s["drives"]:
        limit = limits.get(d["axis"])
        what = (f"{d['counts_per_rev']:,} counts/rev, rated torque {d['rated_torque_mNm']:,} "
                "mN·m" + (f", our limit {limit * 1e3:,.0f} mN·m" if limit is not None else ""))
        groups.setdefault(what, []).append(f"node {d['node_id']} → {d['axis']}")
    return "drives: " + "; ".join(f"{', '.join(nodes)}: {what}" for what, nodes in groups.items())


def shown_dir(path: str) -> str:
    """A directory as a person reads it: relative to here if under here."""
    rel = os.path.relpath(path)
    return (path if rel.startswith("..") else rel) + "/"


def summary_text(s: dict) -> str:
    """The controller's summary (as `control --json` prints it) in a few lines for a person."""
    lines = [_settings(s)]
    for name, a in s.get("axes", {}).items():
        um = (f" = {a['rms_error_um']:.3f} µm" if "rms_error_um" in a else "",
              f" = {a['max_error_um']:.3f} µm" if "max_error_um" in a else "")
        lines.append(f"  axis {name}: tracking error RMS {a['rms_error_counts']:.1f} counts"
                     f"{um[0]}, max {a['max_error_counts']:.1f} counts{um[1]}")
    if s.get("drives"):
        lines.append("  " + _drives(s))
    if "contour" in s:
        c = s["contour"]
        lines.append(f"  contour error: RMS {c['rms_um']:.3f} µm, max {c['max_um']:.3f} µm "
                     "of table travel")
    warnings: list[str] = []
    tm = s.get("timing")
    if tm:
        lines += _timing(s, tm, warnings)
    lines.append(f"  bus: {_bus(s.get('bus') or s['settings']['bus'])}")
    if s.get("bus_load"):
        b = s["bus_load"]
        lines.append(f"  bus load {100 * b['load']:.1f} % of {b['bitrate'] / 1000:g} kbit/s "
                     f"({b['bitrate_source']}, worst-case bit stuffing)")
    if s.get("stop_reason"):
        lines.append(f"  stopped: {s['stop_reason']}")
    for problem in s.get("stop_problems", []):
        warnings.append(f"while stopping: {problem}")
    frames = s.get("frames", {})
    bad = frames.get("bad") or frames.get("controller", {}).get("bad") or {}
    if sum(bad.values()):
        warnings.append(f"{_n(sum(bad.values()), 'malformed frame')} received "
                        f"({', '.join(f'{v} {k}' for k, v in sorted(bad.items()))})")
    lines += [f"warning: {w}" for w in warnings]
    return "\n".join(lines)


def _timing(s: dict, tm: dict, warnings: list[str]) -> list[str]:
    cycles, missed = tm["cycles"], tm["missed_cycles"]
    share = 100.0 * missed / cycles if cycles else 0.0
    if tm["clock"] == "realtime":
        pe = tm["period_error_us"]
        loop = (f"  loop: {cycles:,} cycles of 1 ms; SYNC late by p50 {pe['p50']:.1f} µs, "
                f"p99 {pe['p99']:.1f} µs, max {pe['max']:,.0f} µs")
        if pe["max"] > 1000.0:
            warnings.append(f"a SYNC went out {pe['max'] / 1000:.1f} ms late, more than one "
                            "period: the machine held the controller up (other load?)")
    else:
        speed = tm.get("speed_vs_realtime")
        loop = (f"  loop: {cycles:,} cycles in {tm['wall_s']:.1f} s"
                + (f", {speed:.1f}× real time" if speed else "")
                + f"; period p50 {tm['period_us']['p50']:.0f} µs")
    loop += f"; compute p99 {tm['compute_us']['p99']:.0f} µs"
    out = [loop]
    bridged, late = s.get("bridged_tpdo", 0), s.get("late_tpdo", 0)
    out.append(f"  missed cycles: {missed:,} of {cycles:,} ({share:.2f} %); TPDOs bridged "
               f"{bridged:,}, late {late:,}")
    if missed:
        warnings.append(f"{_n(missed, 'cycle')} missed ({share:.2f} %)"
                        + (f", {_n(bridged, 'TPDO')} bridged from the observer" if bridged
                           else ""))
    return out


def withheld_late(s: dict) -> int:
    """The TPDOs the emulator of a `run` withheld, their SYNCs handled too late."""
    return s.get("frames", {}).get("emulator", {}).get("sent", {}).get("tpdo_withheld_late", 0)


def late_answers(s: dict) -> str | None:
    """What the emulator's count of SYNCs it answered too late says (`run`, where both
    sides are ours): the machine, not a drive, lost those cycles."""
    n = withheld_late(s)
    if not n:
        return None
    return (f"the emulator withheld {_n(n, 'TPDO')}, their SYNCs handled too late for an "
            "answer to count: the machine did not let it keep 1 kHz (other load, or a busy "
            "VM host)")


def run_text(s: dict) -> str:
    """`run`'s summary: the controller's, then both sides' frames and where it recorded."""
    lines = summary_text(s).splitlines()
    body = [ln for ln in lines if not ln.startswith("warning:")]
    warnings = [ln for ln in lines if ln.startswith("warning:")]
    frames = s.get("frames", {})
    lost = frames.get("lost", {})
    c2e = {k: v for k, v in lost.get("controller_to_emulator", {}).items() if v}
    e2c = {k: v for k, v in lost.get("emulator_to_controller", {}).items() if v}
    sent = frames.get("controller", {}).get("sent", {})
    got = frames.get("controller", {}).get("received", {})
    line = (f"  frames: controller sent {sum(sent.values()):,}, received "
            f"{sum(got.values()):,}; ")
    if not c2e and not e2c:
        line += "none lost either way"
    else:
        line += "lost " + "; ".join(
            f"{what} {_frames(d)}" for what, d in (("controller → emulator", c2e),
                                                   ("emulator → controller", e2c)) if d)
        warnings.append("warning: frames were lost on the bus (see the frames line)")
    late = late_answers(s)
    if late:
        warnings.append(f"warning: {late}")
    body.append(line)
    if s.get("log_dir"):
        body.append(f"  recorded to {shown_dir(s['log_dir'])} (controller.mcap, emulator.mcap)")
    return "\n".join(body + warnings)
