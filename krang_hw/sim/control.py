"""Reference balancing controller: LQR on the model linearized at the upright equilibrium,
with forward-velocity and yaw-rate set points and an acceleration feed-forward.

State s = (x, ψ, φ, ẋ, ψ̇, φ̇); output wheel torques (τ_L, τ_R) N·m, converted to motor
currents with the model's torque per amp and clamped to the current limit. This is the
simulation's controller (tests, the virtual Krang, the demo), not a tuned robot controller.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from estimator.model import WipModel
from estimator.params import DriveTrain

__all__ = ["Linearization", "LqrController", "Reference", "linearize_upright"]

Vec = NDArray[np.float64]

# LQR weights: tight on pitch, moderate on tracking; torque cost sized so that a 5° tilt
# stays well inside the ±49 A clamp (about 62 N·m per wheel).
Q_DIAG = (20.0, 200.0, 400.0, 40.0, 40.0, 10.0)
R_DIAG = (0.02, 0.02)


@dataclass(frozen=True)
class Linearization:
    """ṡ ≈ F (s - s0) + G (τ - τ0) around the upright equilibrium s0 = 0, τ0 = 0."""

    F: Vec
    G: Vec


def linearize_upright(model: WipModel) -> Linearization:
    jac = model.jacobians(np.zeros(6), np.zeros(2))
    return Linearization(jac.F, jac.G)


@dataclass(frozen=True)
class Reference:
    """Set points: forward speed m/s, yaw rate rad/s, forward acceleration m/s² and its
    first two derivatives m/s³, m/s⁴ (for the feed-forward), and the integrated position
    and heading they imply."""

    v: float = 0.0
    yaw_rate: float = 0.0
    accel: float = 0.0
    jerk: float = 0.0
    snap: float = 0.0
    x: float = 0.0
    psi: float = 0.0


class LqrController:
    """u = τ_ff - K (s - s_ref), s_ref = (x_ref, ψ_ref, φ_ff, v, r, 0)."""

    def __init__(self, model: WipModel, drivetrain: DriveTrain,
                 q_diag: tuple[float, ...] = Q_DIAG, r_diag: tuple[float, ...] = R_DIAG,
                 current_limit: float = 49.0) -> None:
        self.model = model
        self.lin = linearize_upright(model)
        F, G = self.lin.F, self.lin.G
        Q, Rm = np.diag(q_diag), np.diag(r_diag)
        P = scipy.linalg.solve_continuous_are(F, G, Q, Rm)
        self.K = np.linalg.solve(Rm, G.T @ P)  # (2, 6)
        self.torque_per_amp = drivetrain.wheel_torque_per_amp()
        self.current_limit = current_limit
        # Flatness feed-forward of the planar linear model (τ_L = τ_R = τ/2):
        #   ẍ = a φ + b τ,  φ̈ = c φ + e τ;  y = e x - b φ is flat: ÿ = (e a - b c) φ.
        # Choosing y = e x_d for the desired path x_d(t) gives φ_d = e ẍ_d / (e a - b c),
        # x = x_d + (b/e) φ_d (the wheels first roll back to lean the body) and
        # τ = (φ̈_d - c φ_d) / e. It needs x_d's derivatives up to the 4th (accel, jerk, snap).
        a, c = F[3, 2], F[5, 2]
        b, e = G[3, :].sum() / 2, G[5, :].sum() / 2
        self._phi_per_accel = e / (e * a - b * c)
        self._x_per_phi = b / e
        self._c, self._e = c, e

    def feedforward(self, ref: Reference) -> tuple[Vec, Vec]:
        """(s_ref (6,), τ_ff (2,)) for the set points; see the flatness note in __init__."""
        phi = self._phi_per_accel * ref.accel
        phid = self._phi_per_accel * ref.jerk
        phidd = self._phi_per_accel * ref.snap
        s_ref = np.array([ref.x + self._x_per_phi * phi, ref.psi, phi,
                          ref.v + self._x_per_phi * phid, ref.yaw_rate, phid])
        tau = (phidd - self._c * phi) / self._e
        return s_ref, np.array([tau / 2, tau / 2])

    def closed_loop_poles(self) -> Vec:
        return np.linalg.eigvals(self.lin.F - self.lin.G @ self.K)

    def torques(self, state: Vec, ref: Reference) -> Vec:
        """(τ_L, τ_R) N·m for the estimated state (x, ψ, φ, ẋ, ψ̇, φ̇)."""
        s_ref, tau_ff = self.feedforward(ref)
        return tau_ff - self.K @ (np.asarray(state) - s_ref)

    def currents(self, state: Vec, ref: Reference) -> Vec:
        """Motor currents (i_L, i_R) A, clamped to ±current_limit."""
        i = self.torques(state, ref) / self.torque_per_amp
        return np.clip(i, -self.current_limit, self.current_limit)
