"""CAN bus timing of classic frames (docs/krang-hardware.md, "Bus"): how long a frame
holds the bus, the load of a set of frames, and the budget of Krang's configured traffic."""

from __future__ import annotations

from dataclasses import dataclass

from krang_hw.amc_codec import CURRENT_COMMAND, FEEDBACK_I16, FEEDBACK_I32, STATUSWORD
from krang_hw.dmu_codec import HALF

__all__ = ["BusBudget", "frame_bits_worst", "krang_budget", "load_percent"]

WARN_PERCENT = 90.0
REFUSE_PERCENT = 100.0


def frame_bits_worst(n_data: int) -> int:
    """Bit times of a classic 11-bit-ID frame with ``n_data`` bytes at worst-case bit
    stuffing, interframe space included: 44 + 8n + ⌊(34 + 8n - 1)/4⌋ + 3."""
    if not 0 <= n_data <= 8:
        raise ValueError(f"a classic CAN frame has 0-8 data bytes, not {n_data}")
    return 44 + 8 * n_data + (34 + 8 * n_data - 1) // 4 + 3


def load_percent(bits: int, seconds: float, bitrate: float = 1_000_000.0) -> float:
    """Bus load in % of ``bitrate`` (bit/s) of ``bits`` bit times sent over ``seconds``."""
    if seconds <= 0:
        return 0.0
    return 100.0 * bits / (bitrate * seconds)


@dataclass(frozen=True)
class BusBudget:
    """The periodic traffic of a configuration: (what, data bytes, frames/s) per stream, and
    its load at worst-case bit stuffing in % of ``bitrate`` (bit/s)."""

    streams: tuple[tuple[str, int, float], ...]
    bitrate: float

    @property
    def bits_per_s(self) -> float:
        return sum(frame_bits_worst(n) * rate for _, n, rate in self.streams)

    @property
    def percent(self) -> float:
        return 100.0 * self.bits_per_s / self.bitrate

    @property
    def verdict(self) -> str:
        """"ok", "warn" (above 90%: frames will queue and trail their samples) or "refuse"
        (above 100%: the bus cannot carry it)."""
        p = self.percent
        return "refuse" if p > REFUSE_PERCENT else "warn" if p > WARN_PERCENT else "ok"

    def describe(self) -> str:
        parts = ", ".join(f"{name} {rate:.0f}/s×{n} B" for name, n, rate in self.streams)
        return (f"configured bus load {self.percent:.1f}% of {self.bitrate / 1e6:g} Mbit/s "
                f"at worst-case bit stuffing ({parts})")


_TPDO_BYTES = ((0, "statusword", STATUSWORD.size), (1, "position", FEEDBACK_I32.size),
               (2, "velocity", FEEDBACK_I32.size), (3, "current", FEEDBACK_I16.size))


def krang_budget(tpdo_mask: int, tpdo_period_ms: int, imu_rate_hz: float,
                 command_rate_hz: float, bitrate: float = 1_000_000.0,
                 drives: int = 2) -> BusBudget:
    """Krang's periodic frames: each drive's Timer-1 TPDOs (``tpdo_mask`` bits, every
    ``tpdo_period_ms``), the DMU's two frames per sample at ``imu_rate_hz``, and one current
    command per drive at ``command_rate_hz`` (the controller's rate)."""
    tpdo_rate = 1000.0 / tpdo_period_ms
    streams = [(f"{name} TPDO", n, tpdo_rate * drives) for bit, name, n in _TPDO_BYTES
               if tpdo_mask & (1 << bit)]
    streams.append(("DMU rate+accel", HALF.size, 2.0 * imu_rate_hz))
    streams.append(("current commands", CURRENT_COMMAND.size, command_rate_hz * drives))
    return BusBudget(tuple(streams), bitrate)
