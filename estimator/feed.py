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
- ``command(t, tau_l, tau_r)``: each torque command (N·m at the wheels), as sent.
- Everything else (velocity and statusword feedback, faults, losses) is counted only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from estimator.ekf import EkfTuning, KrangEkf, StandingInit
from estimator.online import TorqueInput
from estimator.params import DriveTrain, ImuParams, RobotParams
from krang_hw.amc_codec import Pdo
from krang_hw.imu_stream import ImuSample
from krang_hw.protocol import Event, Side, WheelFeedback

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
                 command_timeout_s: float = 0.1, auto_start: bool = False) -> None:
        self.auto_start = auto_start
        self.ekf = KrangEkf(robot, imu, tuning)
        self.init = StandingInit(imu, robot, duration_s=init_s)
        self.torque = TorqueInput(self.ekf, drivetrain.wheel_torque_per_amp(),
                                  command_timeout_s)
        self._position: dict[Side, float | None] = {Side.LEFT: None, Side.RIGHT: None}
        self._zero: dict[Side, float] = {}
        self._current = [0.0, 0.0]
        self.counts = {"imu_updates": 0, "position_updates": 0, "currents": 0,
                       "commands": 0, "late_dropped": 0, "before_init": 0, "other": 0}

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
        est = self.estimate()
        assert est is not None
        return est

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
                if self.initialized:
                    self.torque.measured(ev.t, self._current)
                return False
        self.counts["other"] += 1
        return False

    def _imu(self, ev: ImuSample) -> bool:
        if not self.initialized:
            self.init.add(ev.t, ev.gyro, ev.accel)
            self.counts["before_init"] += 1
            if self.auto_start and self.ready:
                self.start(ev.t)
            return False
        if self.ekf.update(ev.t, gyro=ev.gyro, accel=ev.accel) is None:
            self.counts["late_dropped"] += 1
            return False
        self.counts["imu_updates"] += 1
        return True

    def _position_update(self, ev: WheelFeedback) -> bool:
        assert ev.value is not None
        self._position[ev.side] = ev.value
        if not self.initialized:
            self.counts["before_init"] += 1
            return False
        angle = ev.value - self._zero[ev.side]
        r = (self.ekf.update(ev.t, encoder_left=angle) if ev.side == Side.LEFT
             else self.ekf.update(ev.t, encoder_right=angle))
        if r is None:
            self.counts["late_dropped"] += 1
            return False
        self.counts["position_updates"] += 1
        return True

    def estimate(self) -> Estimate | None:
        """The current estimate, or None before initialization."""
        ekf = self.ekf
        if ekf.t is None:
            return None
        return Estimate(ekf.t, ekf.state, np.sqrt(np.diag(ekf.P)[:6]), self.torque.source)
