"""What a body-fixed IMU sees, from the model's state and accelerations.

All vectors in x1y1z1 components (docs/conventions.md). Used by the plant's sensor model and
by the estimator's measurement models (whose compiled cycle calls ``specific_force_into``),
so both predict the same physics.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from estimator.kernel_cache import njit

__all__ = ["body_rate", "point_acceleration", "sensor_matrix", "specific_force",
           "specific_force_and_partials", "specific_force_into", "specific_force_partials"]

Vec = NDArray[np.float64]


def body_rate(q_imu: float, qd: Vec) -> Vec:
    """Angular velocity of the body ω_B = ψ̇ k0 + φ̇ i1 in x1y1z1, rad/s."""
    s, c = math.sin(q_imu), math.cos(q_imu)
    psid, phid = float(qd[1]), float(qd[2])
    return np.array([phid, psid * c, psid * s])


@njit(cache=True)
def specific_force_into(s: float, c: float, xd: float, psid: float, phid: float,
                        xdd: float, psidd: float, phidd: float, rx: float, ry: float,
                        rz: float, g: float, f: Vec, d_q: Vec, d_qd: Vec, d_qdd: Vec) -> None:
    """The specific force f (3,) at the body point r = (rx, ry, rz) [m, x1y1z1] and its
    partials, written into the arrays given: ∂f/∂q_imu (3,), ∂f/∂qd (3,3), ∂f/∂qdd (3,3).
    s, c = sin, cos of q_imu. ``g`` = 0 gives the point's inertial acceleration.

    a_P = a_O + α_B × r + ω_B × (ω_B × r), with a_O = ẍ i0 + ẋ ψ̇ j0 (seed eq. 25),
    ω_B = ψ̇ k0 + φ̇ i1 and α_B = ψ̈ k0 + φ̈ i1 + φ̇ ψ̇ (k0 × i1), k0 × i1 = i0; in x1y1z1
    i0 = (0, s, -c), j0 = (-1, 0, 0), k0 = (0, c, s). f = a_P + g k0.
    """
    w0, w1, w2 = phid, psid * c, psid * s
    al0, al1, al2 = phidd, psidd * c + phid * psid * s, psidd * s - phid * psid * c
    u = w0 * rx + w1 * ry + w2 * rz  # ω·r
    ww = w0 * w0 + w1 * w1 + w2 * w2
    # a_O + α × r + ω (ω·r) - r |ω|² + g k0
    f[0] = -xd * psid + (al1 * rz - al2 * ry) + w0 * u - rx * ww
    f[1] = xdd * s + (al2 * rx - al0 * rz) + w1 * u - ry * ww + g * c
    f[2] = -xdd * c + (al0 * ry - al1 * rx) + w2 * u - rz * ww + g * s
    # ∂/∂qdd (f is linear in qdd): columns ẍ, ψ̈, φ̈
    d_qdd[0, 0], d_qdd[0, 1], d_qdd[0, 2] = 0.0, c * rz - s * ry, 0.0
    d_qdd[1, 0], d_qdd[1, 1], d_qdd[1, 2] = s, s * rx, -rz
    d_qdd[2, 0], d_qdd[2, 1], d_qdd[2, 2] = -c, -c * rx, ry
    # ∂/∂qd; cr = i0 × r, ∂u/∂ψ̇ = c ry + s rz, ∂u/∂φ̇ = rx
    cr0, cr1, cr2 = s * rz + c * ry, -c * rx, -s * rx
    up = c * ry + s * rz
    d_qd[0, 0], d_qd[1, 0], d_qd[2, 0] = -psid, 0.0, 0.0
    d_qd[0, 1] = -xd + phid * cr0 + w0 * up - 2.0 * psid * rx
    d_qd[1, 1] = phid * cr1 + c * u + w1 * up - 2.0 * psid * ry
    d_qd[2, 1] = phid * cr2 + s * u + w2 * up - 2.0 * psid * rz
    d_qd[0, 2] = psid * cr0 + u + w0 * rx - 2.0 * phid * rx
    d_qd[1, 2] = psid * cr1 + w1 * rx - 2.0 * phid * ry
    d_qd[2, 2] = psid * cr2 + w2 * rx - 2.0 * phid * rz
    # ∂/∂q: ∂α/∂q = (0, dal_y, dal_z), ∂ω/∂q = (0, -ψ̇ s, ψ̇ c)
    dal_y = -psidd * s + phid * psid * c
    dal_z = psidd * c + phid * psid * s
    du = psid * (-s * ry + c * rz)
    d_q[0] = (dal_y * rz - dal_z * ry) + w0 * du
    d_q[1] = xdd * c + dal_z * rx - psid * s * u + w1 * du - g * s
    d_q[2] = xdd * s - dal_y * rx + psid * c * u + w2 * du + g * c


def specific_force_and_partials(q_imu: float, qd: Vec, qdd: Vec, r: Vec, g: float
                                ) -> tuple[Vec, Vec, Vec, Vec]:
    """What an accelerometer at ``r`` [m, x1y1z1] measures, f = a_P - g_vec = a_P + g k0
    (x1y1z1, m/s²), and its partial derivatives with respect to q_imu (3,), to
    qd = (ẋ, ψ̇, φ̇) (3,3) and to qdd = (ẍ, ψ̈, φ̈) (3,3). Analytic; the accelerometer's
    measurement Jacobian is built from these and ∂qdd/∂state."""
    f, d_q, d_qd, d_qdd = np.empty(3), np.empty(3), np.empty((3, 3)), np.empty((3, 3))
    specific_force_into(math.sin(q_imu), math.cos(q_imu), float(qd[0]), float(qd[1]),
                        float(qd[2]), float(qdd[0]), float(qdd[1]), float(qdd[2]),
                        float(r[0]), float(r[1]), float(r[2]), float(g), f, d_q, d_qd, d_qdd)
    return f, d_q, d_qd, d_qdd


def point_acceleration(q_imu: float, qd: Vec, qdd: Vec, r: Vec) -> Vec:
    """Inertial acceleration of the body point at ``r`` [m, x1y1z1], in x1y1z1, m/s²."""
    return specific_force_and_partials(q_imu, qd, qdd, r, 0.0)[0]


def specific_force(q_imu: float, qd: Vec, qdd: Vec, r: Vec, g: float) -> Vec:
    """What an accelerometer at ``r`` measures, f = a_P - g_vec = a_P + g k0, in x1y1z1, m/s²."""
    return specific_force_and_partials(q_imu, qd, qdd, r, g)[0]


def sensor_matrix(x_axis: Vec, y_axis: Vec, z_axis: Vec) -> Vec:
    """S (3,3) whose rows are the sensor axes in x1y1z1: v_sensor = S @ v_1."""
    S = np.array([x_axis, y_axis, z_axis], dtype=float)
    if not np.allclose(S @ S.T, np.eye(3), atol=1e-9) or np.linalg.det(S) < 0:
        raise ValueError("IMU axes must be orthonormal and right-handed")
    return S


def specific_force_partials(q_imu: float, qd: Vec, qdd: Vec, r: Vec, g: float
                            ) -> tuple[Vec, Vec, Vec]:
    """The partial derivatives of ``specific_force``: (∂/∂q_imu, ∂/∂qd, ∂/∂qdd)."""
    return specific_force_and_partials(q_imu, qd, qdd, r, g)[1:]
