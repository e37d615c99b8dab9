"""CiA 402 state machine: every transition, ignored commands, statusword patterns."""

import itertools

import pytest
from hypothesis import given
from hypothesis import strategies as st

from servohil.protocol import cia402
from servohil.protocol.cia402 import (
    DISABLE_OPERATION,
    DISABLE_VOLTAGE,
    ENABLE_OPERATION,
    FAULT_RESET,
    QUICK_STOP,
    SHUTDOWN,
    SWITCH_ON,
    State,
    next_state,
    state_from_statusword,
    statusword,
    transition,
)

S = State

# (from, controlword, to, CiA 402 transition number), quick stop option code 2 (default).
COMMANDED = [
    (S.SWITCH_ON_DISABLED, SHUTDOWN, S.READY_TO_SWITCH_ON, 2),
    (S.READY_TO_SWITCH_ON, SWITCH_ON, S.SWITCHED_ON, 3),
    (S.READY_TO_SWITCH_ON, ENABLE_OPERATION, S.OPERATION_ENABLED, 3),
    (S.SWITCHED_ON, ENABLE_OPERATION, S.OPERATION_ENABLED, 4),
    (S.OPERATION_ENABLED, DISABLE_OPERATION, S.SWITCHED_ON, 5),
    (S.SWITCHED_ON, SHUTDOWN, S.READY_TO_SWITCH_ON, 6),
    (S.READY_TO_SWITCH_ON, DISABLE_VOLTAGE, S.SWITCH_ON_DISABLED, 7),
    (S.READY_TO_SWITCH_ON, QUICK_STOP, S.SWITCH_ON_DISABLED, 7),
    (S.OPERATION_ENABLED, SHUTDOWN, S.READY_TO_SWITCH_ON, 8),
    (S.OPERATION_ENABLED, DISABLE_VOLTAGE, S.SWITCH_ON_DISABLED, 9),
    (S.SWITCHED_ON, DISABLE_VOLTAGE, S.SWITCH_ON_DISABLED, 10),
    (S.SWITCHED_ON, QUICK_STOP, S.SWITCH_ON_DISABLED, 10),
    (S.OPERATION_ENABLED, QUICK_STOP, S.QUICK_STOP_ACTIVE, 11),
    (S.QUICK_STOP_ACTIVE, DISABLE_VOLTAGE, S.SWITCH_ON_DISABLED, 12),
    (S.FAULT, FAULT_RESET, S.SWITCH_ON_DISABLED, 15),
]


@pytest.mark.parametrize(("start", "cw", "end", "number"), COMMANDED)
def test_commanded_transition(start, cw, end, number):
    assert transition(start, cw) == (end, number)
    assert next_state(start, cw) == end


def test_transition_table_covers_the_standard():
    numbers = {n for _, _, _, n in COMMANDED} | {16}
    assert numbers == {2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 15, 16}


@pytest.mark.parametrize("option", [5, 6, 7, 8])
def test_transition_16_quick_stop_active_back_to_enabled(option):
    assert transition(S.QUICK_STOP_ACTIVE, ENABLE_OPERATION, QUICK_STOP, option) == (
        S.OPERATION_ENABLED,
        16,
    )


@pytest.mark.parametrize("option", [0, 1, 2, 3, 4])
def test_no_transition_16_for_option_codes_0_to_4(option):
    assert transition(S.QUICK_STOP_ACTIVE, ENABLE_OPERATION, QUICK_STOP, option) == (
        S.QUICK_STOP_ACTIVE,
        None,
    )


def test_quick_stop_option_0_disables_at_once():
    assert transition(S.OPERATION_ENABLED, QUICK_STOP, ENABLE_OPERATION, 0) == (
        S.SWITCH_ON_DISABLED,
        12,
    )


@pytest.mark.parametrize(
    ("option", "after_ramp"),
    [(1, S.SWITCH_ON_DISABLED), (2, S.SWITCH_ON_DISABLED), (6, S.QUICK_STOP_ACTIVE)],
)
def test_quick_stop_ramp_then_final_state(option, after_ramp):
    state = next_state(S.OPERATION_ENABLED, QUICK_STOP, ENABLE_OPERATION, option)
    assert state is S.QUICK_STOP_ACTIVE
    assert cia402.quick_stop_done(state, option) is after_ramp


