"""Plant simulator of Krang: the Kane model integrated by fixed-step RK4, with the drive
train (current → wheel torque), viscous friction, external pushes and, optionally, a random
wheel-torque disturbance (``TorqueDisturbance``).

Full state (10,), SI units::

    X0, Y0   position of O on the ground, m
    psi      heading, rad
    theta_L, theta_R   absolute wheel angles about y0, rad
    q_imu    base-link angle from vertical, rad (φ = κ - q_imu)
    x        forward distance travelled, ∫ẋ dt, m (the estimator's quasi-coordinate)
    xd, psid, phid     the generalized speeds, m/s, rad/s, rad/s

Friction is viscous between each wheel and the body (motor and gearbox losses), so it acts
on the wheel's rate relative to the body, θ̇ + φ̇, and reacts on the body like the motor.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from estimator.model import WipModel
from estimator.params import DriveTrain, RobotParams, TorqueDisturbance

__all__ = ["IX", "Plant", "Push"]

Vec = NDArray[np.float64]


class IX:
    """Indices into the plant's full state."""

    X0, Y0, PSI, TH_L, TH_R, Q_IMU, X, XD, PSID, PHID = range(10)


@dataclass(frozen=True)
class Push:
    """A force on the body: ``force_0`` [N, x0y0z0] at ``point_body`` [m, x1y1z1] during
    [t_start, t_start + duration) s."""

    t_start: float
    duration: float
    force_0: tuple[float, float, float]
    point_body: tuple[float, float, float] = (0.0, 0.9, 0.0)

    def active(self, t: float) -> bool:
        return self.t_start <= t < self.t_start + self.duration


