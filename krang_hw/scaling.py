"""Every scaled quantity on Krang's bus, defined once and used by encoder and decoder alike
(docs/krang-hardware.md). Pure arithmetic: no I/O.

| signal | raw | SI | scale |
|---|---|---|---|
| position | i32 encoder counts | rad at the wheel | 2π / (4000 · 15) |
| velocity | i32 DS1 | rad/s at the wheel | counts/s = DS1 · k_i · k_s / 2¹⁷ |
| current feedback | i16 DC1 | A | c · k_p / 2¹³ / 10 |
| current command | i16 DC2 | A | counts = A · 2¹⁵ / (k_p / 10), limited to ±k_p/10 A |
| gyro | i16 | rad/s | 0.008 °/s per LSB |
| accelerometer | i16 | m/s² | 0.0003 g per LSB (g = 9.80665 m/s²) |

The right drive is mirrored: ``sign = -1`` applies to its commands, position, velocity and
current alike, so values above this module are in the robot's signs (docs/conventions.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

__all__ = ["I16", "I32", "DriveScaling", "ImuScaling", "Signal"]

I16 = (-(2**15), 2**15 - 1)
I32 = (-(2**31), 2**31 - 1)
STANDARD_GRAVITY = 9.80665  # m/s² per g (the DMU's unit)


@dataclass(frozen=True, slots=True)
class Signal:
    """raw integer ↔ SI value: value = raw · factor. ``encode`` rounds and saturates at the
    raw type's limits, and says whether it had to."""

    name: str
    unit: str
    factor: float
    raw_min: int
    raw_max: int

    def decode(self, raw: int) -> float:
        return raw * self.factor

    def encode(self, value: float) -> tuple[int, bool]:
        """(raw, saturated). ``value`` must be finite."""
        if not math.isfinite(value):
            raise ValueError(f"{self.name}: {value!r} is not finite")
        raw = round(value / self.factor)
        if raw > self.raw_max:
            return self.raw_max, True
        if raw < self.raw_min:
            return self.raw_min, True
        return raw, False

    @property
    def max_value(self) -> float:
        return self.raw_max * self.factor


@dataclass(frozen=True)
class DriveScaling:
    """Scalings of one AMC drive, from its constants read at start-up.

    ``k_p``: peak current in 0.1 A (0x20D8.0C); ``k_s``: switching frequency in Hz
    (0x20D8.24 / 65536 · 1000); ``k_i``: feedback interpolation (0x2032.08); ``sign``: +1, or
    -1 for the mirrored right drive."""

    k_p: int
    k_s: float
    k_i: int
    sign: int = 1
    counts_per_rev: int = 4000
    gear_ratio: float = 15.0
    torque_constant: float = 0.0847  # N·m/A at the motor

    def __post_init__(self) -> None:
        if self.k_p <= 0 or self.k_s <= 0 or self.k_i <= 0:
            raise ValueError(f"drive constants must be > 0: k_p={self.k_p}, k_s={self.k_s}, "
                             f"k_i={self.k_i}")
        if self.sign not in (1, -1):
            raise ValueError("sign must be +1 or -1")

    @cached_property
    def rad_per_count(self) -> float:
        return 2.0 * math.pi / (self.counts_per_rev * self.gear_ratio)

    @cached_property
    def position(self) -> Signal:
        return Signal("position", "rad", self.rad_per_count, *I32)

    @cached_property
    def velocity(self) -> Signal:
        # DS1 → counts/s → rad/s
        return Signal("velocity", "rad/s", self.k_i * self.k_s / 2**17 * self.rad_per_count,
                      *I32)

    @cached_property
    def current_feedback(self) -> Signal:
        return Signal("current (DC1)", "A", self.k_p / 2**13 / 10.0, *I16)

    @cached_property
    def current_command(self) -> Signal:
        return Signal("current (DC2)", "A", (self.k_p / 10.0) / 2**15, *I16)

    @property
    def peak_current(self) -> float:
        """The drive's own limit ±k_p/10 A."""
        return self.k_p / 10.0

    @property
    def wheel_torque_per_amp(self) -> float:
        """N·m at the wheel per A (torque constant × gear ratio, efficiency 1)."""
        return self.torque_constant * self.gear_ratio

    # Values in robot signs <-> raw bus integers (mirror applied here, and only here).
    def decode_position(self, raw: int) -> float:
        return self.sign * self.position.decode(raw)

    def decode_velocity(self, raw: int) -> float:
        return self.sign * self.velocity.decode(raw)

    def decode_current(self, raw: int) -> float:
        return self.sign * self.current_feedback.decode(raw)

    def decode_current_command(self, raw: int) -> float:
        """A DC2 command as the drive reads it, A in robot signs."""
        return self.sign * self.current_command.decode(raw)

    def encode_current(self, amps: float) -> tuple[int, bool]:
        """DC2 counts for a current in robot signs, saturated at ±k_p/10 A."""
        return self.current_command.encode(self.sign * amps)

    def encode_position(self, rad: float) -> tuple[int, bool]:
        return self.position.encode(self.sign * rad)

    def encode_velocity(self, rad_s: float) -> tuple[int, bool]:
        return self.velocity.encode(self.sign * rad_s)

    def encode_current_feedback(self, amps: float) -> tuple[int, bool]:
        return self.current_feedback.encode(self.sign * amps)


@dataclass(frozen=True)
class ImuScaling:
    """The DMU's LSBs (krang-hardware.md)."""

    gyro_lsb_dps: float = 0.008
    accel_lsb_g: float = 0.0003

    @cached_property
    def gyro(self) -> Signal:
        return Signal("angular rate", "rad/s", math.radians(self.gyro_lsb_dps), *I16)

    @cached_property
    def accel(self) -> Signal:
        return Signal("acceleration", "m/s²", self.accel_lsb_g * STANDARD_GRAVITY, *I16)
