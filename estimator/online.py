"""Estimators as state sources for the closed loop (``scenarios.run_closed_loop``): each is
called once per control step with that step's encoder and IMU readings and the currents
applied over the step just ended, and returns (x, ψ, φ, ẋ, ψ̇, φ̇)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from estimator.ekf import EkfTuning, KrangEkf, StandingInit
from estimator.params import DriveTrain, ImuParams, RobotParams
from estimator.readings import EncoderReading, ImuReading

__all__ = ["EkfStateSource", "TorqueInput"]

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
            ekf.initialize_standing(t, self.init)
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


class TorqueInput:
    """Chooses the wheel torques the EKF integrates: the commanded ones while commands flow,
    the drives' measured currents when they do not (the motors driven by another process,
    a log replayed without its commands, the moments after a watchdog trip).

    ``commanded(t, tau)`` for every command sent [N·m at the wheels, the driver's
    convention]; ``measured(t, currents)`` for every current feedback [A, same convention].
    Measured currents are used once no command has come for ``command_timeout_s``."""

    def __init__(self, ekf: KrangEkf, torque_per_amp: float,
                 command_timeout_s: float = 0.1) -> None:
        self.ekf = ekf
        self.torque_per_amp = torque_per_amp  # N·m per A, the model's drive train
        self.command_timeout_s = command_timeout_s
        self.last_command_t: float | None = None
        self.source = "none"  # what the EKF's torque came from last: commanded / measured
        self.counts = {"commanded": 0, "measured": 0, "measured_ignored": 0}

    def commanded(self, t: float, tau: tuple[float, float] | Vec) -> None:
        """A torque command (N·m per wheel) sent at ``t`` s."""
        self.ekf.set_torque(t, tau)
        self.last_command_t = t
        self.source = "commanded"
        self.counts["commanded"] += 1

    def measured(self, t: float, currents: tuple[float, float] | Vec) -> bool:
        """The drives' measured currents (A) at ``t`` s; True when the EKF now uses them."""
        fresh = (self.last_command_t is not None
                 and t - self.last_command_t <= self.command_timeout_s)
        if fresh:
            self.counts["measured_ignored"] += 1
            return False
        k = self.torque_per_amp
        self.ekf.set_torque(t, (float(currents[0]) * k, float(currents[1]) * k))
        self.source = "measured"
        self.counts["measured"] += 1
        return True
