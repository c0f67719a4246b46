"""The Silicon Sensing DMU's frames (krang-hardware.md), as pure build/parse functions.

"Frame 0x40, angular rate: 8 bytes, little-endian i16 rate about x, i16 about y, i16 about
z, then u8 status, u8 sequence number. 0.008 °/s per LSB." "Frame 0x50, linear
acceleration: i16 x, i16 y, i16 z, u8 status, u8 sequence. 0.0003 g per LSB." "the driver
toggles streaming by sending id 0x90 with one data byte 0x0F".
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from krang_hw.frames import Frame, ProtocolError, fast_init

__all__ = [
    "ACCEL_ID",
    "RATE_ID",
    "TOGGLE_ID",
    "DmuHalf",
    "build_half",
    "build_toggle",
    "is_toggle",
    "parse_half",
]

RATE_ID = 0x40
ACCEL_ID = 0x50
TOGGLE_ID = 0x90
TOGGLE_BYTE = 0x0F
HALF = struct.Struct("<hhhBB")


@fast_init
@dataclass(frozen=True, slots=True)
class DmuHalf:
    """One of the two frames of a sample: raw i16 x, y, z, status and sequence number."""

    kind: int  # RATE_ID or ACCEL_ID
    x: int
    y: int
    z: int
    status: int
    seq: int
    timestamp: float


def parse_half(frame: Frame) -> DmuHalf:
    if frame.can_id not in (RATE_ID, ACCEL_ID):
        raise ProtocolError(f"0x{frame.can_id:03X} is not a DMU data frame")
    if len(frame.data) != HALF.size:
        raise ProtocolError(f"DMU frame 0x{frame.can_id:03X} must have 8 bytes, "
                            f"got {len(frame.data)}")
    x, y, z, status, seq = HALF.unpack(frame.data)
    return DmuHalf(frame.can_id, x, y, z, status, seq, frame.timestamp)


def build_half(kind: int, x: int, y: int, z: int, status: int, seq: int) -> Frame:
    return Frame(kind, HALF.pack(x, y, z, status, seq & 0xFF))


def build_toggle() -> Frame:
    return Frame(TOGGLE_ID, bytes([TOGGLE_BYTE]))


def is_toggle(frame: Frame) -> bool:
    return frame.can_id == TOGGLE_ID and frame.data == bytes([TOGGLE_BYTE])
