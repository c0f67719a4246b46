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
from krang_hw.sim.plant_kernel import rk4_step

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
        self.pushes = pushes
        self._dist = np.zeros(9)  # the disturbance for the kernel (plant_kernel.py)
        self.t = 0.0
        self.state = np.zeros(10)
        self.state[IX.Q_IMU] = params.kappa
        self.last_qdd = np.zeros(3)
        self.last_tau = np.zeros(2)
        self.disturbance = disturbance
        if disturbance is not None and rng is None:
            raise ValueError("a plant with a torque disturbance needs an rng")
        self._rng = rng
        # the disturbance's unit Gauss-Markov processes: u_L, u_R and, with a common part,
        # u_c (without one, two draws a step: the runs recorded before it had the same)
        self._u = np.zeros(3)
        if disturbance is not None and rng is not None:
            self._u = rng.standard_normal(3 if disturbance.torque_common_sigma else 2)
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

    # --- dynamics (the arithmetic: plant_kernel.py) ---
    @property
    def pushes(self) -> list[Push]:
        return self._pushes

    @pushes.setter
    def pushes(self, pushes: Sequence[Push]) -> None:
        self._pushes = list(pushes)
        self._push_rows = np.array([(p.t_start, p.duration, *p.point_body, *p.force_0)
                                    for p in self._pushes], dtype=float).reshape(-1, 8)

    def hold(self) -> None:
        """Advance one step ``dt`` on the stand: the pose kept, at rest, no acceleration."""
        self.state[IX.XD:] = 0.0
        self.last_qdd = np.zeros(3)
        self.last_tau = np.zeros(2)
        self.t += self.dt

    def step(self, currents: Sequence[float] = (0.0, 0.0),
             changes: Sequence[tuple[float, int, float]] = ()) -> None:
        """Advance one step ``dt`` with motor currents (i_L, i_R) A held constant; with
        ``changes`` (offset s into the step, wheel 0 left / 1 right, its new current A),
        each wheel's current changes where its drive received a command within the step,
        the step integrated in pieces between them (offsets outside (0, dt) count as 0)."""
        i = [float(c) for c in currents]
        if not all(math.isfinite(c) for c in i) or len(i) != 2:
            raise ValueError(f"plant currents must be two finite numbers, got {currents}")
        for off, wheel, c in changes:  # all checked before anything (the rng) moves
            if off >= self.dt or wheel not in (0, 1) or not math.isfinite(c):
                raise ValueError(f"plant current change must be (offset < {self.dt} s, "
                                 f"0|1, finite), got {(off, wheel, c)}")
        d = self.disturbance
        if d is not None and self._rng is not None:
            # held over the step, then drawn anew (the sensors see the new one at its end)
            u, a = self._u, self._a
            self._u = a * u + math.sqrt(1.0 - a * a) * self._rng.standard_normal(u.size)
            c = d.torque_common_sigma
            self._dist[:] = (d.torque_abs_sigma, d.torque_rel_sigma, u[0], u[1],
                             self._u[0], self._u[1], c, u[2] if c else 0.0,
                             self._u[2] if c else 0.0)
        out, qdd, tau = np.empty(10), np.empty(3), np.empty(2)
        done = 0.0
        for off, wheel, c in sorted(changes, key=lambda ch: ch[0]):
            if off > done:  # the piece before it, the disturbance kept for the rest
                kept = self._dist.copy()
                rk4_step(self.model.consts, self.params.R, self.params.L,
                         self.torque_per_amp, self.friction, self._dist, d is not None,
                         self._push_rows, self.t + done, off - done, self.state, i[0], i[1],
                         out, qdd, tau)
                self._dist[:] = kept
                self.state = out.copy()
                done = off
            i[wheel] = c
        rk4_step(self.model.consts, self.params.R, self.params.L, self.torque_per_amp,
                 self.friction, self._dist, d is not None, self._push_rows, self.t + done,
                 self.dt - done, self.state, i[0], i[1], out, qdd, tau)
        self.state = out
        self.t = self.t + self.dt
        # accelerations and torques at the new state, for the sensor models
        self.last_qdd, self.last_tau = qdd, tau
