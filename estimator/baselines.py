"""Baseline pitch estimators, on the same data and conventions as the EKF.

* ``OriginalKrangKf``: the original Krang stack's 2-state Kalman filter on
  [q_imu, q̇_imu] (krang-hardware.md): F = [[1, dt], [0, 1]], both states measured (pitch
  from the accelerometer's atan2, rate from the gyro), measurement noise 1e-3 on the
  diagonal, process noise [[dt⁴k1/4, dt³k1/2], [dt³k1/2, dt²k1b]], k1 = 2, k1b = 5 (its code
  names the two the other way round);
* ``ComplementaryFilter``: gyro integrated, pulled to the accelerometer pitch with a time
  constant;
* ``AhrsFilter``: the ``ahrs`` package's Madgwick or Mahony, the pitch read off the
  estimated gravity direction through the mounting.

Every filter gets the gyro bias from the standing initialization (the original hard-coded
its unit's biases) and returns (q_imu, q̇_imu); ``BaselineStateSource`` turns that and the
encoders into the controller's state (x, ψ, φ, ẋ, ψ̇, φ̇).
"""

from __future__ import annotations

import math
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from estimator.ekf import StandingInit
from estimator.imu_kinematics import sensor_matrix
from estimator.params import ImuParams, RobotParams
from estimator.readings import EncoderReading, ImuReading

__all__ = ["AhrsFilter", "BaselineStateSource", "ComplementaryFilter", "OriginalKrangKf",
           "PitchFilter", "accel_pitch", "gyro_pitch_rate"]

Vec = NDArray[np.float64]
RT2 = math.sqrt(2.0)


def accel_pitch(accel: tuple[float, float, float] | Vec) -> float:
    """The original formula: q_imu = atan2(ax cos(-π/4) - ay sin(-π/4), az), rad."""
    ax, ay, az = accel
    return math.atan2((ax + ay) / RT2, az)


def gyro_pitch_rate(gyro: tuple[float, float, float] | Vec) -> float:
    """The original formula: q̇_imu = ωy sin(-π/4) + ωx cos(-π/4), rad/s."""
    wx, wy, _ = gyro
    return (wx - wy) / RT2


class PitchFilter(Protocol):
    name: str

    def start(self, q0: float, accel: Vec) -> None: ...

    def step(self, dt: float, gyro: Vec, accel: Vec) -> tuple[float, float]: ...


class OriginalKrangKf:
    name = "original 2-state KF"

    def __init__(self, k1: float = 2.0, k1b: float = 5.0, r: float = 1e-3) -> None:
        self.k1, self.k1b, self.R = k1, k1b, np.eye(2) * r
        self.x = np.zeros(2)
        self.P = np.eye(2)

    def start(self, q0: float, accel: Vec) -> None:
        self.x = np.array([q0, 0.0])
        self.P = np.eye(2) * 1e-3

    def step(self, dt: float, gyro: Vec, accel: Vec) -> tuple[float, float]:
        F = np.array([[1.0, dt], [0.0, 1.0]])
        Q = np.array([[dt**4 * self.k1 / 4, dt**3 * self.k1 / 2],
                      [dt**3 * self.k1 / 2, dt**2 * self.k1b]])
        x = F @ self.x
        P = F @ self.P @ F.T + Q
        z = np.array([accel_pitch(accel), gyro_pitch_rate(gyro)])
        S = P + self.R
        K = np.linalg.solve(S, P).T
        self.x = x + K @ (z - x)
        P = (np.eye(2) - K) @ P
        self.P = 0.5 * (P + P.T)
        return float(self.x[0]), float(self.x[1])


class ComplementaryFilter:
    name = "complementary"

    def __init__(self, time_constant_s: float = 0.5) -> None:
        self.tc = time_constant_s
        self.q = 0.0

    def start(self, q0: float, accel: Vec) -> None:
        self.q = q0

    def step(self, dt: float, gyro: Vec, accel: Vec) -> tuple[float, float]:
        rate = gyro_pitch_rate(gyro)
        a = self.tc / (self.tc + dt)
        self.q = a * (self.q + rate * dt) + (1 - a) * accel_pitch(accel)
        return self.q, rate


class AhrsFilter:
    """Madgwick or Mahony from ``ahrs``; pitch from the gravity direction it estimates."""

    def __init__(self, kind: str, imu: ImuParams, rate_hz: float = 1000.0) -> None:
        from ahrs.filters import Madgwick, Mahony

        if kind == "madgwick":
            self.f = Madgwick(frequency=rate_hz, gain=0.033)
        elif kind == "mahony":
            self.f = Mahony(frequency=rate_hz, k_P=1.0, k_I=0.3)
        else:
            raise ValueError(f"unknown ahrs filter '{kind}' (madgwick or mahony)")
        self.name = kind
        self.S = sensor_matrix(np.array(imu.x_axis), np.array(imu.y_axis), np.array(imu.z_axis))
        self.q = np.array([1.0, 0.0, 0.0, 0.0])

    def start(self, q0: float, accel: Vec) -> None:
        from ahrs.common.orientation import acc2q

        self.q = acc2q(np.asarray(accel, dtype=float))

    def pitch(self) -> float:
        w, x, y, z = self.q
        # third row of the rotation sensor → Earth: the Earth's up axis in sensor axes
        up_s = np.array([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)])
        up_1 = self.S.T @ up_s
        return math.atan2(up_1[2], up_1[1])

    def step(self, dt: float, gyro: Vec, accel: Vec) -> tuple[float, float]:
        self.q = self.f.updateIMU(self.q, gyr=np.asarray(gyro, dtype=float),
                                  acc=np.asarray(accel, dtype=float), dt=dt)
        return self.pitch(), gyro_pitch_rate(gyro)


class BaselineStateSource:
    """A pitch filter plus the encoders as the controller's full state: φ = κ - q_imu,
    x and ψ from the wheel angles relative to the body minus the pitch change, ẋ and ψ̇
    from the drives' wheel rates minus φ̇."""

    def __init__(self, pitch_filter: PitchFilter, robot: RobotParams, imu: ImuParams,
                 init_s: float = 1.0) -> None:
        self.f = pitch_filter
        self.robot = robot
        self.init = StandingInit(imu, robot, duration_s=init_s)
        self.bias = np.zeros(3)
        self._t: float | None = None
        self._phi0 = 0.0
        self._enc0 = (0.0, 0.0)

    @property
    def name(self) -> str:
        return self.f.name

    def __call__(self, t: float, enc: EncoderReading, imu: ImuReading, currents: Vec) -> Vec:
        p = self.robot
        if self._t is None:
            self.init.add(t, imu.gyro, imu.accel)
            if not self.init.ready:
                return np.zeros(6)
            phi0, self.bias = self.init.result()
            self.f.start(p.q_imu_from_phi(phi0), self.init.mean_accel())
            self._phi0 = phi0
            self._enc0 = enc.angle
            self._t = t
            return np.array([0.0, 0.0, phi0, 0.0, 0.0, 0.0])
        dt = t - self._t
        self._t = t
        q, qd = self.f.step(dt, np.asarray(imu.gyro) - self.bias, np.asarray(imu.accel))
        phi, phid = p.phi_from_q_imu(q), -qd
        al, ar = enc.angle[0] - self._enc0[0], enc.angle[1] - self._enc0[1]
        rl, rr = enc.rate
        x = p.R * ((al + ar) / 2 - (phi - self._phi0))
        psi = p.R * (ar - al) / p.L
        xd = p.R * ((rl + rr) / 2 - phid)
        psid = p.R * (rr - rl) / p.L
        return np.array([x, psi, phi, xd, psid, phid])
