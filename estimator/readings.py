"""What the estimator reads: wheel-encoder and DMU samples in SI units, and the DMU's unit
of acceleration. Produced by the bus layer's decoded frames (through the feed) or by the
simulated sensors (``krang_hw.sim.sensors``); the estimator knows nothing of either."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["G0", "EncoderReading", "ImuReading"]

G0 = 9.80665  # m/s² per g: the DMU's unit (standard gravity, not the model's g)


@dataclass(frozen=True)
class EncoderReading:
    """Wheel angles and rates relative to the body (θ + φ, from the start-up zero)."""

    t: float  # s
    angle: tuple[float, float]  # rad at the wheel, (left, right)
    rate: tuple[float, float]  # rad/s at the wheel


@dataclass(frozen=True)
class ImuReading:
    """One DMU sample in sensor axes: rates rad/s, specific force m/s²."""

    t: float
    gyro: tuple[float, float, float]
    accel: tuple[float, float, float]
