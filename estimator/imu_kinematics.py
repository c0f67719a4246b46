"""What a body-fixed IMU sees, from the model's state and accelerations.

All vectors in x1y1z1 components (docs/conventions.md). Used by the plant's sensor model and
by the estimator's measurement models, so both predict the same physics.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

__all__ = ["body_rate", "point_acceleration", "sensor_matrix", "specific_force"]

Vec = NDArray[np.float64]


def body_rate(q_imu: float, qd: Vec) -> Vec:
    """Angular velocity of the body ω_B = ψ̇ k0 + φ̇ i1 in x1y1z1, rad/s."""
    s, c = math.sin(q_imu), math.cos(q_imu)
    psid, phid = float(qd[1]), float(qd[2])
    return np.array([phid, psid * c, psid * s])


def point_acceleration(q_imu: float, qd: Vec, qdd: Vec, r: Vec) -> Vec:
    """Inertial acceleration of the body point at ``r`` [m, x1y1z1], in x1y1z1, m/s².

    a_P = a_O + α_B × r + ω_B × (ω_B × r), with a_O = ẍ i0 + ẋ ψ̇ j0 (seed eq. 25) and
    α_B = ψ̈ k0 + φ̈ i1 + φ̇ ψ̇ (k0 × i1), k0 × i1 = i0.
    """
    s, c = math.sin(q_imu), math.cos(q_imu)
    xd, psid, phid = float(qd[0]), float(qd[1]), float(qd[2])
    xdd, psidd, phidd = float(qdd[0]), float(qdd[1]), float(qdd[2])
    rx, ry, rz = float(r[0]), float(r[1]), float(r[2])
    # a_O: i0 = (0, s, -c), j0 = (-1, 0, 0)
    ax, ay, az = -xd * psid, xdd * s, -xdd * c
    w = (phid, psid * c, psid * s)
    al = (phidd, psidd * c + phid * psid * s, psidd * s - phid * psid * c)
    # α × r
    ax += al[1] * rz - al[2] * ry
    ay += al[2] * rx - al[0] * rz
    az += al[0] * ry - al[1] * rx
    # ω × (ω × r) = ω (ω·r) - r |ω|²
    wr = w[0] * rx + w[1] * ry + w[2] * rz
    ww = w[0] * w[0] + w[1] * w[1] + w[2] * w[2]
    return np.array([ax + w[0] * wr - rx * ww, ay + w[1] * wr - ry * ww,
                     az + w[2] * wr - rz * ww])


def specific_force(q_imu: float, qd: Vec, qdd: Vec, r: Vec, g: float) -> Vec:
    """What an accelerometer at ``r`` measures, f = a_P - g_vec = a_P + g k0, in x1y1z1, m/s²."""
    a = point_acceleration(q_imu, qd, qdd, r)
    a[1] += g * math.cos(q_imu)
    a[2] += g * math.sin(q_imu)
    return a


def sensor_matrix(x_axis: Vec, y_axis: Vec, z_axis: Vec) -> Vec:
    """S (3,3) whose rows are the sensor axes in x1y1z1: v_sensor = S @ v_1."""
    S = np.array([x_axis, y_axis, z_axis], dtype=float)
    if not np.allclose(S @ S.T, np.eye(3), atol=1e-9) or np.linalg.det(S) < 0:
        raise ValueError("IMU axes must be orthonormal and right-handed")
    return S


def specific_force_partials(q_imu: float, qd: Vec, qdd: Vec, r: Vec, g: float
                            ) -> tuple[Vec, Vec, Vec]:
    """Partial derivatives of ``specific_force`` (x1y1z1, m/s²): with respect to q_imu (3,),
    to qd = (ẋ, ψ̇, φ̇) (3,3) and to qdd = (ẍ, ψ̈, φ̈) (3,3). Analytic; the accelerometer's
    measurement Jacobian is built from these and ∂qdd/∂state."""
    s, c = math.sin(q_imu), math.cos(q_imu)
    xd, psid, phid = float(qd[0]), float(qd[1]), float(qd[2])
    xdd, psidd = float(qdd[0]), float(qdd[1])
    rx, ry, rz = float(r[0]), float(r[1]), float(r[2])
    w = np.array([phid, psid * c, psid * s])
    rv = np.array([rx, ry, rz])
    u = phid * rx + psid * (c * ry + s * rz)  # ω·r
    # ∂/∂qdd: columns ẍ, ψ̈, φ̈ (a is linear in qdd)
    d_qdd = np.array([[0.0, c * rz - s * ry, 0.0],
                      [s, s * rx, -rz],
                      [-c, -c * rx, ry]])
    # ∂/∂qd
    d_qd = np.empty((3, 3))
    d_qd[:, 0] = (-psid, 0.0, 0.0)
    cr = np.array([s * rz + c * ry, -c * rx, -s * rx])  # (0, s, -c) × r
    k0 = np.array([0.0, c, s])
    d_qd[:, 1] = (np.array([-xd, 0.0, 0.0]) + phid * cr + k0 * u
                  + w * (c * ry + s * rz) - 2.0 * psid * rv)
    d_qd[:, 2] = psid * cr + np.array([u, 0.0, 0.0]) + w * rx - 2.0 * phid * rv
    # ∂/∂q
    dal_y = -psidd * s + phid * psid * c
    dal_z = psidd * c + phid * psid * s
    dw = np.array([0.0, -psid * s, psid * c])
    du = psid * (-s * ry + c * rz)
    d_q = (np.array([0.0, xdd * c, xdd * s])
           + np.array([dal_y * rz - dal_z * ry, dal_z * rx, -dal_y * rx])
           + dw * u + w * du + g * np.array([0.0, -s, c]))
    return d_q, d_qd, d_qdd


def specific_force_and_partials(q_imu: float, qd: Vec, qdd: Vec, r: Vec, g: float
                                ) -> tuple[Vec, Vec, Vec, Vec]:
    """``specific_force`` and ``specific_force_partials`` in one call (the EKF's hot path)."""
    return (specific_force(q_imu, qd, qdd, r, g), *specific_force_partials(q_imu, qd, qdd, r, g))
