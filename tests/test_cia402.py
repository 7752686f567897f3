"""CiA 402 statusword decoding, controlword commands and the device state machine."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from firmware_bridge import cia402
from firmware_bridge.cia402 import Command, State

# design.md facts: (mask, value) of each state
FACTS = {State.SWITCH_ON_DISABLED: (0x4F, 0x40), State.READY_TO_SWITCH_ON: (0x6F, 0x21),
         State.SWITCHED_ON: (0x6F, 0x23), State.OPERATION_ENABLED: (0x6F, 0x27),
         State.QUICK_STOP_ACTIVE: (0x6F, 0x07), State.FAULT: (0x4F, 0x08)}


@pytest.mark.parametrize("state", list(FACTS))
def test_statusword_patterns_match_cia402(state):
    mask, value = FACTS[state]
    sw = cia402.statusword_for(state, cia402.SW_TARGET_REACHED)
    assert sw & mask == value
    assert cia402.decode_state(sw) == state


def test_epos4_enabled_statusword_decodes():
    assert cia402.decode_state(0x0437) == State.OPERATION_ENABLED  # value seen on EPOS4
    assert cia402.decode_state(0x0408) == State.FAULT
    assert cia402.decode_state(0x0140) == State.SWITCH_ON_DISABLED


@given(st.integers(0, 0xFFFF))
def test_decode_state_never_raises(sw):
    state = cia402.decode_state(sw)
    assert state is None or isinstance(state, State)


@given(st.sampled_from(list(State)), st.integers(0, 0xFFFF))
def test_extra_bits_never_change_the_state(state, extra):
    assert cia402.decode_state(cia402.statusword_for(state, extra)) == state


@pytest.mark.parametrize(("cw", "cmd"), [(0x00, Command.DISABLE_VOLTAGE),
                                         (0x02, Command.QUICK_STOP),
                                         (0x06, Command.SHUTDOWN), (0x07, Command.SWITCH_ON),
                                         (0x0F, Command.ENABLE_OPERATION),
                                         (0x8F, Command.ENABLE_OPERATION)])
def test_controlword_commands(cw, cmd):
    assert cia402.decode_command(cw) == cmd


def test_enable_sequence_transitions():
    s = State.SWITCH_ON_DISABLED
    s = cia402.device_transition(s, 0x06, 0)
    assert s == State.READY_TO_SWITCH_ON
    s = cia402.device_transition(s, 0x07, 0x06)
    assert s == State.SWITCHED_ON
    s = cia402.device_transition(s, 0x0F, 0x07)
    assert s == State.OPERATION_ENABLED
    assert cia402.device_transition(s, 0x02, 0x0F) == State.QUICK_STOP_ACTIVE
    assert cia402.device_transition(s, 0x07, 0x0F) == State.SWITCHED_ON
    assert cia402.device_transition(s, 0x06, 0x0F) == State.READY_TO_SWITCH_ON
    assert cia402.device_transition(s, 0x00, 0x0F) == State.SWITCH_ON_DISABLED


def test_shutdown_needed_before_switch_on():
    assert cia402.device_transition(State.SWITCH_ON_DISABLED, 0x0F, 0) == \
        State.SWITCH_ON_DISABLED


def test_fault_reset_needs_a_rising_edge():
    assert cia402.device_transition(State.FAULT, 0x80, 0x80) == State.FAULT
    assert cia402.device_transition(State.FAULT, 0x0F, 0x00) == State.FAULT
    assert cia402.device_transition(State.FAULT, 0x80, 0x00) == State.SWITCH_ON_DISABLED


def test_quick_stop_holds_then_disables():
    s = cia402.device_transition(State.OPERATION_ENABLED, 0x02, 0x0F)
    assert cia402.device_transition(s, 0x02, 0x02) == State.QUICK_STOP_ACTIVE
    assert cia402.device_transition(s, 0x00, 0x02) == State.SWITCH_ON_DISABLED
    assert cia402.device_transition(s, 0x0F, 0x02) == State.OPERATION_ENABLED


@pytest.mark.parametrize("start", list(State))
def test_master_reaches_enabled_from_every_state(start):
    state, cw = start, 0
    for _ in range(6):
        cw_next = cia402.controlword_towards(state, State.OPERATION_ENABLED, cw)
        state = cia402.device_transition(state, cw_next, cw)
        cw = cw_next
        if state == State.OPERATION_ENABLED:
            break
    assert state == State.OPERATION_ENABLED


@pytest.mark.parametrize("start", [State.OPERATION_ENABLED, State.SWITCHED_ON, State.FAULT])
def test_master_disables(start):
    state, cw = start, 0x0F
    for _ in range(3):
        cw, prev = cia402.controlword_towards(state, State.SWITCH_ON_DISABLED, cw), cw
        state = cia402.device_transition(state, cw, prev)
    assert state in (State.SWITCH_ON_DISABLED, State.FAULT)


def test_unsupported_goal_is_named():
    with pytest.raises(ValueError, match="SWITCHED_ON"):
        cia402.controlword_towards(State.READY_TO_SWITCH_ON, State.SWITCHED_ON, 0)
