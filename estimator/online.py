"""Estimators as state sources for the closed loop (``scenarios.run_closed_loop``): each is
called once per control step with that step's encoder and IMU readings and the currents
applied over the step just ended, and returns (x, ψ, φ, ẋ, ψ̇, φ̇)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from estimator.ekf import EkfTuning, KrangEkf, StandingInit
from estimator.params import DriveTrain, ImuParams, RobotParams
from estimator.sensors import EncoderReading, ImuReading

__all__ = ["EkfStateSource"]

Vec = NDArray[np.float64]


class EkfStateSource:
    """The EKF fed like on the robot: standing initialization, then per step the torque of
    the last command (zero-order hold from when it was sent), the encoders and the IMU."""

    def __init__(self, robot: RobotParams, imu: ImuParams, drivetrain: DriveTrain,
                 tuning: EkfTuning | None = None, init_s: float = 1.0) -> None:
        self.ekf = KrangEkf(robot, imu, tuning)
        self.init = StandingInit(imu, robot, duration_s=init_s)
        self.torque_per_amp = drivetrain.wheel_torque_per_amp()
        self.robot = robot
        self._t_cmd: float | None = None
        self.log_P: list[Vec] = []
        self.log_x: list[Vec] = []
        self.log_nis: list[tuple[float, float, float]] = []  # encoders, gyro, accel
        self.keep_log = False

    def __call__(self, t: float, enc: EncoderReading, imu: ImuReading, currents: Vec) -> Vec:
        ekf = self.ekf
        if ekf.t is None:
            self.init.add(t, imu.gyro, imu.accel)
            if not self.init.ready:
                return np.zeros(6)
            phi, bias = self.init.result()
            ekf.initialize(t, phi, bias, cov=self.init.covariance())
            self._enc0 = enc.angle  # the encoders' zero: this pose
            self._t_cmd = t
            self._log()
            return ekf.state
        if self._t_cmd is not None:
            ekf.set_torque(self._t_cmd, np.asarray(currents) * self.torque_per_amp)
        # one 1 kHz cycle: the encoders and the DMU sample of this step in one update
        r = ekf.update(t, encoders=(enc.angle[0] - self._enc0[0],
                                    enc.angle[1] - self._enc0[1]),
                       gyro=imu.gyro, accel=imu.accel)
        self._t_cmd = t
        self._log()
        if self.keep_log and r is not None:
            self.log_nis.append((r["encoders"].nis, r["gyro"].nis, r["accel"].nis))
        return ekf.state

    def _log(self) -> None:
        if self.keep_log:
            self.log_x.append(self.ekf.x.copy())
            self.log_P.append(self.ekf.P.copy())
