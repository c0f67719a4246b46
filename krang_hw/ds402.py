"""The AMC drives' DS402-style power state machine, as data: states from the statusword,
commands from the controlword, transitions in a table. Pure; no I/O.

Statusword states (value under mask), as krang-hardware.md gives them: not ready 0x00/0x4F,
switch-on disabled 0x40/0x4F, ready 0x21/0x6F, switched on 0x23/0x6F, operation enabled
0x27/0x6F, fault 0x08/0x4F, quick stop 0x03/0x6F. (CiA 402 itself has quick stop active
at 0x07/0x6F; the hardware facts are followed. Fault reaction active 0x0F/0x4F is added
from CiA 402.)
"""

from __future__ import annotations

import enum

from krang_hw.frames import ProtocolError

__all__ = [
    "OPERATION_ENABLED_MASK",
    "TRANSITIONS",
    "Command",
    "DriveState",
    "TransitionError",
    "command_of",
    "next_state",
    "state_of",
    "statusword_of",
]


class DriveState(enum.Enum):
    NOT_READY_TO_SWITCH_ON = "not ready to switch on"
    SWITCH_ON_DISABLED = "switch on disabled"
    READY_TO_SWITCH_ON = "ready to switch on"
    SWITCHED_ON = "switched on"
    OPERATION_ENABLED = "operation enabled"
    QUICK_STOP_ACTIVE = "quick stop active"
    FAULT_REACTION_ACTIVE = "fault reaction active"
    FAULT = "fault"


# (mask, value, state), checked in order
_STATUS_TABLE: tuple[tuple[int, int, DriveState], ...] = (
    (0x4F, 0x00, DriveState.NOT_READY_TO_SWITCH_ON),
    (0x4F, 0x40, DriveState.SWITCH_ON_DISABLED),
    (0x6F, 0x21, DriveState.READY_TO_SWITCH_ON),
    (0x6F, 0x23, DriveState.SWITCHED_ON),
    (0x6F, 0x27, DriveState.OPERATION_ENABLED),
    (0x6F, 0x03, DriveState.QUICK_STOP_ACTIVE),
    (0x4F, 0x0F, DriveState.FAULT_REACTION_ACTIVE),
    (0x4F, 0x08, DriveState.FAULT),
)
# "until the statusword showed operation enabled (statusword & 0x6F == 0x27)"
OPERATION_ENABLED_MASK = (0x6F, 0x27)
_CANONICAL = {state: value for _, value, state in _STATUS_TABLE}


def _state_by_table(statusword: int) -> DriveState | None:
    for mask, value, state in _STATUS_TABLE:
        if statusword & mask == value:
            return state
    return None


# every mask of the table lies within 0x6F: the state is a function of those 7 bits, looked
# up once per feedback frame (6,000 a second) instead of walking the table
_STATE_BITS = 0x6F
_STATE_OF_BITS = tuple(_state_by_table(b) for b in range(_STATE_BITS + 1))
assert all(mask & ~_STATE_BITS == 0 for mask, _, _ in _STATUS_TABLE)


def state_of(statusword: int) -> DriveState | None:
    """The state a statusword reports, or None for a pattern outside the table."""
    return _STATE_OF_BITS[statusword & _STATE_BITS]


def statusword_of(state: DriveState) -> int:
    """The canonical statusword of ``state`` (what the virtual drive reports)."""
    return _CANONICAL[state]


class Command(enum.IntEnum):
    """Controlword commands (value of bits 0-3 and 7)."""

    DISABLE_VOLTAGE = 0x00
    QUICK_STOP = 0x02
    SHUTDOWN = 0x06
    SWITCH_ON = 0x07  # also "disable operation" from operation enabled
    ENABLE_OPERATION = 0x0F
    FAULT_RESET = 0x80


def command_of(controlword: int, previous: int = 0, fault: bool = False) -> Command | None:
    """Decode a controlword. In the fault state only bit 7's rising edge (against
    ``previous``) means anything: FAULT_RESET, else None. Elsewhere bits 0-3 decide; the
    current command PDO's 0x008F then reads as ENABLE_OPERATION."""
    if fault:
        return Command.FAULT_RESET if controlword & 0x80 and not previous & 0x80 else None
    if not controlword & 0x02:
        return Command.DISABLE_VOLTAGE
    if not controlword & 0x04:
        return Command.QUICK_STOP
    if not controlword & 0x01:
        return Command.SHUTDOWN
    if not controlword & 0x08:
        return Command.SWITCH_ON
    return Command.ENABLE_OPERATION


S, C = DriveState, Command
TRANSITIONS: dict[tuple[DriveState, Command], DriveState] = {
    (S.SWITCH_ON_DISABLED, C.SHUTDOWN): S.READY_TO_SWITCH_ON,
    (S.READY_TO_SWITCH_ON, C.SWITCH_ON): S.SWITCHED_ON,
    (S.READY_TO_SWITCH_ON, C.DISABLE_VOLTAGE): S.SWITCH_ON_DISABLED,
    (S.READY_TO_SWITCH_ON, C.QUICK_STOP): S.SWITCH_ON_DISABLED,
    (S.READY_TO_SWITCH_ON, C.SHUTDOWN): S.READY_TO_SWITCH_ON,
    (S.SWITCHED_ON, C.ENABLE_OPERATION): S.OPERATION_ENABLED,
    (S.SWITCHED_ON, C.SHUTDOWN): S.READY_TO_SWITCH_ON,
    (S.SWITCHED_ON, C.DISABLE_VOLTAGE): S.SWITCH_ON_DISABLED,
    (S.SWITCHED_ON, C.QUICK_STOP): S.SWITCH_ON_DISABLED,
    (S.SWITCHED_ON, C.SWITCH_ON): S.SWITCHED_ON,
    (S.OPERATION_ENABLED, C.SWITCH_ON): S.SWITCHED_ON,
    (S.OPERATION_ENABLED, C.SHUTDOWN): S.READY_TO_SWITCH_ON,
    (S.OPERATION_ENABLED, C.DISABLE_VOLTAGE): S.SWITCH_ON_DISABLED,
    (S.OPERATION_ENABLED, C.QUICK_STOP): S.QUICK_STOP_ACTIVE,
    (S.OPERATION_ENABLED, C.ENABLE_OPERATION): S.OPERATION_ENABLED,
    (S.QUICK_STOP_ACTIVE, C.ENABLE_OPERATION): S.OPERATION_ENABLED,
    (S.QUICK_STOP_ACTIVE, C.DISABLE_VOLTAGE): S.SWITCH_ON_DISABLED,
    (S.FAULT, C.FAULT_RESET): S.SWITCH_ON_DISABLED,
    (S.SWITCH_ON_DISABLED, C.DISABLE_VOLTAGE): S.SWITCH_ON_DISABLED,
}
del S, C


class TransitionError(ProtocolError):
    """A controlword command that the drive's state does not accept."""

    def __init__(self, state: DriveState, command: Command) -> None:
        super().__init__(f"command {command.name} is not valid in state '{state.value}'")
        self.state, self.command = state, command


def next_state(state: DriveState, command: Command) -> DriveState:
    try:
        return TRANSITIONS[(state, command)]
    except KeyError:
        raise TransitionError(state, command) from None
