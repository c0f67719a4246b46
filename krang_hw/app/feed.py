"""The EKF driven by the CAN protocol's events: what the on-robot daemon runs on the running
driver's events and what replay runs on the events decoded from a log's frames.

Sans-I/O like the protocol: it takes the events of ``krang_hw.protocol.KrangProtocol``
(each with the kernel timestamp of its frame) and the torque commands as they are sent, and
reads no clock, so the same frames give bit-identical estimates online and offline.

- ``ImuSample``: while the robot stands on its stand, the last ``init_s`` seconds of
  samples are the standing data (``StandingInit``: it must stand still); ``start()``, when
  the robot leaves the stand, initializes the filter from them. From then on each sample is
  one gyro + accelerometer update at its own timestamp. The filter does not run while the
  robot is held: the Kane model assumes it is free, and a held robot that does not fall
  would be explained away as an accelerometer bias. ``auto_start`` starts as soon as the
  standing data are complete (a simulation that releases the robot then).
- ``WheelFeedback`` POSITION (rad, wheel relative to the body, robot signs): one wheel's
  encoder update at its frame's timestamp, relative to the positions at initialization.
- ``WheelFeedback`` CURRENT (A): the torque the EKF integrates when no command has been
  sent for ``command_timeout_s`` (``TorqueInput``).
- ``command(t, tau_l, tau_r)``: each torque command (N·m at the wheels), as sent; or
  ``CurrentCommandSeen`` (A, from a log's own command frames), converted the same way.
- Everything else (velocity and statusword feedback, faults, losses) is counted only.

Start: ``start="stand"`` is the above (the robot on its stand, ``start()`` when it leaves);
``"flying"`` initializes in motion from the first ``FlyingInit`` window (a log or a
restarted daemon joining a robot that balances or drives: no standstill needed);
``"auto"`` uses standing data when the first ``init_s`` are still and the wheels do not
turn, and starts flying as soon as motion is seen. ``start_kind`` says which was used.

Frame timing: each measurement is dated its frame's timestamp minus the tuning's latency
for that device (``encoder_latency_s`` per drive, ``imu_latency_s``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from estimator.ekf import EkfTuning, FlyingInit, KrangEkf, StandingInit, UpdateResults
from estimator.online import TorqueInput
from estimator.params import DriveTrain, ImuParams, RobotParams
from krang_hw.amc_codec import Pdo
from krang_hw.imu_stream import ImuSample
from krang_hw.protocol import CurrentCommandSeen, Event, Side, WheelFeedback

START_MODES = ("stand", "auto", "flying")
MOVING_WHEEL_RATE = 0.05  # rad/s relative to the body: above it the wheels turn
# a drive's position stamped closer than this after its previous one was not stamped when it
# arrived: a drive sending every millisecond cannot (queueing on the bus moves a frame by at
# most a few hundred µs); a host that stalled stamps the frames it then reads together. Such
# a position's time is unknown, so it is not used (counted as ``bunched``): dated with the
# burst's stamp it would pull the filter back, and the next, newer positions would then look
# like a spinning wheel. (The DMU's signals change too slowly for a late stamp to matter.)
MIN_SAMPLE_SPACING_S = 2e-4

__all__ = ["Estimate", "EstimatorFeed"]

Vec = NDArray[np.float64]


@dataclass(frozen=True)
class Estimate:
    """The estimate after an update: time s, state (x, ψ, φ, ẋ, ψ̇, φ̇) in m, rad, rad, m/s,
    rad/s, rad/s, their standard deviations, and where the EKF's torque came from."""

    t: float
    state: Vec
    sigma: Vec
    torque_source: str


