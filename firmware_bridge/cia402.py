"""CiA 402 drive profile: statusword states, controlword commands, the device state machine.

Used by both sides of the wire: the EPOS4 driver decodes statuswords and picks the next
controlword towards a goal state; the emulated drive runs :func:`device_transition`.
Mode of operation: cyclic synchronous position (CSP, 8) is the one this project uses.
"""

from __future__ import annotations

import enum

__all__ = [
    "CSP_MODE",
    "Command",
    "State",
    "controlword_towards",
    "decode_command",
    "decode_state",
    "device_transition",
    "statusword_for",
]

CSP_MODE = 8  #: 0x6060 / 0x6061 value of cyclic synchronous position mode

# Controlword commands (bit 7 low). Fault reset is a rising edge of bit 7.
CW_DISABLE_VOLTAGE = 0x0000
CW_QUICK_STOP = 0x0002
CW_SHUTDOWN = 0x0006
CW_SWITCH_ON = 0x0007
CW_ENABLE_OPERATION = 0x000F
CW_FAULT_RESET = 0x0080

# Statusword bits besides the state bits.
SW_VOLTAGE_ENABLED = 0x0010
SW_WARNING = 0x0080
SW_REMOTE = 0x0200
SW_TARGET_REACHED = 0x0400
SW_FOLLOWS_COMMAND = 0x1000  # CSP: drive follows the command value
SW_FOLLOWING_ERROR = 0x2000  # CSP: following error


class State(enum.IntEnum):
    """CiA 402 power state machine states."""

    NOT_READY_TO_SWITCH_ON = 0
    SWITCH_ON_DISABLED = 1
    READY_TO_SWITCH_ON = 2
    SWITCHED_ON = 3
    OPERATION_ENABLED = 4
    QUICK_STOP_ACTIVE = 5
    FAULT_REACTION_ACTIVE = 6
    FAULT = 7


class Command(enum.IntEnum):
    """A controlword decoded to the CiA 402 command it carries (bit 7 aside)."""

    DISABLE_VOLTAGE = 0
    QUICK_STOP = 1
    SHUTDOWN = 2
    SWITCH_ON = 3  # also "disable operation"
    ENABLE_OPERATION = 4


# (mask, value, state), checked in order; the 0x6F masks go first (they are the stricter ones).
_STATE_PATTERNS: tuple[tuple[int, int, State], ...] = (
    (0x6F, 0x21, State.READY_TO_SWITCH_ON),
    (0x6F, 0x23, State.SWITCHED_ON),
    (0x6F, 0x27, State.OPERATION_ENABLED),
    (0x6F, 0x07, State.QUICK_STOP_ACTIVE),
    (0x4F, 0x0F, State.FAULT_REACTION_ACTIVE),
    (0x4F, 0x08, State.FAULT),
    (0x4F, 0x40, State.SWITCH_ON_DISABLED),
    (0x4F, 0x00, State.NOT_READY_TO_SWITCH_ON),
)

_STATE_BITS: dict[State, int] = {
    State.NOT_READY_TO_SWITCH_ON: 0x00,
    State.SWITCH_ON_DISABLED: 0x40,
    State.READY_TO_SWITCH_ON: 0x21 | SW_VOLTAGE_ENABLED,
    State.SWITCHED_ON: 0x23 | SW_VOLTAGE_ENABLED,
    State.OPERATION_ENABLED: 0x27 | SW_VOLTAGE_ENABLED,
    State.QUICK_STOP_ACTIVE: 0x07 | SW_VOLTAGE_ENABLED,
    State.FAULT_REACTION_ACTIVE: 0x0F | SW_VOLTAGE_ENABLED,
    State.FAULT: 0x08,
}


def decode_state(statusword: int) -> State | None:
    """The CiA 402 state a statusword reports, or None for a pattern no state has."""
    for mask, value, state in _STATE_PATTERNS:
        if statusword & mask == value:
            return state
    return None


def statusword_for(state: State, extra: int = 0) -> int:
    """A statusword (uint16) reporting ``state``, OR-ed with ``extra`` non-state bits."""
    return (_STATE_BITS[state] | (extra & ~0x6F)) & 0xFFFF


