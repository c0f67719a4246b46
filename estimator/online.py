"""Estimators as state sources for the closed loop (``scenarios.run_closed_loop``): each is
called once per control step with that step's encoder and IMU readings and the currents
applied over the step just ended, and returns (x, ψ, φ, ẋ, ψ̇, φ̇)."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from estimator import ekf_cycle as cyc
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
        self.log_cov: list[Vec] = []  # the published (6, 6): KrangEkf.reported_covariance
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
            self.log_cov.append(self.ekf.reported_covariance())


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
        # the state the compiled rules (ekf_cycle.torque_commanded / torque_measured) keep
        self.ts = np.zeros(cyc.TS_SIZE)
        self.ts[cyc.TS_LAST_COMMAND_T] = math.nan
        self.ts[cyc.TS_PER_AMP] = torque_per_amp
        self.ts[cyc.TS_TIMEOUT] = command_timeout_s
        self.ti = np.zeros(cyc.TI_SIZE, dtype=np.int64)

    @property
    def torque_per_amp(self) -> float:
        """N·m per A, the model's drive train."""
        return float(self.ts[cyc.TS_PER_AMP])

    @property
    def command_timeout_s(self) -> float:
        return float(self.ts[cyc.TS_TIMEOUT])

    @property
    def last_command_t(self) -> float | None:
        t = float(self.ts[cyc.TS_LAST_COMMAND_T])
        return None if math.isnan(t) else t

    @property
    def source(self) -> str:
        """What the EKF's torque came from last: none / commanded / measured."""
        return cyc.SOURCES[int(self.ti[cyc.TI_SOURCE])]

    @property
    def counts(self) -> dict[str, int]:
        ti = self.ti
        return {"commanded": int(ti[cyc.TI_COMMANDED]), "measured": int(ti[cyc.TI_MEASURED]),
                "measured_ignored": int(ti[cyc.TI_MEASURED_IGNORED])}

    def _set_arrays(self) -> tuple[object, ...]:
        """The EKF's arrays ``ekf_cycle.set_torque`` takes."""
        e = self.ekf.kernel_arrays()
        return e[:9] + e[12:15]

    def commanded(self, t: float, tau: tuple[float, float] | Vec) -> None:
        """A torque command (N·m per wheel) sent at ``t`` s."""
        cyc.torque_commanded(*self._set_arrays(), self.ts, self.ti, float(t), float(tau[0]),
                             float(tau[1]))

    def measured(self, t: float, currents: tuple[float, float] | Vec) -> bool:
        """The drives' measured currents (A) at ``t`` s; True when the EKF now uses them."""
        return bool(cyc.torque_measured(*self._set_arrays(), self.ts, self.ti, float(t),
                                        float(currents[0]), float(currents[1])))
