"""Soak: a long realtime two-process run with 1 % TPDO loss; memory, exits, every frame.

Run: ``.venv/bin/python bench/soak.py [--duration 600] [--loss 0.01] [--warmup 30]
[--interval 5] [--log-dir DIR] [--json]``.

Starts ``servohil run --clock realtime --fault loss=P`` and, every ``--interval`` s,
reads the resident memory (VmRSS in /proc/PID/status) of the emulator and the
controller, found as the run's children in /proc (and of the writer process each of
them forks for its recording).  At the end it prints:

- RSS of each process after the warm-up and at the last sample while the loop runs
  (within the run's duration of its start), the growth in %, and whether it is ≤ 5 %
  (the bound; the recording writers are shown, not judged); and the peak, the
  end-of-run summary's transient arrays included;
- the exit code of the run (the controller's), its stop reason, and any traceback;
- the frames of both directions from the two logs, by class: sent by one side (those
  sent before the other had started are told apart: boot-ups), received by the other,
  lost on the way.  For the TPDOs also: due (one per drive per SYNC the emulator took),
  dropped by the injected loss (its ``fault_injected`` events) or withheld because the
  emulator handled the SYNC late (``tpdo_withheld``); and on the controller's side per
  control cycle: measured, or bridged.  A bridged cycle is an injected loss, a withheld
  or late TPDO (counted by the controller; one that arrived before its SYNC went out is
  refused, ``tpdo_late``), or one lost on the way; the remainder of that sum is printed
  as ``unaccounted`` (0: every frame accounted for).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from collections import Counter

import numpy as np

GROWTH_LIMIT_PERCENT = 5.0
ROLES = ("emulator", "controller", "emulator writer", "controller writer")


def _children(pid: int) -> list[int]:
    out: list[int] = []
    try:
        tasks = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return out
    for task in tasks:
        try:
            with open(f"/proc/{pid}/task/{task}/children") as f:
                out += [int(c) for c in f.read().split()]
        except OSError:
            continue
    return out


def _cmdline(pid: int) -> list[str]:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return [a.decode(errors="replace") for a in f.read().split(b"\0") if a]
    except OSError:
        return []


def _rss_kib(pid: int) -> int | None:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def _processes(run_pid: int) -> dict[str, int]:
    """role -> pid of the run's emulator and controller, and of the writer each forked."""
    found: dict[str, int] = {}
    for pid in _children(run_pid):
        args = _cmdline(pid)
        role = ("emulator" if "emulate" in args else "controller" if "control" in args
                else None)
        if role is None:
            continue
        found[role] = pid
        writers = _children(pid)
        if writers:
            found[f"{role} writer"] = writers[0]
    return found


def _soak(args: argparse.Namespace) -> tuple[dict, dict, str, int]:
    """Run, sampling RSS; (samples per role, the run's JSON, its stderr, exit code)."""
    cmd = [sys.executable, "-m", "servohil", "run", "--clock", "realtime", "--duration",
           str(args.duration), "--fault", f"loss={args.loss}", "--json"]
    if args.log_dir:
        cmd += ["--log-dir", args.log_dir]
    if args.max_missing:
        cmd += ["--max-missing", str(args.max_missing)]
    if args.timeout_periods:
        cmd += ["--timeout-periods", str(args.timeout_periods)]
    t0 = time.monotonic()
    run = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    samples: dict[str, list[tuple[float, int]]] = {r: [] for r in ROLES}
    pids: dict[str, int] = {}
    try:
        while True:
            try:
                out, err = run.communicate(timeout=args.interval)
                break
            except subprocess.TimeoutExpired:
                pass
            for role, pid in _processes(run.pid).items():
                pids.setdefault(role, pid)
            now = time.monotonic() - t0
            for role, pid in pids.items():
                rss = _rss_kib(pid)
                if rss is not None:
                    samples[role].append((now, rss))
            if now > args.duration * 3 + 300:
                run.kill()
                out, err = run.communicate()
                err += "\nsoak: the run took far longer than its duration; killed"
                break
    finally:
        if run.poll() is None:
            run.kill()
            run.wait()
    summary = json.loads(out) if out.strip() else {}
    return {r: s for r, s in samples.items() if s}, summary, err, run.returncode


