"""The Kane model's arithmetic as compiled scalar kernels (numba), shared by ``WipModel``
(plant, controller, tests) and the EKF's compiled cycle (``estimator.ekf_kernel``).

One implementation: ``WipModel`` wraps these, and tests/unit/test_model_vs_derivation.py
checks them against the sympy derivation. Conventions: docs/conventions.md; the equations
and every difference from the seed: docs/model.md. ``A qdd + C(q_imu, qd) qd = B τ + G + Q``
with qd = (ẋ, ψ̇, φ̇) [m/s, rad/s, rad/s], τ = (τ_L, τ_R) [N·m], everything depending on the
pose through q_imu [rad] only (s = sin q_imu, c = cos q_imu below).

Why compiled: the estimator's 1 kHz cycle evaluates the model and its Jacobians every step,
and as Python scalars that alone cost ~35 µs (bench/bench_model.py). numba compiles these
functions to machine code without fast-math, so results are IEEE-exact and repeatable;
``NUMBA_DISABLE_JIT=1`` runs the very same code as Python for debugging.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from estimator.kernel_cache import njit
from estimator.params import RobotParams

__all__ = ["model_constants", "qdd_jacobians_into", "solve_acc", "terms", "wheel_rates"]

Vec = NDArray[np.float64]

# indices into the constants vector of model_constants
INV_M, A11, A12, A33, A22C, BR, BL, MY, MZ, MX, YY, ZZ, YZ, XY, XZ, GRAV, KAPPA = range(17)


def model_constants(p: RobotParams) -> Vec:
    """The constants the kernels need, (17,) float64, SI units (index names above)."""
    m = p.m_B
    c = np.zeros(17)
    c[INV_M] = 1.0 / m
    c[A11] = m + 2.0 * p.m_w + 2.0 * p.YY_w / p.R**2
    c[A12] = p.MX_B
    c[A33] = (p.MY_B**2 + p.MZ_B**2) / m + p.XX_B
    # yaw inertia terms that do not depend on q_imu
    c[A22C] = (p.m_w * p.L**2 / 2.0 + p.YY_w * p.L**2 / (2.0 * p.R**2)
               + 2.0 * p.ZZ_w + p.MX_B**2 / m)
    c[BR] = 1.0 / p.R
    c[BL] = p.L / (2.0 * p.R)
    c[MY], c[MZ], c[MX] = p.MY_B, p.MZ_B, p.MX_B
    c[YY], c[ZZ], c[YZ], c[XY], c[XZ] = p.YY_B, p.ZZ_B, p.YZ_B, p.XY_B, p.XZ_B
    c[GRAV] = p.g
    c[KAPPA] = p.kappa
    return c


@njit(cache=True)
def wheel_rates(mc: Vec, xd: float, psid: float, phid: float) -> tuple[float, float]:
    """(θ̇_L + φ̇, θ̇_R + φ̇), rad/s: each wheel's rate relative to the body, what the
    body-mounted encoders and the motors' friction see (seed eqs. 10-11; the rows of B)."""
    a = mc[BR] * xd + phid
    b = mc[BL] * psid
    return a - b, a + b


@njit(cache=True)
def terms(mc: Vec, s: float, c: float) -> tuple[float, ...]:
    """The seed's auxiliary terms of eq. 27, corrected (docs/model.md):
    (M1, M2, M3, M4, M5, M7, M8, sin 2q, cos 2q)."""
    inv_m = mc[INV_M]
    M1 = mc[MY] * c + mc[MZ] * s
    M2 = mc[MZ] * c - mc[MY] * s
    s2, c2 = 2.0 * s * c, c * c - s * s
    M3 = mc[YY] * c * c + mc[ZZ] * s * s + 2.0 * mc[YZ] * s * c
    M4 = mc[XY] * c + mc[XZ] * s - mc[MX] * M1 * inv_m
    M5 = mc[XY] * s - mc[XZ] * c + mc[MX] * M2 * inv_m
    M8 = mc[YZ] * c2 + (mc[ZZ] - mc[YY]) * s2 / 2.0
    M7 = 2.0 * M1 * M2 * inv_m - 2.0 * M8
    return M1, M2, M3, M4, M5, M7, M8, s2, c2


