"""CAN bus timing of classic frames (docs/krang-hardware.md, "Bus"): how long a frame
holds the bus, and the load of a set of frames."""

from __future__ import annotations

__all__ = ["frame_bits_worst", "load_percent"]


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