def _memory(samples: dict, warmup: float, duration: float) -> dict:
    """RSS after the warm-up and at the last sample within ``duration`` of the start (the
    control loop still running: the run's start-up comes first), the growth between; and
    the largest sample, the end-of-run summary included (its arrays are transient)."""
    out = {}
    for role, s in samples.items():
        t = np.array([x[0] for x in s])
        rss = np.array([x[1] for x in s])
        after = np.flatnonzero(t >= warmup)
        during = np.flatnonzero(t <= duration)
        if not after.size or during[-1] < after[0]:
            out[role] = {"samples": len(s), "note": "ended before the warm-up"}
            continue
        warm, end = int(rss[after[0]]), int(rss[during[-1]])
        out[role] = {"samples": len(s), "warm_t_s": float(t[after[0]]), "warm_kib": warm,
                     "end_t_s": float(t[during[-1]]), "end_kib": end,
                     "max_kib": int(rss.max()), "max_t_s": float(t[int(rss.argmax())]),
                     "growth_percent": 100.0 * (end - warm) / warm}
    return out


def _classes(ch, select: np.ndarray | None = None) -> Counter:
    """Frames of a /can/tx or /can/rx channel by CANopen class (those ``select`` picks)."""
    from servohil.controller.busio import cob_class

    ids = np.asarray(ch["id"], dtype=np.int64)
    ids, counts = np.unique(ids if select is None else ids[select], return_counts=True)
    out: Counter = Counter()
    for cob, n in zip(ids.tolist(), counts.tolist(), strict=True):
        out[cob_class(cob)] += n
    return out


def _frames(log_dir: str, summary: dict) -> dict:
    """Both directions by class from the two logs, and the TPDOs frame by frame."""
    from servohil.telemetry import reader

    ctl = reader.read(os.path.join(log_dir, "controller.mcap"))
    emu = reader.read(os.path.join(log_dir, "emulator.mcap"))
    out: dict = {"logs": {"controller": {"finished": ctl.finished, "problems": ctl.problems},
                          "emulator": {"finished": emu.finished, "problems": emu.problems}}}
    for name, tx, rx in (("controller_to_emulator", ctl, emu),
                         ("emulator_to_controller", emu, ctl)):
        frames = tx["/can/tx"]
        early = frames.log_time < rx.start_ns  # the other side was not listening yet
        sent, received = _classes(frames), _classes(rx["/can/rx"])
        before = _classes(frames, early)
        out[name] = {c: {"sent": sent[c], "before_the_receiver_started": before[c],
                         "received": received[c],
                         "lost_on_the_way": sent[c] - before[c] - received[c]}
                     for c in sorted(set(sent) | set(received))}
    out["tpdo"] = _tpdo_accounting(ctl, emu, summary)
    return out


def _emulator_tpdos(emu) -> tuple[dict, dict, dict]:
    """Per drive, in the order sent: (SYNC number answered, data) of every TPDO; the SYNC
    numbers whose TPDO the injected loss dropped; and those whose TPDO the emulator
    withheld because it handled the SYNC too late (``tpdo_withheld`` events).  File order
    dates them: the emulator logs each SYNC as it takes it, then its events and TPDOs."""
    rx, tx, ev = emu["/can/rx"], emu["/can/tx"], emu["/emulator/events"]
    items = [(int(q), 0, 0, b"") for q, cob in zip(rx.sequence, rx["id"], strict=True)
             if cob == 0x080]
    items += [(int(q), 1, int(cob) & 0x7F, bytes(d))
              for q, cob, d in zip(tx.sequence, tx["id"], tx["data"], strict=True)
              if int(cob) & 0x780 == 0x180]
    items += [(int(q), 2, int(d["node"]), b"")
              for q, d in zip(ev.sequence, ev.data, strict=True)
              if d["name"] == "fault_injected" and d["detail"].startswith("TPDO")
              and "loss" in d["detail"]]
    items += [(int(q), 3, int(d["node"]), b"")
              for q, d in zip(ev.sequence, ev.data, strict=True)
              if d["name"] == "tpdo_withheld"]
    sent: dict[int, list[tuple[int, bytes]]] = {}
    lost: dict[int, list[int]] = {}
    withheld: dict[int, list[int]] = {}
    sync = 0
    for _q, kind, node, data in sorted(items):
        if kind == 0:
            sync += 1
        elif kind == 1:
            sent.setdefault(node, []).append((sync, data))
        elif kind == 2:
            lost.setdefault(node, []).append(sync)
        else:
            withheld.setdefault(node, []).append(sync)
    return sent, lost, withheld


