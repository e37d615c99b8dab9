"""What a SIGKILLed run loses of its recording, with every core busy: repeated, worst case.

Run: ``.venv/bin/python bench/crash_loss.py [--repeat 10] [--hogs N]``.
Each repetition is the crash-safety test (`tests/test_recording.py`,
``test_sigkill_leaves_a_log_readable_to_within_half_a_second``) with ``N`` CPU hogs
beside it (default: one per core, each in a session of its own): a lockstep run whose
emulator and writer process are SIGKILLed together after 4000 SYNCs, the loss being the
wall time between the last SYNC readable in the unfinished file and the kill.  Prints
each repetition's loss and the worst (target ≤ 0.5 s).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
from pathlib import Path

TEST = ("tests/test_recording.py::"
        "test_sigkill_leaves_a_log_readable_to_within_half_a_second[{hogs}-hogs]")
LINE = re.compile(r"SIGKILL with (\d+) CPU hogs: (\d+) cycles and (\d+) SYNCs readable; "
                  r"the last ([\d.]+) s before the kill lost(?:; the controller's writer "
                  r"lifted (\d+) times)?")


def once(hogs: int) -> dict:
    root = Path(__file__).resolve().parent.parent
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-s", "-p", "no:cacheprovider",
                        TEST.format(hogs=hogs)], cwd=root, capture_output=True, text=True,
                       timeout=900)
    m = LINE.search(r.stdout)
    if m is None:
        errors = [ln[1:].strip() for ln in r.stdout.splitlines() if ln.startswith("E ")]
        tail = (errors or r.stdout.strip().splitlines() or ["no output"])[0]
        return {"passed": False, "lost_s": None, "error": tail[:300]}
    return {"passed": r.returncode == 0, "lost_s": float(m[4]), "cycles": int(m[2]),
            "syncs": int(m[3]), "controller_writer_lifted": int(m[5]) if m[5] else None}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=10)
    ap.add_argument("--hogs", type=int, default=os.cpu_count() or 2,
                    help="busy processes beside the run (the test knows 0 and one per core)")
    args = ap.parse_args()
    runs = []
    for i in range(args.repeat):
        r = once(args.hogs)
        runs.append(r)
        lost = "n/a" if r["lost_s"] is None else f"{r['lost_s']:.3f} s"
        print(f"{i + 1:2d}: lost {lost}, {'passed' if r['passed'] else 'FAILED'}"
              + (f" ({r['error']})" if "error" in r else
                 f", {r['cycles']} cycles and {r['syncs']} SYNCs readable, the "
                 f"controller's writer lifted {r['controller_writer_lifted']} times"),
              flush=True)
    losses = [r["lost_s"] for r in runs if r["lost_s"] is not None]
    if losses:
        print(f"{args.hogs} CPU hogs, {len(runs)} runs: worst loss {max(losses):.3f} s "
              f"(target <= 0.5 s), median {sorted(losses)[len(losses) // 2]:.3f} s, "
              f"{sum(r['passed'] for r in runs)} of {len(runs)} passed")
    print(json.dumps({"hogs": args.hogs, "runs": runs}))


if __name__ == "__main__":
    main()