def test_quick_stop_reactions_as_data():
    assert cia402.quick_stop_reaction(0).ramp is cia402.Ramp.NONE
    assert cia402.quick_stop_reaction(2).ramp is cia402.Ramp.QUICK_STOP
    assert cia402.quick_stop_reaction(6).final_state is S.QUICK_STOP_ACTIVE
    assert cia402.quick_stop_reaction(99) == cia402.quick_stop_reaction(2)


def test_automatic_transitions():
    assert cia402.initialisation_done(S.NOT_READY_TO_SWITCH_ON) is S.SWITCH_ON_DISABLED
    assert cia402.fault_reaction_done(S.FAULT_REACTION_ACTIVE) is S.FAULT
    assert cia402.fault_reaction_done(S.OPERATION_ENABLED) is S.OPERATION_ENABLED
    assert cia402.quick_stop_done(S.SWITCHED_ON) is S.SWITCHED_ON


@pytest.mark.parametrize("state", [s for s in S if s is not S.FAULT])
def test_fault_transition_13_from_every_state(state):
    assert cia402.fault(state) is S.FAULT_REACTION_ACTIVE


def test_fault_stays_fault():
    assert cia402.fault(S.FAULT) is S.FAULT


def test_fault_reset_needs_a_rising_edge():
    assert next_state(S.FAULT, FAULT_RESET, previous=FAULT_RESET) is S.FAULT
    assert next_state(S.FAULT, FAULT_RESET | SHUTDOWN, previous=0) is S.SWITCH_ON_DISABLED
    assert next_state(S.FAULT, SHUTDOWN, previous=FAULT_RESET) is S.FAULT


COMMANDS = {
    "shutdown": SHUTDOWN,
    "switch on": SWITCH_ON,
    "enable operation": ENABLE_OPERATION,
    "disable voltage": DISABLE_VOLTAGE,
    "quick stop": QUICK_STOP,
    "fault reset": FAULT_RESET,
}
LEGAL = {(start, cw) for start, cw, _, _ in COMMANDED} | {(S.QUICK_STOP_ACTIVE, ENABLE_OPERATION)}


@pytest.mark.parametrize(
    ("state", "name"),
    [
        (state, name)
        for state, (name, cw) in itertools.product(S, COMMANDS.items())
        if (state, cw) not in LEGAL
    ],
)
def test_illegal_or_irrelevant_commands_are_ignored(state, name):
    assert transition(state, COMMANDS[name]) == (state, None)


def test_not_ready_and_fault_reaction_ignore_every_controlword():
    for cw in range(0x100):
        for state in (S.NOT_READY_TO_SWITCH_ON, S.FAULT_REACTION_ACTIVE):
            assert next_state(state, cw) is state


def test_full_power_up_sequence():
    state = cia402.initialisation_done(S.NOT_READY_TO_SWITCH_ON)
    for cw in (SHUTDOWN, SWITCH_ON, ENABLE_OPERATION):
        state = next_state(state, cw)
    assert state is S.OPERATION_ENABLED


@pytest.mark.parametrize(
    ("state", "low_bits"),
    [
        (S.NOT_READY_TO_SWITCH_ON, 0x20),
        (S.SWITCH_ON_DISABLED, 0x60),
        (S.READY_TO_SWITCH_ON, 0x21),
        (S.SWITCHED_ON, 0x23),
        (S.OPERATION_ENABLED, 0x27),
        (S.QUICK_STOP_ACTIVE, 0x07),
        (S.FAULT_REACTION_ACTIVE, 0x2F),
        (S.FAULT, 0x28),
    ],
)
def test_statusword_patterns(state, low_bits):
    sw = statusword(state, voltage_enabled=False, remote=False, following_command=False)
    assert sw == low_bits
    assert state_from_statusword(sw) is state
    assert state_from_statusword(statusword(state)) is state


def test_statusword_flag_bits():
    sw = statusword(S.OPERATION_ENABLED, warning=True, target_reached=True, internal_limit=True)
    assert sw == 0x27 | 1 << 4 | 1 << 7 | 1 << 9 | 1 << 10 | 1 << 11 | 1 << 12


@given(st.integers(0, 0xFFFF))
def test_state_from_statusword_is_total_and_consistent(sw):
    state = state_from_statusword(sw)
    mask, value = cia402.STATUS_PATTERNS[state]
    assert sw & mask == value or state is S.NOT_READY_TO_SWITCH_ON


@given(
    st.sampled_from(list(S)),
    st.integers(0, 0xFFFF),
    st.integers(0, 0xFFFF),
    st.integers(-0x8000, 0x7FFF),
)
def test_next_state_is_total(state, cw, previous, option):
    assert isinstance(next_state(state, cw, previous, option), State)