def _controller_use(ctl, answered: dict[int, list[int]], first: int, cycles: int) -> dict:
    """What the controller did with every TPDO it received, replayed in file order (the
    order it did it): the first TPDO of a drive after a SYNC and before that cycle's RPDO
    to the same drive (it serves each axis as its TPDO arrives) is the cycle's
    measurement, a further one is ignored, one after that RPDO (the drive was served or
    bridged) is late.  ``answered`` (from the emulator's log: the SYNC each TPDO answered,
    in order) tells a measurement on time from a stale one (an older SYNC's TPDO)."""
    tx, rx, ev = ctl["/can/tx"], ctl["/can/rx"], ctl["/controller/events"]
    items = [(int(q), 0 if cob == 0x080 else 1, int(cob) & 0x7F)
             for q, cob in zip(tx.sequence, tx["id"], strict=True)
             if cob == 0x080 or int(cob) & 0x780 == 0x200]
    items += [(int(q), 2, int(cob) & 0x7F)
              for q, cob in zip(rx.sequence, rx["id"], strict=True)
              if int(cob) & 0x780 == 0x180]
    marks = [(int(q), 3, int(d["node"])) for q, d in zip(ev.sequence, ev.data, strict=True)
             if d["name"] == "tpdo_late"]
    # the controller's tpdo_late event follows the TPDO it refused (one that arrived
    # before the cycle's SYNC went out): mark that reception
    refused: set[int] = set()
    last_rx: dict[int, int] = {}
    for q, kind, node in sorted(items + marks):
        if kind == 2:
            last_rx[node] = q
        elif kind == 3 and node in last_rx:
            refused.add(last_rx.pop(node))
    fate: dict[tuple[int, int], str] = {}  # (node, SYNC answered) -> what became of it
    used: dict[tuple[int, int], int] = {}  # (node, the cycle's SYNC) -> SYNC answered
    count: Counter = Counter()
    stale: Counter = Counter()  # SYNCs behind -> measurements
    index: Counter = Counter()
    sync, open_, got = 0, set(), set()  # open_: drives not yet served this cycle
    nodes = set(answered)
    for q, kind, node in sorted(items):
        if kind == 0:
            sync, open_, got = sync + 1, set(nodes), set()
            continue
        if kind == 1:
            open_.discard(node)
            continue
        collecting = node in open_
        mine = answered.get(node, [])
        j = mine[index[node]] if index[node] < len(mine) else -1
        index[node] += 1
        if not first <= sync < first + cycles:
            what = "outside the control cycles"
        elif q in refused:
            what = "late (arrived before its SYNC went out)"
        elif collecting and node not in got:
            got.add(node)
            used[(node, sync)] = j
            what = "measured on time" if j == sync else "measured stale"
            if j != sync:
                stale[sync - j] += 1
        elif collecting:
            what = "ignored (a second one in its cycle)"
        else:
            what = "late (dropped while idle)"
        count[what] += 1
        fate[(node, j)] = what
    return {"count": count, "stale": stale, "fate": fate, "used": used}


