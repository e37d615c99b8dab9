"""CiA 402 power state machine: controlword in, state and statusword out. Pure functions.

The drive side calls `transition` with each new controlword (and the previous one, since fault
reset acts on the rising edge of bit 7; `next_state` when the transition number is not
needed), `fault` when it detects a fault, and the `*_done` functions when an automatic
transition completes. The master side uses the controlword
constants and `state_from_statusword`.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum


class State(Enum):
    """The eight states of the CiA 402 power drive system finite state automaton."""

    NOT_READY_TO_SWITCH_ON = "Not Ready To Switch On"
    SWITCH_ON_DISABLED = "Switch On Disabled"
    READY_TO_SWITCH_ON = "Ready To Switch On"
    SWITCHED_ON = "Switched On"
    OPERATION_ENABLED = "Operation Enabled"
    QUICK_STOP_ACTIVE = "Quick Stop Active"
    FAULT_REACTION_ACTIVE = "Fault Reaction Active"
    FAULT = "Fault"


# Controlword commands (master side). SWITCH_ON and DISABLE_OPERATION are the same bits.
DISABLE_VOLTAGE = 0x0000
QUICK_STOP = 0x0002
SHUTDOWN = 0x0006
SWITCH_ON = 0x0007
DISABLE_OPERATION = 0x0007
ENABLE_OPERATION = 0x000F
FAULT_RESET = 0x0080

# Controlword bits.
CW_SWITCH_ON = 1 << 0
CW_ENABLE_VOLTAGE = 1 << 1
CW_QUICK_STOP = 1 << 2  # active low: 0 requests quick stop
CW_ENABLE_OPERATION = 1 << 3
CW_FAULT_RESET = 1 << 7
CW_HALT = 1 << 8

# Statusword bits.
SW_READY_TO_SWITCH_ON = 1 << 0
SW_SWITCHED_ON = 1 << 1
SW_OPERATION_ENABLED = 1 << 2
SW_FAULT = 1 << 3
SW_VOLTAGE_ENABLED = 1 << 4
SW_QUICK_STOP = 1 << 5  # active low: 0 while the drive reacts to a quick stop
SW_SWITCH_ON_DISABLED = 1 << 6
SW_WARNING = 1 << 7
SW_REMOTE = 1 << 9
SW_TARGET_REACHED = 1 << 10
SW_INTERNAL_LIMIT = 1 << 11
SW_FOLLOWING_COMMAND = 1 << 12  # cst/csv/csp: drive follows the command value

# (mask, value) of statusword bits 0-3, 5, 6 that identify each state (CiA 402 table).
STATUS_PATTERNS: dict[State, tuple[int, int]] = {
    State.NOT_READY_TO_SWITCH_ON: (0x4F, 0x00),
    State.SWITCH_ON_DISABLED: (0x4F, 0x40),
    State.READY_TO_SWITCH_ON: (0x6F, 0x21),
    State.SWITCHED_ON: (0x6F, 0x23),
    State.OPERATION_ENABLED: (0x6F, 0x27),
    State.QUICK_STOP_ACTIVE: (0x6F, 0x07),
    State.FAULT_REACTION_ACTIVE: (0x4F, 0x0F),
    State.FAULT: (0x4F, 0x08),
}


class Command(Enum):
    """A controlword decoded into the device-control command it asks for."""

    SHUTDOWN = "shutdown"
    SWITCH_ON = "switch on"  # also "disable operation"
    ENABLE_OPERATION = "enable operation"  # also "switch on + enable operation"
    DISABLE_VOLTAGE = "disable voltage"
    QUICK_STOP = "quick stop"
    FAULT_RESET = "fault reset"


def decode_command(controlword: int, previous: int = 0) -> Command:
    """Decode bits 0-3 and 7 per CiA 402; fault reset only on a 0->1 edge of bit 7."""
    if controlword & CW_FAULT_RESET and not previous & CW_FAULT_RESET:
        return Command.FAULT_RESET
    if not controlword & CW_ENABLE_VOLTAGE:
        return Command.DISABLE_VOLTAGE
    if not controlword & CW_QUICK_STOP:
        return Command.QUICK_STOP
    if not controlword & CW_SWITCH_ON:
        return Command.SHUTDOWN
    if controlword & CW_ENABLE_OPERATION:
        return Command.ENABLE_OPERATION
    return Command.SWITCH_ON


class Ramp(Enum):
    """How the drive brings the axis to rest on quick stop (0x605A)."""

    NONE = "disable drive function, axis coasts"
    SLOW_DOWN = "slow down ramp"
    QUICK_STOP = "quick stop ramp"
    CURRENT_LIMIT = "current limit"
    VOLTAGE_LIMIT = "voltage limit"


@dataclass(frozen=True)
class QuickStopReaction:
    """What quick stop option code 0x605A asks of the drive."""

    ramp: Ramp
    final_state: State
    """SWITCH_ON_DISABLED (codes 0-4) or QUICK_STOP_ACTIVE (5-8, re-enable possible)."""


QUICK_STOP_REACTIONS: dict[int, QuickStopReaction] = {
    0: QuickStopReaction(Ramp.NONE, State.SWITCH_ON_DISABLED),
    1: QuickStopReaction(Ramp.SLOW_DOWN, State.SWITCH_ON_DISABLED),
    2: QuickStopReaction(Ramp.QUICK_STOP, State.SWITCH_ON_DISABLED),
    3: QuickStopReaction(Ramp.CURRENT_LIMIT, State.SWITCH_ON_DISABLED),
    4: QuickStopReaction(Ramp.VOLTAGE_LIMIT, State.SWITCH_ON_DISABLED),
    5: QuickStopReaction(Ramp.SLOW_DOWN, State.QUICK_STOP_ACTIVE),
    6: QuickStopReaction(Ramp.QUICK_STOP, State.QUICK_STOP_ACTIVE),
    7: QuickStopReaction(Ramp.CURRENT_LIMIT, State.QUICK_STOP_ACTIVE),
    8: QuickStopReaction(Ramp.VOLTAGE_LIMIT, State.QUICK_STOP_ACTIVE),
}
DEFAULT_QUICK_STOP_OPTION = 2


def quick_stop_reaction(option_code: int) -> QuickStopReaction:
    """The reaction for a 0x605A value; unknown codes fall back to the default (2)."""
    return QUICK_STOP_REACTIONS.get(option_code, QUICK_STOP_REACTIONS[DEFAULT_QUICK_STOP_OPTION])


# Commanded transitions (CiA 402 numbering): (state, command) -> (new state, transition).
TRANSITIONS: dict[tuple[State, Command], tuple[State, int]] = {
    (State.SWITCH_ON_DISABLED, Command.SHUTDOWN): (State.READY_TO_SWITCH_ON, 2),
    (State.READY_TO_SWITCH_ON, Command.SWITCH_ON): (State.SWITCHED_ON, 3),
    (State.READY_TO_SWITCH_ON, Command.ENABLE_OPERATION): (State.OPERATION_ENABLED, 3),
    (State.SWITCHED_ON, Command.ENABLE_OPERATION): (State.OPERATION_ENABLED, 4),
    (State.OPERATION_ENABLED, Command.SWITCH_ON): (State.SWITCHED_ON, 5),
    (State.SWITCHED_ON, Command.SHUTDOWN): (State.READY_TO_SWITCH_ON, 6),
    (State.READY_TO_SWITCH_ON, Command.DISABLE_VOLTAGE): (State.SWITCH_ON_DISABLED, 7),
    (State.READY_TO_SWITCH_ON, Command.QUICK_STOP): (State.SWITCH_ON_DISABLED, 7),
    (State.OPERATION_ENABLED, Command.SHUTDOWN): (State.READY_TO_SWITCH_ON, 8),
    (State.OPERATION_ENABLED, Command.DISABLE_VOLTAGE): (State.SWITCH_ON_DISABLED, 9),
    (State.SWITCHED_ON, Command.DISABLE_VOLTAGE): (State.SWITCH_ON_DISABLED, 10),
    (State.SWITCHED_ON, Command.QUICK_STOP): (State.SWITCH_ON_DISABLED, 10),
    (State.OPERATION_ENABLED, Command.QUICK_STOP): (State.QUICK_STOP_ACTIVE, 11),
    (State.QUICK_STOP_ACTIVE, Command.DISABLE_VOLTAGE): (State.SWITCH_ON_DISABLED, 12),
    (State.FAULT, Command.FAULT_RESET): (State.SWITCH_ON_DISABLED, 15),
    (State.QUICK_STOP_ACTIVE, Command.ENABLE_OPERATION): (State.OPERATION_ENABLED, 16),
}
"""Ready To Switch On + 0x0F goes straight through transition 3 and the automatic 4."""


def transition(
    state: State,
    controlword: int,
    previous: int = 0,
    quick_stop_option: int = DEFAULT_QUICK_STOP_OPTION,
) -> tuple[State, int | None]:
    """The state after `controlword` and the CiA 402 transition number (None: no change).

    Commands that are illegal or irrelevant in `state` leave it unchanged. Transition 16
    (Quick Stop Active -> Operation Enabled) exists only for option codes 5-8; with option
    code 0 the drive is disabled at once, so transition 11 runs straight into 12.
    """
    new = TRANSITIONS.get((state, decode_command(controlword, previous)))
    if new is None:
        return state, None
    target, number = new
    reaction = quick_stop_reaction(quick_stop_option)
    if number == 16 and reaction.final_state is not State.QUICK_STOP_ACTIVE:
        return state, None
    if number == 11 and reaction.ramp is Ramp.NONE:
        return State.SWITCH_ON_DISABLED, 12
    return target, number


def next_state(
    state: State,
    controlword: int,
    previous: int = 0,
    quick_stop_option: int = DEFAULT_QUICK_STOP_OPTION,
) -> State:
    """The state after receiving `controlword` (see `transition`)."""
    return transition(state, controlword, previous, quick_stop_option)[0]


def initialisation_done(state: State) -> State:
    """Transition 1: Not Ready To Switch On -> Switch On Disabled after self-test."""
    return State.SWITCH_ON_DISABLED if state is State.NOT_READY_TO_SWITCH_ON else state


def fault(state: State) -> State:
    """Transition 13: a fault in any state starts the fault reaction (a fault stays a fault)."""
    return state if state is State.FAULT else State.FAULT_REACTION_ACTIVE


def fault_reaction_done(state: State) -> State:
    """Transition 14: Fault Reaction Active -> Fault when the reaction has finished."""
    return State.FAULT if state is State.FAULT_REACTION_ACTIVE else state


def quick_stop_done(state: State, quick_stop_option: int = DEFAULT_QUICK_STOP_OPTION) -> State:
    """Transition 12 at the end of the quick stop ramp, for option codes 0-4 only."""
    if state is not State.QUICK_STOP_ACTIVE:
        return state
    return quick_stop_reaction(quick_stop_option).final_state


def statusword(
    state: State,
    *,
    voltage_enabled: bool = True,
    remote: bool = True,
    warning: bool = False,
    target_reached: bool = False,
    internal_limit: bool = False,
    following_command: bool | None = None,
) -> int:
    """The statusword for `state` with the standard bit pattern and the given flag bits.

    Bit 5 (quick stop, active low) is 0 only in Quick Stop Active. `following_command`
    (bit 12, cyclic synchronous modes) defaults to "in Operation Enabled".
    """
    _, word = STATUS_PATTERNS[state]
    if state is not State.QUICK_STOP_ACTIVE:
        word |= SW_QUICK_STOP
    if following_command is None:
        following_command = state is State.OPERATION_ENABLED
    for flag, bit in (
        (voltage_enabled, SW_VOLTAGE_ENABLED),
        (remote, SW_REMOTE),
        (warning, SW_WARNING),
        (target_reached, SW_TARGET_REACHED),
        (internal_limit, SW_INTERNAL_LIMIT),
        (following_command, SW_FOLLOWING_COMMAND),
    ):
        if flag:
            word |= bit
    return word


def state_from_statusword(sw: int) -> State:
    """Decode the state from statusword bits 0-3, 5, 6 (master side).

    A word matching no pattern (not possible from a conforming drive) decodes as
    Not Ready To Switch On, the state a master must not drive forward from.
    """
    for state, (mask, value) in STATUS_PATTERNS.items():
        if sw & mask == value:
            return state
    return State.NOT_READY_TO_SWITCH_ON