class EstimatorFeed:
    """Events in, estimates out. ``on_event`` returns True when the filter was updated."""

    def __init__(self, robot: RobotParams, imu: ImuParams, drivetrain: DriveTrain,
                 tuning: EkfTuning | None = None, init_s: float = 1.0,
                 command_timeout_s: float = 0.1, auto_start: bool = False,
                 start: str = "stand", flying_window_s: float = 0.02) -> None:
        if start not in START_MODES:
            raise ValueError(f"start must be one of {START_MODES}, got {start!r}")
        self.auto_start = auto_start
        self.start_mode = start
        self.start_kind: str | None = None  # "standing" or "flying" once started
        self.imu_params = imu
        self.ekf = KrangEkf(robot, imu, tuning)
        lat = self.ekf.tuning.encoder_latency_s
        self._lat_enc = {Side.LEFT: float(lat[0]), Side.RIGHT: float(lat[1])}
        self._lat_imu = self.ekf.tuning.imu_latency_s
        self.init = StandingInit(imu, robot, duration_s=init_s)
        self.flying = FlyingInit(window_s=flying_window_s)
        self._commanded = [0.0, 0.0]  # A per wheel, from CurrentCommandSeen
        self.last_update: UpdateResults | None = None  # of the newest on_event that updated
        self.torque = TorqueInput(self.ekf, drivetrain.wheel_torque_per_amp(),
                                  command_timeout_s)
        self._position: dict[Side, float | None] = {Side.LEFT: None, Side.RIGHT: None}
        self._zero: dict[Side, float] = {}
        self._current = [0.0, 0.0]
        self.counts = {"imu_updates": 0, "position_updates": 0, "currents": 0,
                       "commands": 0, "late_dropped": 0, "before_init": 0, "other": 0,
                       "bunched": 0}
        self._last_stamp = {Side.LEFT: -math.inf, Side.RIGHT: -math.inf}

    @property
    def initialized(self) -> bool:
        return self.ekf.t is not None

    @property
    def ready(self) -> bool:
        """Standing data complete (``init_s`` of still IMU samples, both wheels' positions):
        ``start()`` may be called."""
        return (self._position[Side.LEFT] is not None and self._position[Side.RIGHT] is not None
                and self.init.ready)

    def start(self, t: float | None = None) -> Estimate:
        """The robot leaves its stand at ``t`` s (default: the last standing sample's time,
        on the frames' clock): initialize the filter from the standing data."""
        if self.initialized:
            raise RuntimeError("EstimatorFeed.start: already started")
        if not self.ready:
            raise RuntimeError(
                f"EstimatorFeed.start: standing data incomplete (need {self.init.duration_s} s "
                f"of still IMU samples and both wheels' positions; have "
                f"{self.init.span_s():.2f} s, restarts for motion: {self.init.restarts})")
        left, right = self._position[Side.LEFT], self._position[Side.RIGHT]
        assert left is not None and right is not None
        self.ekf.initialize_standing(self.init.last_t() if t is None else t, self.init)
        self._zero = {Side.LEFT: left, Side.RIGHT: right}
        self.start_kind = "standing"
        est = self.estimate()
        assert est is not None
        return est

    def start_flying(self) -> Estimate:
        """Initialize in motion now, from the newest window of the sensors
        (``KrangEkf.initialize_flying``); the encoders' zero is the wheels' angles
        extrapolated to that instant."""
        if self.initialized:
            raise RuntimeError("EstimatorFeed.start_flying: already started")
        if not self.flying.ready:
            raise RuntimeError("EstimatorFeed.start_flying: need two IMU samples and two "
                               "angles of each wheel first")
        t = self.flying.last_t()
        self.ekf.initialize_flying(t, self.flying, self.imu_params)
        zero = self.flying.angles_at(t)
        self._zero = {Side.LEFT: float(zero[0]), Side.RIGHT: float(zero[1])}
        self.start_kind = "flying"
        est = self.estimate()
        assert est is not None
        return est

    def _maybe_start(self, t: float) -> None:
        """Before initialization, after each sample: start as the start mode says."""
        mode = self.start_mode
        if mode == "flying":
            if self.flying.ready:
                self.start_flying()
            return
        if mode == "auto" and self.flying.ready:
            moving = (self.init.restarts > 0
                      or float(np.max(np.abs(self.flying.wheel_rates()))) > MOVING_WHEEL_RATE)
            if moving:
                self.start_flying()
                return
        if (self.auto_start or mode == "auto") and self.ready:
            self.start(t)

    def command(self, t: float, tau_l: float, tau_r: float) -> None:
        """A torque command (N·m per wheel) sent at ``t`` s."""
        self.counts["commands"] += 1
        self.torque.commanded(t, (tau_l, tau_r))

    def on_event(self, ev: Event) -> bool:
        if isinstance(ev, ImuSample):
            return self._imu(ev)
        if isinstance(ev, WheelFeedback) and ev.value is not None:
            if ev.pdo == Pdo.POSITION:
                return self._position_update(ev)
            if ev.pdo == Pdo.CURRENT:
                self.counts["currents"] += 1
                self._current[0 if ev.side == Side.LEFT else 1] = ev.value
                self.torque.measured(ev.t - self._lat_enc[ev.side], self._current)
                return False
        if isinstance(ev, CurrentCommandSeen):
            self._commanded[0 if ev.side == Side.LEFT else 1] = ev.current
            k = self.torque.torque_per_amp
            self.command(ev.t, self._commanded[0] * k, self._commanded[1] * k)
            return False
        self.counts["other"] += 1
        return False

    def _bunched(self, key: Side, t: float) -> bool:
        """The position's stamp is too close to its predecessor's (MIN_SAMPLE_SPACING_S)."""
        last = self._last_stamp[key]
        self._last_stamp[key] = t
        if t - last < MIN_SAMPLE_SPACING_S:
            self.counts["bunched"] += 1
            return True
        return False

    def _imu(self, ev: ImuSample) -> bool:
        t = ev.t - self._lat_imu
        if not self.initialized:
            self.init.add(t, ev.gyro, ev.accel)
            self.flying.add_imu(t, ev.gyro, ev.accel)
            self.counts["before_init"] += 1
            self._maybe_start(t)
            return False
        return self._applied(self.ekf.update(t, gyro=ev.gyro, accel=ev.accel), "imu_updates")

    def _position_update(self, ev: WheelFeedback) -> bool:
        assert ev.value is not None
        if self._bunched(ev.side, ev.t):
            return False
        t = ev.t - self._lat_enc[ev.side]
        self._position[ev.side] = ev.value
        if not self.initialized:
            self.flying.add_wheel(0 if ev.side == Side.LEFT else 1, t, ev.value)
            self.counts["before_init"] += 1
            if self.start_mode != "stand":
                self._maybe_start(t)
            return False
        angle = ev.value - self._zero[ev.side]
        r = (self.ekf.update(t, encoder_left=angle) if ev.side == Side.LEFT
             else self.ekf.update(t, encoder_right=angle))
        return self._applied(r, "position_updates")

    def _applied(self, r: UpdateResults | None, counter: str) -> bool:
        """Count an update (None: too late, dropped by the EKF) and keep its results."""
        if r is None:
            self.counts["late_dropped"] += 1
            return False
        self.last_update = r
        self.counts[counter] += 1
        return True

    def estimate(self) -> Estimate | None:
        """The current estimate, or None before initialization."""
        ekf = self.ekf
        if ekf.t is None:
            return None
        return Estimate(ekf.t, ekf.state, np.sqrt(np.diag(ekf.P)[:6]), self.torque.source)
