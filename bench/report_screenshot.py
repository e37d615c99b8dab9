"""The diagnosis report as a person sees it: headless Chromium's screenshot of index.html.

Run: ``.venv/bin/python bench/report_screenshot.py [--log DIR --model M] [--out DIR]``, or
``--index DIR`` for a report already written (e.g. ``servohil identify``'s
``OUT/round0/report``).
Without ``--log`` the report is of the seed's story on a ±3 rad sweep (the offline loop of
`plant` under `model_sym`, 6 s, with a load torque added on x), so it has claims on
both axes, a waterfall of several rounds and the residual before and after each claim.
Needs Debian's ``chromium`` (``apt-get install -y chromium``); prints the paths written.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import tempfile

import numpy as np

from servohil import simulation
from servohil.analysis import report
from servohil.analysis.diagnose import diagnose
from servohil.analysis.logs import measurement_from_log
from servohil.analysis.measurement import Measurement
from servohil.controller import references
from servohil.controller.law import settings_for
from servohil.plant import machine

CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                  "--no-first-run", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync", "--hide-scrollbars")
LOAD = '\n[[axes.x.effects]]\ntype = "load_torque"\ntorque = 0.002\n'


def story(duration: float) -> Measurement:
    model = machine.load("model_sym")
    plant = machine.parse(machine.load("plant").text + LOAD, "plant + load torque on x")
    t = np.arange(0, duration + 1, 0.01)
    ref = references.Table(name="sweep", t=t, xy=np.column_stack(
        [3 * np.sin(2 * np.pi * t / 10), 1.5 * np.sin(2 * np.pi * t / 7)]))
    settings = {n: settings_for(model.axis(n), model.source, None) for n in model.axes}
    run = simulation.simulate(plant, model, ref, settings, duration)
    return Measurement.from_run(run, model)


def screenshot(index: str, png: str, width: int, height: int) -> None:
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        raise SystemExit("no chromium on PATH: apt-get install -y chromium")
    with tempfile.TemporaryDirectory() as profile:
        subprocess.run([exe, *CHROMIUM_FLAGS, f"--user-data-dir={profile}",
                        f"--screenshot={png}", f"--window-size={width},{height}",
                        "file://" + os.path.abspath(index)], check=True, capture_output=True,
                       timeout=120)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--log", default=None, help="a run directory (default: the seed's story)")
    p.add_argument("--model", default=None, help="the model to diagnose it against")
    p.add_argument("--duration", type=float, default=6.0)
    p.add_argument("--out", default="report-screenshot", help="the report's directory")
    p.add_argument("--width", type=int, default=1400)
    p.add_argument("--height", type=int, default=3000)
    p.add_argument("--index", default=None, metavar="DIR",
                   help="screenshot this report directory as it is (nothing diagnosed)")
    args = p.parse_args()
    if args.index:
        png = os.path.join(args.index, "screenshot.png")
        screenshot(os.path.join(args.index, "index.html"), png, args.width, args.height)
        print(f"screenshot: {png} ({args.width}x{args.height})")
        return
    if args.log:
        meas = measurement_from_log(args.log, machine.load(args.model) if args.model else None)
    else:
        meas = story(args.duration)
    d = diagnose(meas)
    report.write(d, args.out)
    index = os.path.join(args.out, "index.html")
    png = os.path.join(args.out, "screenshot.png")
    screenshot(index, png, args.width, args.height)
    print(f"report: {index}\nscreenshot: {png} ({args.width}x{args.height})")
    print("claims: " + (", ".join(f"{f.effect} ({f.axis})" for f in d.added) or "none"))


if __name__ == "__main__":
    main()
