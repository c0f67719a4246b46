"""Symbolic derivation of the wheeled inverted pendulum by Kane's method (sympy.physics).

This is the source of truth the numeric model (``estimator.model``) is checked against; it is
never imported at run time. Conventions are the seed's (docs/conventions.md, docs/model.md):

* frame F0 = x0y0z0: origin O (mid-point of the wheel centres), x0 heading, z0 up, y0 from
  the right wheel to the left wheel; it yaws by ψ about the vertical of the ground frame N;
* frame B = x1y1z1, fixed to the body: x1 = -y0, y1 along the base link at angle q_imu from
  z0 (leaning towards +x0 for q_imu > 0), z1 = x1 × y1;
* wheels WL, WR turn by θ_L, θ_R about y0, absolute (relative to F0, not to the body);
* generalized speeds u = (ẋ, ψ̇, φ̇) in that order, with q̇_imu = -φ̇ (body pose fixed);
* equations of motion ``A(q) u̇ + C(q, u) u = B τ + G(q) + Q_ext``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import sympy as sp
from sympy.physics import mechanics as me

__all__ = ["KaneModel", "derive", "seed_factorization"]


@dataclass(frozen=True)
class KaneModel:
    """Result of the derivation. All matrices are sympy expressions in ``symbols``."""

    symbols: dict[str, sp.Symbol]  # parameters, q_imu, speeds, torques, external load
    speeds: tuple[sp.Symbol, sp.Symbol, sp.Symbol]  # (xd, psid, phid)
    accels: tuple[sp.Symbol, sp.Symbol, sp.Symbol]
    mass_matrix: sp.Matrix  # A(q_imu), 3x3
    velocity_terms: sp.Matrix  # C(q, u) u, 3x1 (left-hand side)
    gravity: sp.Matrix  # generalized gravity, right-hand side, 3x1
    input_matrix: sp.Matrix  # 3x2, maps (tau_L, tau_R), right-hand side
    external: sp.Matrix  # generalized force of a force F (x0y0z0) at body point r (x1y1z1)
    external_torque: sp.Matrix  # generalized force of a torque T (x0y0z0) on the body
    kinetic_energy: sp.Expr
    potential_energy: sp.Expr  # gravity, zero at the height of O


def _params() -> dict[str, sp.Symbol]:
    names = ("m_B m_w L R g YY_w ZZ_w MX_B MY_B MZ_B "
             "XX_B YY_B ZZ_B XY_B XZ_B YZ_B tau_L tau_R "
             "F_x F_y F_z r_x r_y r_z T_x T_y T_z")
    return {n: sp.Symbol(n, real=True) for n in names.split()}


@cache
def derive() -> KaneModel:
    """Kane's equations of the seed's general model (seed §1-§5), derived afresh.

    Takes a few seconds; cached.
    """
    s = _params()
    X0, Y0, psi, thL, thR, q = me.dynamicsymbols("X0 Y0 psi theta_L theta_R q_imu")
    u1, u2, u3 = me.dynamicsymbols("xd psid phid")
    t = me.dynamicsymbols._t

    N = me.ReferenceFrame("N")
    F0 = N.orientnew("F0", "Axis", (psi, N.z))
    # x1 = -y0 (rotate F0 by -90° about z0), then tilt about x1 by (pi/2 - q_imu) so that
    # y1 = sin(q) x0 + cos(q) z0 and z1 = -cos(q) x0 + sin(q) z0 (seed §5.2.3).
    Fi = F0.orientnew("Fi", "Axis", (-sp.pi / 2, F0.z))
    B = Fi.orientnew("B", "Axis", (sp.pi / 2 - q, Fi.x))
    WL = F0.orientnew("WL", "Axis", (thL, F0.y))
    WR = F0.orientnew("WR", "Axis", (thR, F0.y))

    O = me.Point("O")  # noqa: E741  (the seed names the point O)
    O.set_vel(N, X0.diff(t) * N.x + Y0.diff(t) * N.y)
    CL = O.locatenew("CL", s["L"] / 2 * F0.y)
    CR = O.locatenew("CR", -s["L"] / 2 * F0.y)
    ms = s["MX_B"] * B.x + s["MY_B"] * B.y + s["MZ_B"] * B.z
    G = O.locatenew("G", ms / s["m_B"])
    P = O.locatenew("P", s["r_x"] * B.x + s["r_y"] * B.y + s["r_z"] * B.z)
    for pt in (CL, CR, G, P):
        pt.v2pt_theory(O, N, F0 if pt in (CL, CR) else B)

    # The wheel is axisymmetric: XX_w = ZZ_w (seed §5.2.1). With XX_w != ZZ_w the yaw inertia
    # would depend on the wheel angles θ_L, θ_R.
    I_B = me.inertia(B, s["XX_B"], s["YY_B"], s["ZZ_B"], s["XY_B"], s["YZ_B"], s["XZ_B"])
    body = me.RigidBody("body", G, B, s["m_B"], (I_B, G))
    wl = me.RigidBody("wheel_L", CL, WL, s["m_w"],
                      (me.inertia(WL, s["ZZ_w"], s["YY_w"], s["ZZ_w"]), CL))
    wr = me.RigidBody("wheel_R", CR, WR, s["m_w"],
                      (me.inertia(WR, s["ZZ_w"], s["YY_w"], s["ZZ_w"]), CR))

    R, L = s["R"], s["L"]
    kd = [
        X0.diff(t) - u1 * sp.cos(psi),  # eq. 8
        Y0.diff(t) - u1 * sp.sin(psi),  # eq. 9
        psi.diff(t) - u2,
        thL.diff(t) - (u1 / R - L / (2 * R) * u2),  # eq. 10
        thR.diff(t) - (u1 / R + L / (2 * R) * u2),  # eq. 11
        q.diff(t) + u3,  # q̇_imu = -φ̇
    ]
    tau_L, tau_R = s["tau_L"], s["tau_R"]
    force_vec = s["F_x"] * F0.x + s["F_y"] * F0.y + s["F_z"] * F0.z
    torque_vec = s["T_x"] * F0.x + s["T_y"] * F0.y + s["T_z"] * F0.z
    loads = [
        (G, -s["m_B"] * s["g"] * N.z),  # the wheels' weight does no work
        (WL, tau_L * F0.y), (WR, tau_R * F0.y),  # motors drive the wheels about y0 ...
        (B, -(tau_L + tau_R) * F0.y + torque_vec),  # ... and react on the body
        (P, force_vec),
    ]
    km = me.KanesMethod(N, q_ind=[X0, Y0, psi, thL, thR, q], u_ind=[u1, u2, u3], kd_eqs=kd)
    fr, frstar = km.kanes_equations([body, wl, wr], loads)

    # Plain symbols instead of functions of time, for everything downstream.
    xd, psid, phid = sp.symbols("xd psid phid", real=True)
    xdd, psidd, phidd = sp.symbols("xdd psidd phidd", real=True)
    q_s = sp.Symbol("q_imu", real=True)
    plain = {u1.diff(t): xdd, u2.diff(t): psidd, u3.diff(t): phidd}
    plain2 = {u1: xd, u2: psid, u3: phid, q: q_s}

    angles = (q_s, thL, thR, psi)

    def clean(e: sp.Expr) -> sp.Expr:
        # Polynomials in sin, cos with sin² replaced by 1 - cos²: canonical enough to
        # compare term by term, and far faster than trigsimp.
        e = sp.expand(sp.expand_trig(sp.sympify(e).subs(plain).subs(plain2)))
        for a in angles:
            e = sp.expand(e.subs(sp.sin(a) ** 2, 1 - sp.cos(a) ** 2))
        return e

    # Kane: fr + frstar = 0  ->  -frstar = fr, -frstar = A u̇ + C u.
    lhs = (-frstar).applyfunc(clean)
    rhs = fr.applyfunc(clean)
    acc = (xdd, psidd, phidd)
    A = sp.Matrix(3, 3, lambda i, j: lhs[i].coeff(acc[j]))
    vel = (lhs - A * sp.Matrix(acc)).applyfunc(sp.expand)
    zero_loads = {tau_L: 0, tau_R: 0, s["g"]: 0, s["F_x"]: 0, s["F_y"]: 0, s["F_z"]: 0,
                  s["T_x"]: 0, s["T_y"]: 0, s["T_z"]: 0}
    grav = rhs.subs({k: v for k, v in zero_loads.items() if k != s["g"]}).applyfunc(sp.expand)
    Bm = sp.Matrix(3, 2, lambda i, j: rhs[i].coeff((tau_L, tau_R)[j]))
    ext = sp.Matrix([rhs[i].subs({tau_L: 0, tau_R: 0, s["g"]: 0, s["T_x"]: 0, s["T_y"]: 0,
                                  s["T_z"]: 0}) for i in range(3)]).applyfunc(sp.expand)
    ext_t = sp.Matrix([rhs[i].subs({tau_L: 0, tau_R: 0, s["g"]: 0, s["F_x"]: 0, s["F_y"]: 0,
                                    s["F_z"]: 0}) for i in range(3)]).applyfunc(sp.expand)

    ke = sum((b.kinetic_energy(N) for b in (body, wl, wr)), sp.Integer(0))
    qdot_sub = km.kindiffdict()
    ke = clean(sp.sympify(ke).subs(qdot_sub))
    pe = clean(s["m_B"] * s["g"] * G.pos_from(O).dot(N.z))

    s_out = dict(s)
    s_out["q_imu"] = q_s
    return KaneModel(
        symbols=s_out, speeds=(xd, psid, phid), accels=acc, mass_matrix=A,
        velocity_terms=vel, gravity=grav, input_matrix=Bm, external=ext,
        external_torque=ext_t, kinetic_energy=ke, potential_energy=pe,
    )


def seed_factorization(velocity_terms: sp.Matrix, speeds: tuple[sp.Symbol, ...]) -> sp.Matrix:
    """The seed's C(q, u) from the velocity-product vector C u (seed code A.1, lines 113-127).

    The seed's MATLAB puts the coefficient of u_j² into C[i, j] (times u_j) and splits the
    coefficient of each cross term u_j u_k half into C[i, j] (times u_k), half into C[i, k]
    (times u_j). C is not unique; C u is.
    """
    n = len(speeds)
    C = sp.zeros(n, n)
    for i in range(n):
        poly = sp.Poly(sp.expand(velocity_terms[i]), *speeds)
        for monom, coeff in poly.terms():
            idx = [k for k, p in enumerate(monom) for _ in range(p)]
            if len(idx) != 2:
                raise ValueError(f"velocity term {i} is not quadratic in the speeds: {monom}")
            j, k = idx
            if j == k:
                C[i, j] += coeff * speeds[j]
            else:
                C[i, j] += coeff * speeds[k] / 2
                C[i, k] += coeff * speeds[j] / 2
    return C.applyfunc(sp.expand)
