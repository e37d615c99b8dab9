"""Time from SIGKILL of the emulator to the controller's exit (target: at most 0.5 s).

Run: ``.venv/bin/python bench/stop_time.py [--repeat 5] [--clock realtime] [--no-record]
[--markdown]``.

Each repetition starts `servohil emulate` and `servohil control` on a multicast bus of
its own, waits until both drives have answered 500 SYNCs in Operation Enabled, kills the
emulator (SIGKILL: both drives fall silent at once) and measures, on this process's
monotonic clock, how long the controller takes to detect the loss (`--max-missing`
cycles without a TPDO), run its stop sequence against drives that no longer answer
(bounded SDO tries, NMT pre-operational), finish its recording and exit; and, from the
first quick-stop RPDO it hears (the detection), how long the rest takes.  It prints
each repetition, then the medians and the maxima.  In lockstep the detection itself
takes about a second (the first unanswered SYNC is waited for 0.5 s, the next ones
0.1 s each: `cyclic.SUSPECT_WAIT_S`).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time

import benchdoc

from servohil.protocol.bus import open_bus
from servohil.protocol.multicast import multicast_spec

ENABLED_SYNCS = 500
START_TIMEOUT_S = 120.0


def _start(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "servohil", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def once(clock: str, record: bool, index: int) -> dict:
    spec = multicast_spec(f"bench-stop-{os.getpid()}-{index}")
    listener = open_bus(spec)
    log = ["--no-record"] if not record else ["--log-dir", tempfile.mkdtemp(prefix="stop-")]
    emulator = _start("emulate", "--bus", spec, "--clock", clock, "--no-record")
    controller = None
    try:
        time.sleep(0.3)
        controller = _start("control", "--bus", spec, "--clock", clock, "--duration", "600",
                            "--json", *log)
        answered = {0x181: 0, 0x182: 0}
        end = time.monotonic() + START_TIMEOUT_S
        while min(answered.values()) < ENABLED_SYNCS:
            if controller.poll() is not None or time.monotonic() > end:
                raise RuntimeError(f"the run did not get going: {controller.communicate()[1]}")
            msg = listener.recv(timeout=0.5)
            if msg is not None and msg.arbitration_id in answered and \
                    msg.data[0] & 0x6F == 0x27:
                answered[msg.arbitration_id] += 1
        while listener.recv(timeout=0.0) is not None:
            pass  # from here on the listener holds only what follows the kill (it fits)
        killed = time.monotonic()
        emulator.send_signal(signal.SIGKILL)
        out, err = controller.communicate(timeout=60)
        exited, exited_wall = time.monotonic(), time.time()
        detected = _first_quick_stop(listener)
        emulator.wait()
    finally:
        for p in (controller, emulator):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
        listener.shutdown()
    summary = json.loads(out) if out.strip() else {}
    return {"seconds": exited - killed, "exit": controller.returncode,
            "after_quick_stop_s": None if detected is None else exited_wall - detected,
            "stop_reason": summary.get("stop_reason"), "stderr": err.strip()}


def _first_quick_stop(listener) -> float | None:
    """The receive time (the kernel's, wall clock) of the first quick-stop RPDO in what
    the listener holds (controlword 0x0002 first: the controller has detected the loss)."""
    while (msg := listener.recv(timeout=0.0)) is not None:
        if msg.arbitration_id & 0x780 == 0x200 and bytes(msg.data[:2]) == b"\x02\x00":
            return msg.timestamp
    return None


def _s(seconds: float | None) -> str:
    return "-" if seconds is None else f"{seconds:.3f}"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeat", type=int, default=5)
    p.add_argument("--clock", choices=("realtime", "lockstep"), default="realtime")
    p.add_argument("--no-record", action="store_true", help="the controller records nothing")
    benchdoc.add_arguments(p)
    args = p.parse_args()
    runs = []
    for i in range(args.repeat):
        r = once(args.clock, not args.no_record, i)
        runs.append(r)
        if not args.markdown:
            print(f"run {i + 1}: {r['seconds']:.3f} s", file=sys.stderr, flush=True)
    times = [r["seconds"] for r in runs]
    after = [r["after_quick_stop_s"] for r in runs if r["after_quick_stop_s"] is not None]
    result = {"clock": args.clock, "record": not args.no_record, "runs": runs,
              "median_s": statistics.median(times), "max_s": max(times), "target_s": 0.5,
              "after_quick_stop_median_s": statistics.median(after) if after else None,
              "after_quick_stop_max_s": max(after) if after else None}
    section = benchdoc.Section(
        "Stop time: SIGKILL of the emulator to the controller's exit",
        f"`bench/stop_time.py --repeat {args.repeat}`: {args.clock} runs of two drives, the "
        f"controller {'recording' if not args.no_record else 'not recording'}; the emulator "
        "killed once both drives answered 500 SYNCs in Operation Enabled; the time to the "
        "controller's exit on the bench's monotonic clock (target ≤ 0.5 s); and from the "
        "first quick-stop RPDO the bench heard (the controller has detected the loss) to "
        "the exit.")
    section.table(["run", "seconds", "after the quick stop", "exit", "stop reason"],
                  [[i + 1, f"{r['seconds']:.3f}", _s(r["after_quick_stop_s"]), r["exit"],
                    r["stop_reason"]] for i, r in enumerate(runs)])
    section.line(f"median {result['median_s']:.3f} s, max {result['max_s']:.3f} s over "
                 f"{len(times)} runs; after the quick stop: median "
                 f"{_s(result['after_quick_stop_median_s'])} s, max "
                 f"{_s(result['after_quick_stop_max_s'])} s")
    section.emit(args, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