@njit(cache=True)
def solve_acc(mc: Vec, s: float, c: float, xd: float, psid: float, phid: float,
              tl: float, tr: float, e1: float, e2: float, e3: float):  # type: ignore[no-untyped-def]
    """qdd solving A qdd = B τ + G - C qd + e, with e a generalized external force.

    Returns ((ẍ, ψ̈, φ̈), A⁻¹ as (i11, i12, i13, i22, i23, i33), the terms of ``terms``)."""
    M1, M2, M3, M4, M5, M7, M8, s2, c2 = terms(mc, s, c)
    a11, a12, a13 = mc[A11], mc[A12], -M1
    a22, a23, a33 = mc[A22C] + M2 * M2 * mc[INV_M] + M3, M4, mc[A33]
    h1 = M2 * (psid * psid + phid * phid)
    h2 = M5 * phid * phid - M2 * xd * psid + M7 * psid * phid
    h3 = -0.5 * M7 * psid * psid
    r1 = mc[BR] * (tl + tr) - h1 + e1
    r2 = mc[BL] * (tr - tl) - h2 + e2
    r3 = (tl + tr) + mc[GRAV] * M2 - h3 + e3
    # symmetric 3x3 inverse by cofactors (A is SPD)
    c11 = a22 * a33 - a23 * a23
    c12 = a13 * a23 - a12 * a33
    c13 = a12 * a23 - a13 * a22
    c22 = a11 * a33 - a13 * a13
    c23 = a12 * a13 - a11 * a23
    c33 = a11 * a22 - a12 * a12
    inv_det = 1.0 / (a11 * c11 + a12 * c12 + a13 * c13)
    i11, i12, i13 = c11 * inv_det, c12 * inv_det, c13 * inv_det
    i22, i23, i33 = c22 * inv_det, c23 * inv_det, c33 * inv_det
    acc = (i11 * r1 + i12 * r2 + i13 * r3,
           i12 * r1 + i22 * r2 + i23 * r3,
           i13 * r1 + i23 * r2 + i33 * r3)
    return acc, (i11, i12, i13, i22, i23, i33), (M1, M2, M3, M4, M5, M7, M8, s2, c2)


@njit(cache=True)
def qdd_jacobians_into(mc: Vec, s: float, c: float, xd: float, psid: float, phid: float,
                       tl: float, tr: float, e1: float, e2: float, e3: float,
                       qdd: Vec, dq: Vec, dqd: Vec, dtau: Vec, ainv: Vec) -> None:
    """qdd (3,) and its analytic partials, written into the arrays given:
    dq = ∂qdd/∂q_imu (3,), dqd = ∂qdd/∂qd (3,3), dtau = ∂qdd/∂τ (3,2), and A⁻¹ (3,3).

    ∂qdd/∂z = A⁻¹ (∂(B τ + G - h)/∂z - (∂A/∂z) qdd); the external force e is held constant."""
    acc, inv, t = solve_acc(mc, s, c, xd, psid, phid, tl, tr, e1, e2, e3)
    i11, i12, i13, i22, i23, i33 = inv
    M1, M2, _M3, M4, M5, M7, M8, s2, c2 = t
    xdd, psidd, phidd = acc
    im = mc[INV_M]
    # derivatives with respect to q_imu: dM1 = M2, dM2 = -M1, dM5 = M4
    dM8 = -2.0 * mc[YZ] * s2 + (mc[ZZ] - mc[YY]) * c2
    dM7 = 2.0 * (M2 * M2 - M1 * M1) * im - 2.0 * dM8
    dA13 = -M2
    dA22 = 2.0 * (M8 - M1 * M2 * im)
    dA23 = -M5
    dh1 = -M1 * (psid * psid + phid * phid)
    dh2 = M4 * phid * phid + M1 * xd * psid + dM7 * psid * phid
    dh3 = -0.5 * dM7 * psid * psid
    dg3 = -mc[GRAV] * M1
    v1 = -dh1 - dA13 * phidd
    v2 = -dh2 - (dA22 * psidd + dA23 * phidd)
    v3 = dg3 - dh3 - (dA13 * xdd + dA23 * psidd)
    qdd[0], qdd[1], qdd[2] = xdd, psidd, phidd
    dq[0] = i11 * v1 + i12 * v2 + i13 * v3
    dq[1] = i12 * v1 + i22 * v2 + i23 * v3
    dq[2] = i13 * v1 + i23 * v2 + i33 * v3
    ainv[0, 0], ainv[0, 1], ainv[0, 2] = i11, i12, i13
    ainv[1, 0], ainv[1, 1], ainv[1, 2] = i12, i22, i23
    ainv[2, 0], ainv[2, 1], ainv[2, 2] = i13, i23, i33
    # ∂h/∂qd, row by row; ∂qdd/∂qd = -A⁻¹ ∂h/∂qd
    h11, h12, h13 = 0.0, 2.0 * M2 * psid, 2.0 * M2 * phid
    h21, h22, h23 = -M2 * psid, -M2 * xd + M7 * phid, 2.0 * M5 * phid + M7 * psid
    h31, h32, h33 = 0.0, -M7 * psid, 0.0
    for i in range(3):
        a1, a2, a3 = ainv[i, 0], ainv[i, 1], ainv[i, 2]
        dqd[i, 0] = -(a1 * h11 + a2 * h21 + a3 * h31)
        dqd[i, 1] = -(a1 * h12 + a2 * h22 + a3 * h32)
        dqd[i, 2] = -(a1 * h13 + a2 * h23 + a3 * h33)
        # B = [[br, br], [-bl, bl], [1, 1]]
        dtau[i, 0] = a1 * mc[BR] - a2 * mc[BL] + a3
        dtau[i, 1] = a1 * mc[BR] + a2 * mc[BL] + a3
