"""The AMC drives' custom PDOs (krang-hardware.md), as pure build/parse functions.

"Custom PDO COB-IDs: 0x200 + 7*id + k": k = 0 position command, 1 velocity command,
2 current command (RPDOs, to the drive); 3 actual position, 4 actual velocity, 5 actual
current, 6 statusword (TPDOs, from the drive).
"""

from __future__ import annotations

import enum
import struct
from dataclasses import dataclass

from krang_hw.frames import Frame, ProtocolError, fast_init

__all__ = [
    "CONTROLWORD_CURRENT_MODE", "Feedback", "Pdo", "build_current_command", "build_feedback",
    "parse_current_command", "parse_feedback", "pdo_id", "pdo_of", "unpack_feedback",
]


class Pdo(enum.IntEnum):
    """k in 0x200 + 7·id + k."""

    POSITION_COMMAND = 0
    VELOCITY_COMMAND = 1
    CURRENT_COMMAND = 2
    POSITION = 3
    VELOCITY = 4
    CURRENT = 5
    STATUSWORD = 6


def pdo_id(node_id: int, pdo: Pdo) -> int:
    return 0x200 + 7 * node_id + int(pdo)


def pdo_of(can_id: int, node_id: int) -> Pdo | None:
    k = can_id - 0x200 - 7 * node_id
    return Pdo(k) if 0 <= k <= 6 else None


# "Current command frame (RPDO k=2): 4 data bytes, little-endian: controlword u16 = 0x008F,
#  then current i16 in DC2 units"
CURRENT_COMMAND = struct.Struct("<Hh")
CONTROLWORD_CURRENT_MODE = 0x008F
# "position: i32 at bytes 2-5", "velocity: i32 at bytes 2-5", bytes 0-1 the statusword
FEEDBACK_I32 = struct.Struct("<Hi")
# "current: i16 at bytes 2-3"
FEEDBACK_I16 = struct.Struct("<Hh")
# "statusword: u16 at bytes 0-1"
STATUSWORD = struct.Struct("<H")


def build_current_command(node_id: int, counts: int,
                          controlword: int = CONTROLWORD_CURRENT_MODE) -> Frame:
    """The current command RPDO; ``counts`` in DC2 (already limited and signed)."""
    return Frame(pdo_id(node_id, Pdo.CURRENT_COMMAND), CURRENT_COMMAND.pack(controlword, counts))


def parse_current_command(frame: Frame) -> tuple[int, int]:
    """(controlword, DC2 counts), as the drive reads it."""
    if len(frame.data) != CURRENT_COMMAND.size:
        raise ProtocolError(f"current command must have 4 bytes, got {len(frame.data)}: {frame}")
    cw, counts = CURRENT_COMMAND.unpack(frame.data)
    return cw, counts


@fast_init
@dataclass(frozen=True, slots=True)
class Feedback:
    """One decoded TPDO: which one, the statusword (bytes 0-1) and the raw value."""

    pdo: Pdo
    statusword: int
    raw: int | None  # counts / DS1 / DC1; None for the statusword TPDO


_LAYOUT = {Pdo.POSITION: FEEDBACK_I32, Pdo.VELOCITY: FEEDBACK_I32, Pdo.CURRENT: FEEDBACK_I16}


def parse_feedback(pdo: Pdo, data: bytes) -> Feedback:
    """Decode a TPDO's bytes. Longer frames than the layout are accepted (the drive may
    pad to its mapped length); shorter ones are a ProtocolError."""
    return Feedback(pdo, *unpack_feedback(pdo, data))


def unpack_feedback(pdo: Pdo, data: bytes) -> tuple[int, int | None]:
    """``parse_feedback`` without its object: (statusword, raw value or None)."""
    if pdo == Pdo.STATUSWORD:
        if len(data) < STATUSWORD.size:
            raise ProtocolError(f"statusword TPDO needs 2 bytes, got {len(data)}")
        return STATUSWORD.unpack_from(data)[0], None
    layout = _LAYOUT.get(pdo)
    if layout is None:
        raise ProtocolError(f"{pdo.name} is not a feedback TPDO")
    if len(data) < layout.size:
        raise ProtocolError(f"{pdo.name} TPDO needs {layout.size} bytes, got {len(data)}")
    sw, raw = layout.unpack_from(data)
    return sw, raw


def build_feedback(node_id: int, pdo: Pdo, statusword: int, raw: int | None = None) -> Frame:
    """A TPDO as the drive sends it (for the virtual drive and tests)."""
    if pdo == Pdo.STATUSWORD:
        return Frame(pdo_id(node_id, pdo), STATUSWORD.pack(statusword))
    layout = _LAYOUT[pdo]
    return Frame(pdo_id(node_id, pdo), layout.pack(statusword, raw if raw is not None else 0))
