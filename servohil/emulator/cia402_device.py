"""The CiA 402 device of a drive node: the power state machine, the modes its
dictionary offers, cyclic synchronous torque, the stop reactions and the statusword.

Torque: in Operation Enabled with 0x6061 = 10 (cst), 0x6071 clamped to the torque limits
(0x6072 both ways, 0x60E0 positive and 0x60E1 negative where present), in per mille of
0x6076; else 0.  The drive can run cst only where its dictionary has 0x6071 and 0x6502
has bit 9; 0x6060 takes the modes 0x6502 offers (and 0), others abort 0x06090030.  The
emulator drives the plant in cst only: in another mode it accepts, the torque is 0 and
statusword bit 12 says the target is ignored.

Stop reactions, as the option codes say:

- quick stop 0x605A (default 2): 0 torque off, Switch On Disabled at once; 1, 2 (slow
  down / quick stop ramp) the torque ramps to 0 at the torque slope 0x6087 (per mille
  per second; at once without one), in Quick Stop Active, then Switch On Disabled
  (transition 12); 3, 4 (current / voltage limit) the same with the torque off at once;
  5-8 as 1-4 but the drive stays in Quick Stop Active (statusword bit 10 set once the
  ramp is done) until disabled or enabled again (transition 16);
- fault reaction 0x605E (at once without one): 1, 2 the 0x6087 ramp in Fault Reaction
  Active, else torque off at once; then Fault (transition 14).

The ramps run on the drive's clock, the plant time the SYNCs advance (deterministic in
lockstep), and finish on the wall clock when SYNC stops (`RAMP_WITHOUT_SYNC_S`).

Statusword 0x6041: the state bits, bit 4 voltage enabled, bit 7 warning (an error stands
that did not fault the drive), bit 9 remote (the drive takes its commands from the
bus), bit 10 target reached (cst: the torque applied is 0x6071; Quick Stop Active: the
ramp is done), bit 11 internal limit active (0x6071 clamped), bit 12 (cst) the drive
follows 0x6071 (clear: the target torque is ignored).

Software position limits 0x607D (sub 1 min, sub 2 max, in position units of 0x6064):
min = max = 0, the default, means none.  Otherwise, in Operation Enabled, a position
latched at SYNC outside [min, max] faults the drive: EMCY 0x8612 (CiA 402 "reference
limit"), 0x603F, Fault.  A window with min > max holds no position, so an enabled
drive faults at once (it fails closed).  Only a fault reset (controlword bit 7 rising,
transition 15) leaves Fault.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from servohil.protocol import objects as obj
from servohil.protocol.cia402 import (
    DISABLE_VOLTAGE,
    QUICK_STOP,
    State,
    fault,
    fault_reaction_done,
    quick_stop_reaction,
    statusword,
    transition,
)
from servohil.protocol.emcy import EmcyCode, ErrorRegister
from servohil.protocol.od import OdValues, Value
from servohil.protocol.sdo_abort import AbortCode

from .emcy_producer import EmcyProducer
from .events import EventLog

CST = obj.MODE_CYCLIC_SYNCHRONOUS_TORQUE
POSITIVE_TORQUE_LIMIT = (0x60E0, 0)
NEGATIVE_TORQUE_LIMIT = (0x60E1, 0)
TORQUE_DEMAND = (0x6074, 0)
TORQUE_SLOPE = (0x6087, 0)
FAULT_REACTION_OPTION = (0x605E, 0)
TORQUE_KEYS = frozenset({obj.TARGET_TORQUE, obj.MAX_TORQUE, obj.RATED_TORQUE,
                         POSITIVE_TORQUE_LIMIT, NEGATIVE_TORQUE_LIMIT})
RAMPED_QUICK_STOPS = frozenset({1, 2, 5, 6})
RAMPED_FAULT_REACTIONS = frozenset({1, 2})
DEFAULT_ABORT_CONNECTION_OPTION = 1
"""Fault: the reaction of a drive whose dictionary has no 0x6007."""
RAMP_WITHOUT_SYNC_S = 0.5
"""A ramp SYNC no longer advances is finished this long after the last SYNC (wall time)."""

TorqueSink = Callable[[int, float], None]
"""drive_torque(per mille, now): the torque the device applies from now on."""
Entered = Callable[[State, int, float], None]
"""entered(state, transition number, now): told after every transition."""


def accepted_modes(values: OdValues) -> frozenset[int]:
    """0x6060 values the drive takes: 0 and the modes 0x6502 offers (bits 0-9: modes
    1-10, bits 16-31: manufacturer modes -1 to -16); cst only with 0x6071 present."""
    modes = {0}
    supported = values.get(*obj.SUPPORTED_DRIVE_MODES) if obj.SUPPORTED_DRIVE_MODES in values \
        else 0
    supported = supported if isinstance(supported, int) else 0
    modes |= {bit + 1 for bit in range(10) if supported >> bit & 1}
    modes |= {-(bit - 15) for bit in range(16, 32) if supported >> bit & 1}
    if obj.TARGET_TORQUE not in values:
        modes.discard(CST)
    return frozenset(modes)


@dataclass
class Ramp:
    """A torque ramp to 0 (quick stop or fault reaction) and the state after it."""

    start: int
    """Per mille at the start."""
    slope: float
    """Per mille per second."""
    began: float
    """Drive time at the start."""
    wall: float
    """Wall time at the start."""
    then: State
    number: int
    why: str

    @property
    def duration(self) -> float:
        return abs(self.start) / self.slope

    def value(self, t: float) -> int:
        """The per mille at drive time `t` (towards 0, rounded towards 0)."""
        left = int(abs(self.start) - self.slope * (t - self.began))
        return 0 if left <= 0 else (left if self.start > 0 else -left)


class Cia402Device:
    def __init__(self, values: OdValues, events: EventLog, emcy: EmcyProducer,
                 drive_torque: TorqueSink, entered: Entered) -> None:
        self.values = values
        self.events = events
        self.emcy = emcy
        self.drive_torque = drive_torque
        self.entered = entered
        self.state = State.SWITCH_ON_DISABLED  # transitions 0 and 1 done at power-on
        self.permille = 0
        """The torque applied, per mille of 0x6076."""
        self.cw_previous = 0
        self.time = 0.0
        """The drive's clock for ramps (plant time, set at each SYNC)."""
        self.last_sync_wall = -math.inf
        self.ramp: Ramp | None = None
        self._statusword_of: tuple | None = None
        self._read_capabilities()
        v = values
        self._keys = {key: key in v for key in (obj.TORQUE_ACTUAL, TORQUE_DEMAND, TORQUE_SLOPE,
                                                 obj.QUICK_STOP_OPTION, FAULT_REACTION_OPTION)}
        self.read_limits()
        self.update_statusword()

    # --- configuration --------------------------------------------------------------

    def _read_capabilities(self) -> None:
        self.modes = accepted_modes(self.values)
        self.cst_capable = CST in self.modes
        self._mode_key = (obj.MODES_OF_OPERATION_DISPLAY
                          if obj.MODES_OF_OPERATION_DISPLAY in self.values
                          else obj.MODES_OF_OPERATION)

    def read_limits(self) -> None:
        """The torque limits and the position window, read after a reset or a write."""
        v = self.values
        limit = v.get_int(*obj.MAX_TORQUE) if obj.MAX_TORQUE in v else 0xFFFF
        high = min(limit, v.get_int(*POSITIVE_TORQUE_LIMIT)) if POSITIVE_TORQUE_LIMIT in v \
            else limit
        low = min(limit, v.get_int(*NEGATIVE_TORQUE_LIMIT)) if NEGATIVE_TORQUE_LIMIT in v \
            else limit
        self.limits = (-low, high)
        """(negative, positive) torque limits in per mille: 0x6072, 0x60E1, 0x60E0."""
        window = (obj.SOFTWARE_POSITION_LIMIT_MIN, obj.SOFTWARE_POSITION_LIMIT_MAX)
        self.window: tuple[int, int] | None = None
        """0x607D [min, max], None where absent or 0, 0 (no limits)."""
        if all(k in v for k in window):
            low_p, high_p = (v.get_int(*k) for k in window)
            self.window = None if low_p == high_p == 0 else (low_p, high_p)

    def _int(self, key: tuple[int, int], default: int) -> int:
        return self.values.get_int(*key) if self._keys.get(key, key in self.values) else default

    def refuse(self, index: int, subindex: int, value: Value) -> AbortCode | None:
        if (index, subindex) == obj.MODES_OF_OPERATION and value not in self.modes:
            return AbortCode.VALUE_RANGE_EXCEEDED
        return None

    def written(self, index: int, subindex: int, value: Value, now: float) -> None:
        key = (index, subindex)
        if key == obj.CONTROLWORD:
            assert isinstance(value, int)
            self.controlword(value, now)
        elif key == obj.MODES_OF_OPERATION:
            self._set_mode(value, now)
        elif key in TORQUE_KEYS:
            self.read_limits()
            self.apply(now)
        elif index == obj.SOFTWARE_POSITION_LIMIT_MIN[0]:
            self.read_limits()

    def _set_mode(self, mode: Value, now: float) -> None:
        if obj.MODES_OF_OPERATION_DISPLAY in self.values:
            self.values.put(obj.MODES_OF_OPERATION_DISPLAY, mode)  # type: ignore[arg-type]
        self.events.record(now, "mode", mode if isinstance(mode, int) else str(mode))
        if mode not in (0, CST):
            self.events.record(now, "mode_not_emulated",
                               f"mode {mode!r}: the emulator drives the plant in cst (10) only")
        self.apply(now)

    def apply_fields(self, fields: dict, now: float) -> None:
        """RPDO data: the controlword into the state machine, an accepted mode, the rest
        stored."""
        for key, value in fields.items():
            if key == obj.CONTROLWORD:
                self.controlword(value, now)
            elif key == obj.MODES_OF_OPERATION:
                if value in self.modes:
                    self.values.put(key, value)
                    if obj.MODES_OF_OPERATION_DISPLAY in self.values:
                        self.values.put(obj.MODES_OF_OPERATION_DISPLAY, value)
            else:
                self.values.put(key, value)

    # --- torque ---------------------------------------------------------------------

    def following(self) -> bool:
        """Whether the drive follows 0x6071 now (Operation Enabled in cst)."""
        return (self.state is State.OPERATION_ENABLED and self.cst_capable
                and self.values.get(*self._mode_key) == CST)

    def torque_command(self) -> int:
        """Per mille to apply now: a ramp's value, 0x6071 clamped when following, else 0."""
        if self.ramp is not None:
            return self.ramp.value(self.time)
        if self.following():
            low, high = self.limits
            return max(low, min(high, self.values.get_int(*obj.TARGET_TORQUE)))
        return 0

    def apply(self, now: float) -> None:
        """Set the torque for the coming interval; 0x6077 (0x6074) and the statusword."""
        permille = self.torque_command()
        self.permille = permille
        self.drive_torque(permille, now)
        if self._keys[obj.TORQUE_ACTUAL]:
            self.values.put(obj.TORQUE_ACTUAL, permille)
        if self._keys[TORQUE_DEMAND]:
            self.values.put(TORQUE_DEMAND, permille)
        self.update_statusword()

    def update_statusword(self) -> None:
        """0x6041 from the state and the flag bits (written only when it changes)."""
        following = self.following()
        limited = reached = False
        if following:
            target = self.values.get(*obj.TARGET_TORQUE)
            low, high = self.limits
            limited = not low <= target <= high  # type: ignore[operator]
            reached = self.permille == target
        elif self.state is State.QUICK_STOP_ACTIVE:
            reached = self.ramp is None
        warning = self.emcy.standing and self.state is not State.FAULT
        flags = (self.state, following, limited, reached, warning)
        if flags != self._statusword_of:
            self._statusword_of = flags
            self.values.put(obj.STATUSWORD, statusword(
                self.state, remote=True, warning=warning, target_reached=reached,
                internal_limit=limited, following_command=following))

    # --- the state machine ----------------------------------------------------------

    def controlword(self, controlword: int, now: float) -> None:
        previous, self.cw_previous = self.cw_previous, controlword
        self.values.put(obj.CONTROLWORD, controlword)
        self.command(controlword, previous, now, "controlword")

    def command(self, controlword: int, previous: int, now: float, why: str) -> None:
        option = self._int(obj.QUICK_STOP_OPTION, 2)
        new, number = transition(self.state, controlword, previous, option)
        if number is not None:
            self.enter(new, number, now, why)

    def quick_stop(self, now: float, why: str) -> None:
        self.command(QUICK_STOP, self.cw_previous, now, why)

    def enter(self, new: State, number: int, now: float, why: str) -> None:
        old, self.state = self.state, new
        self.events.record(now, "cia402", f"{old.value} -> {new.value} ({number}, {why})")
        if number == 15:  # fault reset: the errors are acknowledged
            self.emcy.clear(now)
        self.entered(new, number, now)
        if new not in (State.QUICK_STOP_ACTIVE, State.FAULT_REACTION_ACTIVE):
            self.ramp = None
        if new is State.QUICK_STOP_ACTIVE and number == 11:
            option = self._int(obj.QUICK_STOP_OPTION, 2)
            final = quick_stop_reaction(option).final_state
            self._react(now, option in RAMPED_QUICK_STOPS, final, 12, "quick stop done")
        elif new is State.FAULT_REACTION_ACTIVE:
            option = self._int(FAULT_REACTION_OPTION, 0)
            self._react(now, option in RAMPED_FAULT_REACTIONS, fault_reaction_done(new), 14,
                        "fault reaction done")
        self.apply(now)

    def _react(self, now: float, ramped: bool, then: State, number: int, why: str) -> None:
        """Start a stop reaction: ramp the torque to 0 where the option code and 0x6077's
        slope say so, else finish it at once."""
        slope = self._int(TORQUE_SLOPE, 0) if ramped else 0
        if slope > 0 and self.permille != 0:
            self.ramp = Ramp(self.permille, float(slope), self.time, now, then, number, why)
            self.events.record(now, "ramp", f"{self.permille} per mille to 0 at {slope} "
                                            "per mille/s (0x6087)")
            return
        self.ramp = None
        if then is not self.state:
            self.enter(then, number, now, why)

    def tick(self, now: float) -> None:
        """At SYNC (the drive time advanced): finish a ramp that reached 0."""
        ramp = self.ramp
        if ramp is not None and ramp.value(self.time) == 0:
            self._finish_ramp(now)

    def _finish_ramp(self, now: float) -> None:
        ramp = self.ramp
        assert ramp is not None
        self.ramp = None
        if ramp.then is not self.state:
            self.enter(ramp.then, ramp.number, now, ramp.why)
        else:
            self.apply(now)

    def deadline(self) -> float:
        ramp = self.ramp
        if ramp is None:
            return math.inf
        return max(self.last_sync_wall, ramp.wall) + max(RAMP_WITHOUT_SYNC_S, ramp.duration)

    def poll(self, now: float) -> None:
        if self.ramp is not None and now >= self.deadline():
            self._finish_ramp(now)

    # --- faults ---------------------------------------------------------------------

    def abort_connection(self, now: float, why: str, *, timeout: bool) -> None:
        """React to a lost connection as 0x6007 says (CiA 402-2: 0 none, 1 fault, 2 disable
        voltage, 3 quick stop; fault without the object): to a timeout in any state, to
        NMT stopped or reset communication only while the power is on."""
        option = self._int(obj.ABORT_CONNECTION_OPTION, DEFAULT_ABORT_CONNECTION_OPTION)
        if not timeout and self.state not in (State.OPERATION_ENABLED,
                                              State.QUICK_STOP_ACTIVE):
            return
        self.events.record(now, "abort_connection", f"{why}: option {option}")
        if option == 1:
            self.fault(now, why)
        elif option == 2:
            self.command(DISABLE_VOLTAGE, self.cw_previous, now, why)
        elif option == 3:
            self.quick_stop(now, why)

    def fault(self, now: float, why: str) -> None:
        """Transition 13, then the fault reaction (14 when it is done)."""
        if self.state in (State.FAULT, State.FAULT_REACTION_ACTIVE):
            return
        self.events.record(now, "fault", why)
        self.enter(fault(self.state), 13, now, why)  # the reaction then ends in 14

    def device_fault(self, now: float, code: int, register: int, why: str) -> None:
        """An error of the drive itself: 0x603F, 0x1001, EMCY, then Fault."""
        self.emcy.raise_error(now, code, register)
        self.fault(now, why)
        self.apply(now)

    def check_position_limits(self, position: int, now: float) -> None:
        """0x607D: fault when ``position`` leaves [min, max] (min = max = 0: no limits)."""
        window = self.window
        if window is None or window[0] <= position <= window[1]:
            return
        low, high = window
        # CiA 402 (IEC 61800-7-201) error codes: 0x8611 following error, 0x8612 reference
        # limit; the profile names no code for 0x607D itself, and "reference limit" is
        # the positioning controller's limit code (vendors that want more detail use
        # their own, e.g. maxon EPOS4 0x8A82 "software position limit error").
        self.device_fault(now, EmcyCode.REFERENCE_LIMIT,
                          ErrorRegister.GENERIC | ErrorRegister.DEVICE_PROFILE,
                          f"position {position} outside the software position limits "
                          f"[{low}, {high}] (0x607D)")

    def reset(self, now: float) -> None:
        """Reset node: Switch On Disabled, torque 0, the controlword forgotten."""
        if self.state is not State.SWITCH_ON_DISABLED:
            self.enter(State.SWITCH_ON_DISABLED, 0, now, "reset node")
        self.ramp = None
        self.cw_previous = 0
        self._statusword_of = None

    def reload(self) -> None:
        """After the values were reset: capabilities and limits again."""
        self._read_capabilities()
        self.read_limits()
