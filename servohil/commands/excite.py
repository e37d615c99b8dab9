"""`servohil excite --model M --duration S --out ref.csv`: an identification reference."""

from __future__ import annotations

import argparse
import json
from typing import Any

from servohil.argtypes import positive_float


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", required=True,
                   help="the machine description (TOML or shipped name): its safety limits "
                        "([axes.<name>.safety]) and the torque its motion needs")
    p.add_argument("--duration", type=positive_float, default=60.0,
                   help="seconds (at least 10; longer: the slow moves travel further)")
    p.add_argument("--out", required=True, metavar="REF.csv",
                   help="the reference: t, x, y [s, rad], for --reference")
    p.add_argument("--max-velocity", type=positive_float, default=None, metavar="RAD_S",
                   help="motor velocity limit [rad/s] (default: the range the controller's "
                        "observer is designed over, 2 rad/s)")
    p.add_argument("--no-information", action="store_true",
                   help="skip the information check (it runs the model's closed loop over "
                        "the whole reference)")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def main(args: argparse.Namespace) -> int:
    from servohil.analysis import excite
    from servohil.commands.diagnose import finite, information_lines
    from servohil.controller import references
    from servohil.plant import machine

    model = machine.load(args.model)
    d = excite.design(model, args.duration, args.max_velocity)
    excite.write_csv(args.out, d)
    out = {"reference": args.out, **d.to_json()}
    if not args.no_information:
        out["information"] = excite.information(model, references.get(args.out),
                                                float(d.t[-1]))
    if args.json:
        print(json.dumps(finite(out), sort_keys=True))
        return 0
    print(f"{args.out}: {out['duration_s']:.1f} s, {out['rows']} rows (t, x, y)")
    for name, a in out["axes"].items():
        lim = a["limits"]
        print(f"  {name}: travel {a['min_position_rad']:.3g} .. {a['max_position_rad']:.3g} rad "
              f"(window {lim['position_min_rad']:.3g} .. {lim['position_max_rad']:.3g}), "
              f"speed up to {a['max_velocity_rad_s']:.3g} rad/s (limit "
              f"{lim['velocity_rad_s']:.3g}), {a['revolutions']:.0f} motor revolutions, "
              f"feed-forward torque up to {a['max_feedforward_torque_nm'] * 1e3:.3g} mN·m "
              f"(limit {a['torque_limit_nm'] * 1e3:.4g})")
        kinds: dict[str, list[dict[str, Any]]] = {}
        for s in a["segments"]:
            kinds.setdefault(s["segment"], []).append(s)
        print("     " + "; ".join(f"{k} x{len(v)} ({v[0]['start_s']:.0f}-{v[-1]['end_s']:.0f} s)"
                                  for k, v in kinds.items()))
    if "information" in out:
        print("information (the model as its own plant on this reference):")
        print("\n".join(information_lines(out["information"])))
    return 0