def _tpdo_accounting(ctl, emu, summary: dict) -> dict:
    """Every TPDO: owed by the emulator (one per drive per SYNC it took), sent or dropped
    by the injected loss, received unchanged and in order, and what the controller did
    with it; every control cycle's slot: measured (on time or stale) or bridged, and why."""
    sent, lost, withheld = _emulator_tpdos(emu)
    rx = ctl["/can/rx"]
    ids = np.asarray(rx["id"], dtype=np.int64)
    data = np.asarray(rx["data"])
    axes = sorted(t for t in ctl.channels if t.startswith("/controller/axis/"))
    first = int(ctl[axes[0]]["sync_index"][0]) + 1  # the SYNC number of cycle 0
    cycles = len(ctl[axes[0]])
    per_drive = {}
    for node in sorted(set(sent) | set(lost) | set(withheld)):
        answers = [j for j, _ in sent.get(node, [])] + lost.get(node, []) + withheld.get(node, [])
        span = max(answers) - min(answers) + 1 if answers else 0
        got = [bytes(d) for d in data[ids == 0x180 + node]]
        per_drive[str(node)] = {
            "syncs": span, "sent": len(sent.get(node, [])),
            "injected_loss": len(lost.get(node, [])),
            "withheld_late": len(withheld.get(node, [])),
            "unaccounted_at_emulator": abs(span - len(answers))
            + len(answers) - len(set(answers)),
            "received": len(got),
            "received_unchanged_in_order": got == [d for _, d in sent.get(node, [])]}
    use = _controller_use(ctl, {n: [j for j, _ in v] for n, v in sent.items()}, first, cycles)
    nodes = ctl.meta("machine", "axes", {}) or {}
    slots: Counter = Counter()
    mismatch = 0
    for i, a in enumerate(axes):
        node = int((nodes.get(a.rsplit("/", 1)[1]) or {}).get("node_id", i + 1))
        lost_at = set(lost.get(node, []))
        withheld_at = set(withheld.get(node, []))
        for k, measured in enumerate(np.asarray(ctl[a]["measured"], bool).tolist()):
            j = first + k
            mismatch += measured != ((node, j) in use["used"])
            if measured:
                slots["measured on time" if use["used"].get((node, j)) == j
                      else "measured stale"] += 1
            elif j in lost_at:
                slots["bridged: injected loss"] += 1
            elif j in withheld_at:
                slots["bridged: withheld by the emulator (SYNC handled late)"] += 1
            else:
                slots[f"bridged: its TPDO was {use['fate'].get((node, j), 'never seen')}"] += 1
    late = int(summary.get("late_tpdo", 0))
    seen_late = (use["count"]["late (dropped while idle)"]
                 + use["count"]["late (arrived before its SYNC went out)"])
    return {"per_drive": per_drive, "control_cycles": cycles,
            "slots": dict(sorted(slots.items())), "received": dict(sorted(use["count"].items())),
            "stale_by_syncs": {str(k): v for k, v in sorted(use["stale"].items())},
            "late_in_summary": late, "bridged_in_summary": summary.get("bridged_tpdo"),
            "slots_unlike_the_controllers_log": mismatch,
            "unaccounted": slots["bridged: its TPDO was never seen"] + mismatch
            + abs(seen_late - late)}


