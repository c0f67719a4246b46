"""CAN bus timing of classic frames (docs/krang-hardware.md, "Bus"): how long a frame
holds the bus, the load of a set of frames, the budget of Krang's configured traffic, and
when frames reach the host on a shared bus: each waits until its sender has it ready, then
for the bus, where the lowest identifier among the waiting frames wins arbitration; it is
stamped when its last bit is received, plus the host's interrupt and scheduling jitter
(``arbitrate``, ``host_stamps``: what the simulated buses use)."""

from __future__ import annotations

import heapq
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from krang_hw.amc_codec import CURRENT_COMMAND, FEEDBACK_I16, FEEDBACK_I32, STATUSWORD, Pdo, pdo_id
from krang_hw.dmu_codec import ACCEL_ID, HALF, RATE_ID

__all__ = ["BusBudget", "BusTiming", "arbitrate", "frame_bits_worst", "host_stamps", "krang_budget",
           "load_percent"]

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


def arbitrate(frames: Sequence[tuple[int, int, float]], bitrate: float = 1_000_000.0,
              bus_free_at: float = -np.inf) -> tuple[list[float], float]:
    """``frames``: (CAN id, data bytes, time the sender has it ready, s). Returns the time
    each frame's reception completes (in the order given) and when the bus is free again.
    Frame lengths at worst-case bit stuffing, interframe space included."""
    order = sorted(range(len(frames)), key=lambda i: frames[i][2])
    done = [0.0] * len(frames)
    waiting: list[tuple[int, int]] = []  # (id, index): the lowest id wins
    t = bus_free_at
    k = 0
    while k < len(order) or waiting:
        if not waiting:
            t = max(t, frames[order[k]][2])
        while k < len(order) and frames[order[k]][2] <= t:
            i = order[k]
            heapq.heappush(waiting, (frames[i][0], i))
            k += 1
        _, i = heapq.heappop(waiting)
        t += frame_bits_worst(min(frames[i][1], 8)) / bitrate
        done[i] = t
    return done, t


def host_stamps(done: Sequence[float], jitter_s: float, rng: np.random.Generator) -> list[float]:
    """Reception times as the host stamps them: later by a random delay (half-normal with
    scale ``jitter_s``), never earlier."""
    if jitter_s <= 0:
        return list(done)
    return [t + abs(float(rng.normal(0.0, jitter_s))) for t in done]


@dataclass(frozen=True)
class BusTiming:
    """When frames are ready after their sampling instant (s), per drive node, for the DMU
    and for the host's commands (after the step they were computed in); ``ready_spread_s``
    adds a uniform random part to each; ``host_jitter_s`` the scale of the host's stamp
    delay (half-normal, never early: the offline recorder's stamps; the live simulator's
    frames get the receiving host's own). Default: 0.15/0.3 ms per drive (0.2–0.6 ms once
    queued, as the independent simulator of ``krang-drive-1``), 20 µs host jitter."""

    drive_ready_s: dict[int, float] = field(
        default_factory=lambda: {0x20: 1.5e-4, 0x21: 3.0e-4})
    imu_ready_s: float = 1.0e-4
    command_ready_s: float = 1.0e-4
    ready_spread_s: float = 0.0
    host_jitter_s: float = 2.0e-5
    bitrate: float = 1_000_000.0

    def ready_after_s(self, can_id: int, rng: np.random.Generator) -> float:
        """How long after its sampling instant a device's frame ``can_id`` is ready: the
        DMU's, else the drive's whose PDO block holds it (below the next node's block: the
        lower one's), plus the random part."""
        if can_id in (RATE_ID, ACCEL_ID):
            ready = self.imu_ready_s
        else:
            nodes = sorted(self.drive_ready_s)
            node = next((n for n in nodes[1:][::-1] if can_id >= pdo_id(n, Pdo(0))),
                        nodes[0])
            ready = self.drive_ready_s[node]
        if self.ready_spread_s > 0:
            ready += float(rng.uniform(0.0, self.ready_spread_s))
        return ready
