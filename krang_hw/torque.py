"""The torque path: the only way to move a motor. Pure: commands and timestamps in, frames
out; the bus layer only sends what it is given.

Every command is turned into a frozen, already-limited ``TorqueCommand``:

1. NaN or inf in either wheel → rejected, counted, and both motors zeroed at once (a
   controller that produces NaN is broken; holding its last output would be worse);
2. wheel torque clamped to ±max_wheel_torque_nm;
3. current = torque / (torque constant × gear), clamped to ±min(max_current_a, the drive's
   k_p/10);
4. DC2 counts with the right drive's mirror sign (``DriveScaling``), saturated at i16.

The watchdog zeroes both drives when no fresh command arrived within ``watchdog_s`` and
keeps re-sending zero every ``zero_repeat_s`` while tripped; a fresh command re-arms it.
A fault trip (drive fault, IMU loss, shutdown) zeroes at once and latches until ``clear``.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

from krang_hw.amc_codec import build_current_command
from krang_hw.frames import Frame
from krang_hw.scaling import DriveScaling

__all__ = ["TorqueCommand", "TorqueLimits", "TorquePath", "TripReason"]


@dataclass(frozen=True)
class TorqueLimits:
    max_wheel_torque_nm: float = 60.0
    max_current_a: float = 49.0  # the original controller's clamp
    watchdog_s: float = 0.05  # 50 ms: 50 control periods at 1 kHz
    zero_repeat_s: float = 0.01  # re-send zero while tripped, in case a frame is lost

    def __post_init__(self) -> None:
        for name in ("max_wheel_torque_nm", "max_current_a", "watchdog_s", "zero_repeat_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"TorqueLimits.{name} must be a positive number, got {v!r}")


class TripReason(enum.Enum):
    WATCHDOG = "no fresh torque command within the watchdog deadline"
    NONFINITE = "a torque command was NaN or infinite"
    DRIVE_FAULT = "a drive reported a fault"
    DRIVE_LOST = "a drive stopped sending feedback"
    IMU_LOST = "the IMU stream was lost"
    SHUTDOWN = "shutdown"


@dataclass(frozen=True, slots=True)
class TorqueCommand:
    """What was sent: wheel torques N·m (after limits), motor currents A (robot signs),
    DC2 counts (bus signs), and whether a limit changed the request."""

    t: float
    torque: tuple[float, float]
    current: tuple[float, float]
    counts: tuple[int, int]
    limited: bool

    @property
    def is_zero(self) -> bool:
        return self.counts == (0, 0)


@dataclass
class TorquePath:
    left_node: int
    right_node: int
    left: DriveScaling
    right: DriveScaling
    limits: TorqueLimits = field(default_factory=TorqueLimits)

    def __post_init__(self) -> None:
        self.tripped: TripReason | None = None
        self.latched = False
        # the trip that latched the path: a later one (the watchdog's, a NaN's) replaces
        # ``tripped`` but not why commands are refused until ``clear``
        self.latched_by: TripReason | None = None
        self.last: TorqueCommand | None = None
        self._last_fresh: float | None = None
        self._last_zero_sent = -math.inf
        self.counts = {"accepted": 0, "limited": 0, "rejected_nonfinite": 0,
                       "blocked_while_latched": 0, "watchdog_trips": 0, "fault_trips": 0,
                       "zero_frames": 0}
        # how late (s) the polls caught the watchdog deadline: the trip itself is exact, so
        # what lies past the deadline is the caller's scheduling, the number to watch on a
        # loaded host
        self.watchdog_late_s: float | None = None
        self.watchdog_late_max_s = 0.0
        # and the gap between that poll and the one before it: a lateness within it means
        # the trip came at the first poll past the deadline, however late the host let it be
        self.watchdog_poll_gap_s: float | None = None
        self._last_poll = -math.inf
        self._i_max = (min(self.limits.max_current_a, self.left.peak_current),
                       min(self.limits.max_current_a, self.right.peak_current))

    # --- building commands (pure values) ---
    def make(self, t: float, tau_l: float, tau_r: float) -> TorqueCommand:
        """The limited command for the requested wheel torques (N·m). Both must be finite."""
        lim = self.limits.max_wheel_torque_nm
        out_tau, out_i, out_counts, limited = [], [], [], False
        for tau, sc, i_max in ((tau_l, self.left, self._i_max[0]),
                               (tau_r, self.right, self._i_max[1])):
            if not math.isfinite(tau):
                raise ValueError(f"torque {tau!r} is not finite")
            tau_c = max(-lim, min(lim, tau))
            amps = tau_c / sc.wheel_torque_per_amp
            amps_c = max(-i_max, min(i_max, amps))
            counts, sat = sc.encode_current(amps_c)
            limited |= tau_c != tau or amps_c != amps or sat
            amps_sent = sc.sign * sc.current_command.decode(counts)
            out_tau.append(amps_sent * sc.wheel_torque_per_amp)
            out_i.append(amps_sent)
            out_counts.append(counts)
        return TorqueCommand(t, (out_tau[0], out_tau[1]), (out_i[0], out_i[1]),
                             (out_counts[0], out_counts[1]), limited)

    def frames_for(self, cmd: TorqueCommand) -> list[Frame]:
        return [build_current_command(self.left_node, cmd.counts[0]),
                build_current_command(self.right_node, cmd.counts[1])]

    def zero(self, t: float) -> TorqueCommand:
        return TorqueCommand(t, (0.0, 0.0), (0.0, 0.0), (0, 0), False)

    # --- the path ---
    def command(self, tau_l: float, tau_r: float, now: float) -> list[Frame]:
        """A fresh command from the controller at ``now`` (s, monotonic)."""
        if not (math.isfinite(tau_l) and math.isfinite(tau_r)):
            self.counts["rejected_nonfinite"] += 1
            return self._trip(TripReason.NONFINITE, now, latch=False)
        if self.latched:
            self.counts["blocked_while_latched"] += 1
            return self._repeat_zero(now)
        cmd = self.make(now, tau_l, tau_r)
        self.counts["accepted"] += 1
        self.counts["limited"] += cmd.limited
        self._last_fresh = now
        self.tripped = None
        self.last = cmd
        return self.frames_for(cmd)

    def poll(self, now: float) -> list[Frame]:
        """The watchdog; call it often (every few ms). Returns zero frames when it trips
        and, while tripped, every ``zero_repeat_s``."""
        prev, self._last_poll = self._last_poll, now
        if self.tripped is not None:
            return self._repeat_zero(now)
        if self._last_fresh is not None and now - self._last_fresh > self.limits.watchdog_s:
            self.counts["watchdog_trips"] += 1
            self.watchdog_late_s = now - self._last_fresh - self.limits.watchdog_s
            self.watchdog_late_max_s = max(self.watchdog_late_max_s, self.watchdog_late_s)
            self.watchdog_poll_gap_s = now - prev
            return self._trip(TripReason.WATCHDOG, now, latch=False)
        return []

    def trip(self, reason: TripReason, now: float) -> list[Frame]:
        """Zero both motors at once and refuse commands until ``clear``."""
        self.counts["fault_trips"] += 1
        return self._trip(reason, now, latch=True)

    def clear(self) -> None:
        """Allow commands again after a latched trip (the fault was dealt with)."""
        self.latched = False
        self.latched_by = None
        self.tripped = None
        self._last_fresh = None

    def _trip(self, reason: TripReason, now: float, latch: bool) -> list[Frame]:
        self.tripped = reason
        if latch and not self.latched:
            self.latched, self.latched_by = True, reason
        return self._send_zero(now)

    def _repeat_zero(self, now: float) -> list[Frame]:
        if now - self._last_zero_sent >= self.limits.zero_repeat_s:
            return self._send_zero(now)
        return []

    def _send_zero(self, now: float) -> list[Frame]:
        self._last_zero_sent = now
        self.last = self.zero(now)
        self.counts["zero_frames"] += 2
        return self.frames_for(self.last)

    def next_deadline(self) -> float | None:
        if self.tripped is not None:
            return self._last_zero_sent + self.limits.zero_repeat_s
        if self._last_fresh is not None:
            return self._last_fresh + self.limits.watchdog_s
        return None