def _report(r: dict) -> str:
    lines = [f"soak: {r['duration_s']:g} s realtime, --fault loss={r['loss']:g}, "
             f"wall {r['wall_s']:.0f} s, log {r['log_dir']}"]
    for role, m in r["memory"].items():
        if "growth_percent" not in m:
            lines.append(f"  {role}: {m['note']}")
            continue
        judged = (" (shown, not judged)" if "writer" in role else " ok"
                  if m["growth_percent"] <= GROWTH_LIMIT_PERCENT else " TOO MUCH")
        lines.append(f"  {role:18s} RSS {m['warm_kib'] / 1024:7.1f} MiB at "
                     f"{m['warm_t_s']:4.0f} s -> {m['end_kib'] / 1024:7.1f} MiB at "
                     f"{m['end_t_s']:4.0f} s: {m['growth_percent']:+.2f} %{judged}; "
                     f"peak {m['max_kib'] / 1024:.1f} MiB at {m['max_t_s']:.0f} s")
    lines.append(f"  memory growth <= {GROWTH_LIMIT_PERCENT:g} % after warm-up: "
                 f"{'yes' if r['memory_ok'] else 'NO'}")
    lines.append(f"  exit code {r['exit_code']}, stop reason {r['stop_reason']}, "
                 f"traceback {'YES' if r['traceback'] else 'none'}")
    f = r.get("frames")
    if f:
        for name in ("controller_to_emulator", "emulator_to_controller"):
            parts = ", ".join(
                f"{c} {v['sent']}/{v['received']}"
                + (f" ({v['before_the_receiver_started']} before it started)"
                   if v["before_the_receiver_started"] else "")
                + (f" (lost {v['lost_on_the_way']})" if v["lost_on_the_way"] else "")
                for c, v in f[name].items())
            lines.append(f"  {name.replace('_', ' ')}, sent/received: {parts}")
        t = f["tpdo"]
        for node, n in t["per_drive"].items():
            lines.append(f"  node {node} TPDOs: {n['syncs']} SYNCs = sent {n['sent']} + "
                         f"injected loss {n['injected_loss']}, withheld late "
                         f"{n['withheld_late']} (unaccounted "
                         f"{n['unaccounted_at_emulator']}); received {n['received']}, "
                         f"unchanged and in order: {n['received_unchanged_in_order']}")
        lines.append("  TPDOs received, what the controller did with them: " + ", ".join(
            f"{k} {v}" for k, v in t["received"].items())
            + f" (late in its summary: {t['late_in_summary']}); the stale ones were "
            + ", ".join(f"{v} by {k}" for k, v in t["stale_by_syncs"].items())
            + " SYNC(s) old")
        lines.append(f"  {t['control_cycles']} control cycles, their TPDO slots: " + ", ".join(
            f"{k} {v}" for k, v in t["slots"].items())
            + f" (bridged in its summary: {t['bridged_in_summary']})")
        lines.append(f"  unaccounted: {t['unaccounted']}")
    lines.append(f"  every frame accounted for: {'yes' if r['frames_ok'] else 'NO'}")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=600.0, help="seconds of run")
    ap.add_argument("--loss", type=float, default=0.01, help="TPDO loss probability")
    ap.add_argument("--warmup", type=float, default=30.0, help="seconds before the "
                    "reference RSS sample")
    ap.add_argument("--interval", type=float, default=5.0, help="seconds between samples")
    ap.add_argument("--log-dir", default=None, help="the run's logs (default logs/<run-id>)")
    ap.add_argument("--max-missing", type=int, default=None,
                    help="the controller's bound on TPDOs missing in a row (default its "
                         "own, 10): a virtual machine's multi-ms stalls can exceed it")
    ap.add_argument("--timeout-periods", type=int, default=None,
                    help="the emulated drives' SYNC watchdog in periods (default 20 = 20 ms; "
                         "a virtual machine stalls longer now and then)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args()
    t0 = time.monotonic()
    samples, summary, err, code = _soak(args)
    wall = time.monotonic() - t0
    memory = _memory(samples, args.warmup, args.duration)
    judged = [m for role, m in memory.items() if "writer" not in role]
    result = {"duration_s": args.duration, "loss": args.loss, "wall_s": wall,
              "exit_code": code, "stop_reason": summary.get("stop_reason"),
              "traceback": "Traceback" in err, "stderr_tail": err.strip().splitlines()[-3:],
              "log_dir": summary.get("log_dir"), "memory": memory,
              "memory_ok": len(judged) == 2 and all(
                  m.get("growth_percent", 1e9) <= GROWTH_LIMIT_PERCENT for m in judged)}
    if summary.get("log_dir"):
        result["frames"] = _frames(summary["log_dir"], summary)
        t = result["frames"]["tpdo"]
        result["frames_ok"] = (t["unaccounted"] == 0 and all(
            n["unaccounted_at_emulator"] == 0 and n["received_unchanged_in_order"]
            for n in t["per_drive"].values()) and all(
            v["lost_on_the_way"] == 0 for d in ("controller_to_emulator",
                                                "emulator_to_controller")
            for v in result["frames"][d].values()))
    else:
        result["frames_ok"] = False
    print(json.dumps(result, sort_keys=True) if args.json else _report(result))
    ok = code == 0 and not result["traceback"] and result["memory_ok"] and result["frames_ok"]
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
