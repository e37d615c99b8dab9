"""The object dictionary an emulated drive runs on: which EDS, whether the emulator can run
it, and what the emulator stores in it beyond the EDS (as a setup tool would).

An axis' drive is our drive.eds, or the EDS or DCF the plant file's axis names
(``eds = "..."``), or the one the command line gives for every axis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from servohil.plant.machine import Axis, Machine
from servohil.protocol import objects as obj
from servohil.protocol.od import EDS_PATH, EdsError, Key, ObjectDictionary, Value, load_od

DEFAULT_TIMEOUT_PERIODS = 20
"""The SYNC/RPDO watchdog's tolerance in periods where nothing else sets it."""
REQUIRED = ((0x1000, 0), obj.CONTROLWORD, obj.STATUSWORD)
"""What a CiA 402 drive's dictionary must have for the emulator to run it."""
INTEGER_OBJECTS = (obj.CONTROLWORD, obj.STATUSWORD, obj.MODES_OF_OPERATION,
                   obj.MODES_OF_OPERATION_DISPLAY, obj.POSITION_ACTUAL, obj.VELOCITY_ACTUAL,
                   obj.TARGET_TORQUE, obj.MAX_TORQUE, obj.RATED_TORQUE, obj.TORQUE_ACTUAL,
                   obj.SUPPORTED_DRIVE_MODES, obj.COMMUNICATION_CYCLE_PERIOD)


def is_own(od: ObjectDictionary) -> bool:
    """Whether `od` is our drive.eds (whose manufacturer objects the emulator serves)."""
    return Path(od.source).resolve() == EDS_PATH.resolve()


def check_drive_dictionary(od: ObjectDictionary) -> None:
    """EdsError (one line) unless `od` describes a CiA 402 drive the emulator can run."""
    for key in REQUIRED:
        if key not in od:
            raise EdsError(f"{od.source}: no object 0x{key[0]:04X} (a CiA 402 drive has "
                           "0x1000, 0x6040 controlword and 0x6041 statusword)")
    for key in INTEGER_OBJECTS:
        if key in od and not od[key].data_type.is_integer:
            raise EdsError(f"{od.source}: 0x{key[0]:04X} is {od[key].data_type.name}; "
                           "CiA 402 gives it an integer type")


def dictionaries(machine: Machine, eds: Path | str | None = None) -> dict[str, ObjectDictionary]:
    """Axis name -> the object dictionary of its drive: `eds` for every axis when given,
    else each axis' own ``eds``, else our drive.eds.  Each file is read once; EdsError
    (one line) names the one that cannot be used."""
    loaded: dict[Path | None, ObjectDictionary] = {}
    out = {}
    for name, axis in machine.axes.items():
        path = Path(eds) if eds is not None else axis.eds
        if path not in loaded:
            loaded[path] = load_od(path) if path is not None else load_od()
            check_drive_dictionary(loaded[path])
        out[name] = loaded[path]
    return out


@dataclass(frozen=True)
class Commissioning:
    """What the emulator stores in a drive beyond its EDS, as a setup tool would."""

    timeout_periods: int | None = None
    """The SYNC/RPDO watchdog's tolerance (our drive's 0x2100)."""


NOT_COMMISSIONED = Commissioning()


def commissioned_defaults(od: ObjectDictionary, axis: Axis, setup: Commissioning
                          ) -> dict[Key, Value]:
    """The defaults the emulator stores over the EDS's (reset restores them).

    Our own drive is set up for the plant's motor: 0x6076 its rated torque, 0x6072,
    0x60E0, 0x60E1 its peak, 0x608F its encoder (and 0x2100 the tolerance given).  A
    drive from another EDS keeps every value its EDS (or DCF) gives and gets the
    plant's only where its EDS leaves 0 (not yet commissioned)."""
    rated = round(axis.rated_torque * 1000)
    peak = min(0xFFFF, math.floor(axis.max_torque / axis.rated_torque * 1000))
    plant = {obj.RATED_TORQUE: rated, obj.MAX_TORQUE: peak, (0x60E0, 0): peak,
             (0x60E1, 0): peak, obj.ENCODER_INCREMENTS: axis.encoder_counts,
             obj.MOTOR_REVOLUTIONS: 1}
    own = is_own(od)
    out: dict[Key, Value] = {}
    for key, value in plant.items():
        if key in od and (own or od[key].default in (0, "")):
            out[key] = value
    if own and setup.timeout_periods is not None:
        out[obj.COMMUNICATION_TIMEOUT_PERIODS] = setup.timeout_periods
    return out
