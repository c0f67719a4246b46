"""Numeric Kane model of the wheeled inverted pendulum, for run time (no sympy).

Hand-written from the derivation in ``estimator.derivation`` and checked against it in
tests/unit/test_model_vs_derivation.py. Conventions: docs/conventions.md; the derivation
and every difference from the seed's typeset equations: docs/model.md.

Equations of motion, generalized speeds qd = (ẋ, ψ̇, φ̇) [m/s, rad/s, rad/s]::

    A(q_imu) qdd + C(q_imu, qd) qd = B tau + G(q_imu) + Q_ext

with tau = (tau_L, tau_R) [N·m] the motor torques on the wheels (reacting on the body).
Everything depends on the pose only through q_imu [rad]; φ = κ - q_imu.

The arithmetic lives in compiled scalar kernels (``estimator.kane_kernel``): for 3x3
systems scalar code is many times faster than numpy calls (bench/bench_model.py measures
both), and the EKF's compiled cycle calls the same kernels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from estimator.kane_kernel import (
    A11,
    A12,
    A22C,
    A33,
    INV_M,
    model_constants,
    qdd_jacobians_into,
    solve_acc,
    terms,
    wheel_rates,
)
from estimator.params import RobotParams

__all__ = ["ModelJacobians", "RobotParams", "WipModel"]

Vec = NDArray[np.float64]


@dataclass(frozen=True)
class ModelJacobians:
    """Jacobians of the continuous dynamics of the reduced state
    s = (x, ψ, φ, ẋ, ψ̇, φ̇) with ṡ = f(s, tau): F = ∂f/∂s (6x6), G = ∂f/∂tau (6x2)."""

    F: Vec
    G: Vec


class WipModel:
    """The Kane model of seed eq. 27 (corrected, docs/model.md), evaluated numerically by the
    compiled kernels of ``estimator.kane_kernel``."""

    def __init__(self, params: RobotParams) -> None:
        self.params = p = params
        self.consts = model_constants(p)
        self._b = np.array([[1.0 / p.R, 1.0 / p.R],
                            [-p.L / (2.0 * p.R), p.L / (2.0 * p.R)],
                            [1.0, 1.0]])
        self.kappa = p.kappa
        # load (or compile) the kernels now, not in the first real-time step
        self.qdd_jacobians(self.kappa, np.zeros(3), np.zeros(2))
        self.wheel_rates(0.0, 0.0, 0.0)

    def mass_matrix(self, q_imu: float) -> Vec:
        """A(q_imu), (3,3), kg / kg·m / kg·m² per row and column of (ẋ, ψ̇, φ̇)."""
        mc = self.consts
        M1, M2, M3, M4, *_ = terms(mc, math.sin(q_imu), math.cos(q_imu))
        a22 = mc[A22C] + M2 * M2 * mc[INV_M] + M3
        return np.array([[mc[A11], mc[A12], -M1],
                         [mc[A12], a22, M4],
                         [-M1, M4, mc[A33]]])

    def coriolis_matrix(self, q_imu: float, qd: Vec) -> Vec:
        """The seed's C(q_imu, qd) factorization (3,3) (seed eq. 27 as its code A.1 builds
        it: squares on the diagonal, cross terms split half and half). Not unique; C @ qd is."""
        xd, psid, phid = float(qd[0]), float(qd[1]), float(qd[2])
        _, M2, _, _, M5, M7, _, _, _ = terms(self.consts, math.sin(q_imu), math.cos(q_imu))
        return np.array([
            [0.0, M2 * psid, M2 * phid],
            [-0.5 * M2 * psid, -0.5 * M2 * xd + 0.5 * M7 * phid, M5 * phid + 0.5 * M7 * psid],
            [0.0, -0.5 * M7 * psid, 0.0],
        ])

    def velocity_terms(self, q_imu: float, qd: Vec) -> Vec:
        """C(q_imu, qd) @ qd, (3,): N, N·m, N·m (left-hand side)."""
        xd, psid, phid = float(qd[0]), float(qd[1]), float(qd[2])
        _, M2, _, _, M5, M7, _, _, _ = terms(self.consts, math.sin(q_imu), math.cos(q_imu))
        return np.array([M2 * (psid * psid + phid * phid),
                         M5 * phid * phid - M2 * xd * psid + M7 * psid * phid,
                         -0.5 * M7 * psid * psid])

    def gravity_forces(self, q_imu: float) -> Vec:
        """Generalized gravity (3,), right-hand side: (0, 0, g·(MZ_B cos q - MY_B sin q)) N·m."""
        p = self.params
        return np.array([0.0, 0.0, p.g * (p.MZ_B * math.cos(q_imu) - p.MY_B * math.sin(q_imu))])

    def input_matrix(self) -> Vec:
        """B (3,2): generalized forces per N·m of (tau_L, tau_R), right-hand side."""
        return self._b.copy()

    def external_force(self, q_imu: float, point_body: Vec, force_0: Vec) -> Vec:
        """Generalized force (3,) of a force ``force_0`` [N, in x0y0z0] acting at a point of
        the body ``point_body`` [m, in x1y1z1] (seed §5.3, eqs. 35-36)."""
        r = self.body_to_0(q_imu, point_body)
        fx, fy, fz = float(force_0[0]), float(force_0[1]), float(force_0[2])
        return np.array([fx, r[0] * fy - r[1] * fx, r[0] * fz - r[2] * fx])

    @staticmethod
    def external_torque(torque_0: Vec) -> Vec:
        """Generalized force (3,) of a torque on the body [N·m, in x0y0z0] (seed §5.3)."""
        return np.array([0.0, float(torque_0[2]), -float(torque_0[1])])

    @staticmethod
    def body_to_0(q_imu: float, v1: Vec) -> Vec:
        """Components in x0y0z0 of a vector given in x1y1z1 (seed §5.2.3)."""
        s, c = math.sin(q_imu), math.cos(q_imu)
        return np.array([s * v1[1] - c * v1[2], -v1[0], c * v1[1] + s * v1[2]])

    def accelerations(self, q_imu: float, qd: Vec, tau: Vec,
                      q_ext: Vec | None = None) -> Vec:
        """qdd = (ẍ, ψ̈, φ̈) [m/s², rad/s², rad/s²] solving A qdd = B tau + G - C qd (+ Q_ext).

        ``tau`` = (tau_L, tau_R) N·m; ``q_ext`` a generalized external force (3,)."""
        e1 = e2 = e3 = 0.0
        if q_ext is not None:
            e1, e2, e3 = float(q_ext[0]), float(q_ext[1]), float(q_ext[2])
        acc, _, _ = solve_acc(self.consts, math.sin(q_imu), math.cos(q_imu), float(qd[0]),
                              float(qd[1]), float(qd[2]), float(tau[0]), float(tau[1]),
                              e1, e2, e3)
        return np.array(acc)

    def wheel_rates(self, xd: float, psid: float, phid: float) -> tuple[float, float]:
        """(θ̇_L + φ̇, θ̇_R + φ̇), rad/s: each wheel's rate relative to the body (what the
        body-mounted encoders and the motors' friction see), from the speeds."""
        return wheel_rates(self.consts, float(xd), float(psid), float(phid))

    def qdd_jacobians(self, q_imu: float, qd: Vec, tau: Vec,
                      q_ext: Vec | None = None) -> tuple[Vec, Vec, Vec, Vec]:
        """(qdd, ∂qdd/∂q_imu (3,), ∂qdd/∂qd (3,3), ∂qdd/∂tau (3,2)), analytic.

        ∂qdd/∂z = A⁻¹ (∂(B tau + G - h)/∂z - (∂A/∂z) qdd). ``q_ext`` is held constant."""
        e1 = e2 = e3 = 0.0
        if q_ext is not None:
            e1, e2, e3 = float(q_ext[0]), float(q_ext[1]), float(q_ext[2])
        qdd, dq, dqd, dtau = np.empty(3), np.empty(3), np.empty((3, 3)), np.empty((3, 2))
        qdd_jacobians_into(self.consts, math.sin(q_imu), math.cos(q_imu), float(qd[0]),
                           float(qd[1]), float(qd[2]), float(tau[0]), float(tau[1]),
                           e1, e2, e3, qdd, dq, dqd, dtau, np.empty((3, 3)))
        return qdd, dq, dqd, dtau

    # --- reduced state s = (x, ψ, φ, ẋ, ψ̇, φ̇) used by the estimator ---
    def dynamics(self, state: Vec, tau: Vec, q_ext: Vec | None = None) -> Vec:
        """ṡ for s = (x, ψ, φ, ẋ, ψ̇, φ̇) [m, rad, rad, m/s, rad/s, rad/s]."""
        qdd = self.accelerations(self.kappa - state[2], state[3:6], tau, q_ext)
        return np.array([state[3], state[4], state[5], qdd[0], qdd[1], qdd[2]])

    def jacobians(self, state: Vec, tau: Vec, q_ext: Vec | None = None) -> ModelJacobians:
        """Analytic F = ∂ṡ/∂s (6x6) and G = ∂ṡ/∂tau (6x2) of ``dynamics``."""
        _, dq, dqd, dtau = self.qdd_jacobians(self.kappa - state[2], state[3:6], tau, q_ext)
        F = np.zeros((6, 6))
        F[0, 3] = F[1, 4] = F[2, 5] = 1.0
        F[3:6, 2] = -dq  # ∂/∂φ = -∂/∂q_imu
        F[3:6, 3:6] = dqd
        G = np.zeros((6, 2))
        G[3:6, :] = dtau
        return ModelJacobians(F, G)

    # --- energy, for invariants ---
    def kinetic_energy(self, q_imu: float, qd: Vec) -> float:
        """½ qdᵀ A qd, J."""
        qd = np.asarray(qd, dtype=float)
        return 0.5 * float(qd @ self.mass_matrix(q_imu) @ qd)

    def potential_energy(self, q_imu: float) -> float:
        """m_B g z_G, J, with z_G the height of the body's centre of mass above O."""
        p = self.params
        return p.g * (p.MY_B * math.cos(q_imu) + p.MZ_B * math.sin(q_imu))
