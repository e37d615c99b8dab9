"""`servohil import FILE --model M --out DIR`: a run recorded elsewhere, as a diagnose log."""

from __future__ import annotations

import argparse
import json


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", help="a CAN log of a CiA 402 cyclic synchronous torque run "
                   "(candump .log, .asc, .blf; read by python-can) or a CSV of t [s] and, per "
                   "axis A, A_counts and A_torque_nm")
    p.add_argument("--model", required=True,
                   help="the machine description (TOML or shipped name): its axes' node ids "
                        "say which drive is which axis")
    p.add_argument("--out", required=True, metavar="DIR",
                   help="where to write controller.mcap (created)")
    p.add_argument("--eds", default=None, metavar="FILE",
                   help="the drives' EDS or DCF: PDO mapping (0x1400-0x1BFF) and rated torque "
                        "0x6076; $NODEID is each axis' node_id")
    p.add_argument("--tpdo", action="append", default=None, metavar="COBID:OBJ,...",
                   help="a TPDO's mapping, e.g. 0x181:0x6041,0x6064 (objects INDEX[.SUB]"
                        "[:BITS]); repeatable; overrides the EDS for that COB-ID")
    p.add_argument("--rpdo", action="append", default=None, metavar="COBID:OBJ,...",
                   help="an RPDO's mapping, e.g. 0x201:0x6040,0x6071; repeatable")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def main(args: argparse.Namespace) -> int:
    from servohil.plant import machine
    from servohil.telemetry.importer import import_log

    model = machine.load(args.model)
    out = import_log(args.file, model, args.out, args.eds, args.tpdo, args.rpdo)
    if args.json:
        print(json.dumps(out, sort_keys=True))
        return 0
    s = out["stats"]
    print(f"{out['source']}: {out['cycles']} control cycles of {out['period_s'] * 1e3:g} ms "
          f"({out['duration_s']:.1f} s) -> {out['file']}")
    for name in model.axes:
        parts = []
        if f"not_measured_{name}" in s:
            parts.append(f"{s[f'not_measured_{name}']} cycles without its TPDO")
            parts.append(f"{s[f'rpdo_missing_{name}']} without its RPDO")
            parts.append(f"rated torque {s[f'rated_torque_mnm_{name}']} mN·m from "
                         f"{s[f'rated_torque_from_{name}']}")
        if f"torque_rounding_rms_mnm_{name}" in s:
            parts.append(f"torque put on the per-mille grid (RMS change "
                         f"{s[f'torque_rounding_rms_mnm_{name}']:.3g} mN·m)")
        print(f"  {name}: " + "; ".join(parts))
    print(f"  next: servohil diagnose {args.out} --model {args.model}")
    return 0