class Plant:
    """Fixed-step RK4 simulation of the robot; currents are held over each step."""

    def __init__(self, params: RobotParams, drivetrain: DriveTrain, dt: float = 1e-3,
                 friction: bool = True, efficiency: float | None = None,
                 pushes: Sequence[Push] = (), disturbance: TorqueDisturbance | None = None,
                 rng: np.random.Generator | None = None) -> None:
        """``disturbance`` adds a random wheel-torque disturbance drawn from ``rng`` (held
        over each step, like the currents); without it the plant is deterministic."""
        if not (dt > 0 and dt <= 1e-3):
            raise ValueError(f"dt must be in (0, 1 ms] for a >= 1 kHz simulation, got {dt}")
        self.params = params
        self.drivetrain = drivetrain
        self.model = WipModel(params)
        self.dt = dt
        self.friction = drivetrain.viscous_friction if friction else 0.0
        eff = drivetrain.efficiency_plant if efficiency is None else efficiency
        self.torque_per_amp = drivetrain.wheel_torque_per_amp(eff)
        self.pushes = list(pushes)
        self.t = 0.0
        self.state = np.zeros(10)
        self.state[IX.Q_IMU] = params.kappa
        self.last_qdd = np.zeros(3)
        self.last_tau = np.zeros(2)
        self.disturbance = disturbance
        if disturbance is not None and rng is None:
            raise ValueError("a plant with a torque disturbance needs an rng")
        self._rng = rng
        self._u = np.zeros(2)  # the disturbance's unit Gauss-Markov processes
        if disturbance is not None and rng is not None:
            self._u = rng.standard_normal(2)  # stationary from the start
            self._a = math.exp(-dt / disturbance.corr_s)

    # --- state access ---
    def set_pitch(self, phi: float, phid: float = 0.0) -> None:
        """Start with the centre of mass at pitch ``phi`` rad (and rate ``phid`` rad/s)."""
        self.state[IX.Q_IMU] = self.params.q_imu_from_phi(phi)
        self.state[IX.PHID] = phid

    @property
    def phi(self) -> float:
        return self.params.phi_from_q_imu(float(self.state[IX.Q_IMU]))

    def reduced_state(self) -> Vec:
        """(x, ψ, φ, ẋ, ψ̇, φ̇), the estimator's state."""
        s = self.state
        return np.array([s[IX.X], s[IX.PSI], self.phi, s[IX.XD], s[IX.PSID], s[IX.PHID]])

    def wheel_angles_rel_body(self) -> tuple[float, float]:
        """Each wheel's angle relative to the body, rad: θ - (body angle about y0) = θ - q_imu
        (up to the encoders' zero)."""
        s = self.state
        return (float(s[IX.TH_L] - s[IX.Q_IMU]), float(s[IX.TH_R] - s[IX.Q_IMU]))

    def energy(self) -> float:
        """Kinetic + potential energy, J."""
        s = self.state
        q = float(s[IX.Q_IMU])
        return self.model.kinetic_energy(q, s[IX.XD:]) + self.model.potential_energy(q)

    # --- dynamics ---
    def wheel_torques(self, currents: Vec, qd: Vec) -> Vec:
        """Net torque on each wheel, N·m: motor current × torque per amp minus viscous
        friction on the wheel's rate relative to the body."""
        rel_l, rel_r = self.model.wheel_rates(qd[0], qd[1], qd[2])
        m_l, m_r = currents[0] * self.torque_per_amp, currents[1] * self.torque_per_amp
        tau = np.array([m_l - self.friction * rel_l, m_r - self.friction * rel_r])
        d = self.disturbance
        if d is not None:
            tau[0] += (d.torque_abs_sigma + d.torque_rel_sigma * abs(m_l)) * self._u[0]
            tau[1] += (d.torque_abs_sigma + d.torque_rel_sigma * abs(m_r)) * self._u[1]
        return tau

    def _q_ext(self, t: float, q_imu: float) -> Vec | None:
        total = None
        for push in self.pushes:
            if push.active(t):
                f = self.model.external_force(q_imu, np.array(push.point_body),
                                              np.array(push.force_0))
                total = f if total is None else total + f
        return total

    def _deriv(self, t: float, s: Vec, currents: Vec) -> tuple[Vec, Vec, Vec]:
        p = self.params
        psi, q = float(s[IX.PSI]), float(s[IX.Q_IMU])
        xd, psid, phid = float(s[IX.XD]), float(s[IX.PSID]), float(s[IX.PHID])
        qd = s[IX.XD:]
        tau = self.wheel_torques(currents, qd)
        qdd = self.model.accelerations(q, qd, tau, self._q_ext(t, q))
        d = np.empty(10)
        d[IX.X0] = xd * math.cos(psi)
        d[IX.Y0] = xd * math.sin(psi)
        d[IX.PSI] = psid
        d[IX.TH_L] = xd / p.R - p.L * psid / (2 * p.R)
        d[IX.TH_R] = xd / p.R + p.L * psid / (2 * p.R)
        d[IX.Q_IMU] = -phid
        d[IX.X] = xd
        d[IX.XD:] = qdd
        return d, qdd, tau

    def hold(self) -> None:
        """Advance one step ``dt`` on the stand: the pose kept, at rest, no acceleration."""
        self.state[IX.XD:] = 0.0
        self.last_qdd = np.zeros(3)
        self.last_tau = np.zeros(2)
        self.t += self.dt

    def step(self, currents: Sequence[float] = (0.0, 0.0)) -> None:
        """Advance one step ``dt`` with motor currents (i_L, i_R) A held constant."""
        i = np.asarray(currents, dtype=float)
        if not np.all(np.isfinite(i)):
            raise ValueError(f"plant currents must be finite, got {currents}")
        h, t, s = self.dt, self.t, self.state
        k1, _, _ = self._deriv(t, s, i)
        k2, _, _ = self._deriv(t + h / 2, s + h / 2 * k1, i)
        k3, _, _ = self._deriv(t + h / 2, s + h / 2 * k2, i)
        k4, _, _ = self._deriv(t + h, s + h * k3, i)
        self.state = s + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        self.t = t + h
        if self.disturbance is not None and self._rng is not None:
            a = self._a
            self._u = a * self._u + math.sqrt(1.0 - a * a) * self._rng.standard_normal(2)
        # accelerations and torques at the new state, for the sensor models
        _, self.last_qdd, self.last_tau = self._deriv(self.t, self.state, i)