def decode_command(controlword: int) -> Command | None:
    """The command a controlword carries (bit 7 ignored); None for a reserved pattern."""
    cw = controlword & 0x0F
    if cw & 0x02 == 0:
        return Command.DISABLE_VOLTAGE
    if cw & 0x06 == 0x02:
        return Command.QUICK_STOP
    if cw & 0x07 == 0x06:
        return Command.SHUTDOWN
    if cw == 0x07:
        return Command.SWITCH_ON
    if cw == 0x0F:
        return Command.ENABLE_OPERATION
    return None  # pragma: no cover - the cases above cover every 4-bit value


def device_transition(state: State, controlword: int, previous_controlword: int) -> State:
    """The state a CiA 402 device enters when it receives ``controlword`` in ``state``.

    ``previous_controlword`` is the one received before (fault reset needs a rising edge of
    bit 7). Fault reaction is taken as instantaneous; quick stop active stays until the master
    disables voltage or enables operation again (quick stop option codes 5-8 behaviour).
    """
    if state in (State.FAULT, State.FAULT_REACTION_ACTIVE):
        if controlword & 0x80 and not previous_controlword & 0x80:
            return State.SWITCH_ON_DISABLED
        return State.FAULT
    if state == State.NOT_READY_TO_SWITCH_ON:
        return State.SWITCH_ON_DISABLED
    cmd = decode_command(controlword)
    if state == State.SWITCH_ON_DISABLED:
        return State.READY_TO_SWITCH_ON if cmd == Command.SHUTDOWN else state
    if cmd in (Command.DISABLE_VOLTAGE, Command.QUICK_STOP):
        if state in (State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE) and \
                cmd == Command.QUICK_STOP:
            return State.QUICK_STOP_ACTIVE
        return State.SWITCH_ON_DISABLED
    if state == State.READY_TO_SWITCH_ON:
        if cmd == Command.SWITCH_ON:
            return State.SWITCHED_ON
        if cmd == Command.ENABLE_OPERATION:
            return State.OPERATION_ENABLED  # transitions 3 and 4 in one step
        return state
    if state == State.SWITCHED_ON:
        if cmd == Command.SHUTDOWN:
            return State.READY_TO_SWITCH_ON
        if cmd == Command.ENABLE_OPERATION:
            return State.OPERATION_ENABLED
        return state
    if state == State.OPERATION_ENABLED:
        if cmd == Command.SHUTDOWN:
            return State.READY_TO_SWITCH_ON
        if cmd == Command.SWITCH_ON:
            return State.SWITCHED_ON
        return state
    if state == State.QUICK_STOP_ACTIVE:
        return State.OPERATION_ENABLED if cmd == Command.ENABLE_OPERATION else state
    return state  # pragma: no cover


def controlword_towards(state: State | None, goal: State, previous_controlword: int) -> int:
    """The controlword a master sends next to move a drive from ``state`` towards ``goal``.

    ``goal`` is OPERATION_ENABLED, SWITCH_ON_DISABLED (disabled) or QUICK_STOP_ACTIVE. A fault
    is reset with a rising edge of bit 7: the word alternates 0x00 / 0x80 until it clears.
    """
    if state in (State.FAULT, State.FAULT_REACTION_ACTIVE):
        if goal == State.OPERATION_ENABLED:
            return CW_DISABLE_VOLTAGE if previous_controlword & 0x80 else CW_FAULT_RESET
        return CW_DISABLE_VOLTAGE
    if goal == State.SWITCH_ON_DISABLED:
        return CW_DISABLE_VOLTAGE
    if goal == State.QUICK_STOP_ACTIVE:
        if state in (State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE):
            return CW_QUICK_STOP
        return CW_DISABLE_VOLTAGE
    if goal != State.OPERATION_ENABLED:
        raise ValueError(f"goal state {goal.name} unsupported: use OPERATION_ENABLED, "
                         "SWITCH_ON_DISABLED or QUICK_STOP_ACTIVE")
    if state in (None, State.NOT_READY_TO_SWITCH_ON, State.SWITCH_ON_DISABLED):
        return CW_SHUTDOWN
    if state == State.READY_TO_SWITCH_ON:
        return CW_SWITCH_ON
    return CW_ENABLE_OPERATION  # switched on, enabled, quick stop active (transition 16)
