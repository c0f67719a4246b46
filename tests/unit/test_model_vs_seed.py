"""Our derivation against the seed's typeset equations. Every disagreement is listed in
docs/model.md; these tests pin the list: an entry not in it that disagrees, or an entry in it
that agrees, fails."""

from __future__ import annotations

import numpy as np
import pytest
import sympy as sp

from estimator.derivation import derive, seed_factorization
from tests.unit import seed_equations as seed


@pytest.fixture(scope="module")
def kane():
    return derive()


def _numeric_equal(a: sp.Expr, b: sp.Expr, syms: list[sp.Symbol], trials: int = 5) -> bool:
    f = sp.lambdify(syms, a - b, "math")
    rng = np.random.default_rng(7)
    for _ in range(trials):
        vals = rng.uniform(0.3, 2.0, len(syms)) * rng.choice([-1, 1], len(syms))
        if abs(f(*vals)) > 1e-9 * (1 + abs(sp.lambdify(syms, a, "math")(*vals))):
            return False
    return True


# (matrix, row, col) -> the correct typeset entry, per docs/model.md §"Disagreements"
DOCUMENTED_A = {(1, 1), (1, 2), (2, 1)}  # M3 lacks the 2 on YZ_B; M4 has + MX_B M1/m_B
DOCUMENTED_C = {(1, 1), (1, 2), (2, 1)}  # M7 has MX_B for MY_B; C[2,1] lacks the factor ψ̇


def test_eq27_agrees_except_documented(kane) -> None:
    A_seed, C_seed = seed.eq27(kane.symbols, kane.speeds)
    C_ours = seed_factorization(kane.velocity_terms, kane.speeds)
    syms = sorted((A_seed.free_symbols | C_seed.free_symbols | kane.mass_matrix.free_symbols
                   | C_ours.free_symbols), key=str)
    bad_A = {(i, j) for i in range(3) for j in range(3)
             if not _numeric_equal(kane.mass_matrix[i, j], A_seed[i, j], syms)}
    bad_C = {(i, j) for i in range(3) for j in range(3)
             if not _numeric_equal(C_ours[i, j], C_seed[i, j], syms)}
    assert bad_A == DOCUMENTED_A
    assert bad_C == DOCUMENTED_C


def test_eq27_corrections_are_exactly_the_documented_ones(kane) -> None:
    """Applying the four corrections of docs/model.md to the seed gives our model."""
    s = kane.symbols
    _xd, psid, phid = kane.speeds
    q = s["q_imu"]
    mB, MX, MY, MZ = s["m_B"], s["MX_B"], s["MY_B"], s["MZ_B"]
    YY, ZZ, YZ = s["YY_B"], s["ZZ_B"], s["YZ_B"]
    A_seed, C_seed = seed.eq27(s, kane.speeds)
    M1 = MY * sp.cos(q) + MZ * sp.sin(q)
    M2 = MZ * sp.cos(q) - MY * sp.sin(q)
    M8 = YZ * sp.cos(2 * q) + (ZZ - YY) * sp.cos(q) * sp.sin(q)
    A_fix = A_seed.copy()
    A_fix[1, 1] += YZ * sp.cos(q) * sp.sin(q)  # 1. M3: 2·YZ_B cos q sin q
    A_fix[1, 2] -= 2 * MX * M1 / mB  # 2. M4: - MX_B M1 / m_B
    A_fix[2, 1] -= 2 * MX * M1 / mB
    dM7 = 2 * (MY - MX) * MZ * sp.cos(2 * q) / mB  # 3. M7: 2 MY_B MZ_B cos 2q
    C_fix = C_seed.copy()
    C_fix[1, 1] += dM7 * phid / 2
    C_fix[1, 2] += dM7 * psid / 2
    C_fix[2, 1] = (M8 - M1 * M2 / mB) * psid  # 4. C[3,2] times ψ̇
    C_ours = seed_factorization(kane.velocity_terms, kane.speeds)
    syms = sorted(A_fix.free_symbols | C_fix.free_symbols, key=str)
    for i in range(3):
        for j in range(3):
            assert _numeric_equal(kane.mass_matrix[i, j], A_fix[i, j], syms), ("A", i, j)
            assert _numeric_equal(C_ours[i, j], C_fix[i, j], syms), ("C", i, j)


def _kim_substitution(kane, k):
    """Seed eqs. 29-32: our symbols in terms of Kim et al.'s, with κ = q_imu + φ."""
    s = kane.symbols
    q = s["q_imu"]
    kappa = q + k["phi"]
    I1, I2, I3 = k["I_1"], k["I_2"], k["I_3"]
    return {
        s["m_B"]: k["m_S"], s["m_w"]: k["m_C"], s["L"]: 2 * k["L"], s["R"]: k["R"],
        s["ZZ_w"]: k["I_w2"], s["YY_w"]: k["I_w3"],
        s["MX_B"]: 0, s["MY_B"]: k["m_S"] * k["d"] * sp.cos(kappa),
        s["MZ_B"]: k["m_S"] * k["d"] * sp.sin(kappa),
        s["XX_B"]: I3, s["YY_B"]: I1 * sp.sin(q) ** 2 + I2 * sp.cos(q) ** 2,
        s["ZZ_B"]: I1 * sp.cos(q) ** 2 + I2 * sp.sin(q) ** 2,
        s["YZ_B"]: (I2 - I1) * sp.cos(q) * sp.sin(q), s["XY_B"]: 0, s["XZ_B"]: 0,
    }


def test_kim_substitution_gives_eq33(kane) -> None:
    A33, C33, k = seed.eq33(kane.speeds)
    sub = _kim_substitution(kane, k)
    A = kane.mass_matrix.subs(sub)
    C = seed_factorization(kane.velocity_terms, kane.speeds).subs(sub)
    syms = sorted(A.free_symbols | C.free_symbols | A33.free_symbols, key=str)
    for i in range(3):
        for j in range(3):
            assert _numeric_equal(A[i, j], A33[i, j], syms), ("A", i, j)
            assert _numeric_equal(C[i, j], C33[i, j], syms), ("C", i, j)
    # and q_imu has dropped out: the model depends on the pitch φ only
    assert kane.symbols["q_imu"] not in sp.simplify(A - A33).free_symbols


def test_difference_from_kim_is_the_acceleration_correction(kane) -> None:
    """Seed §5.2.5: eq. 33 = -(eq. 28) except in row 2 of C q̇, and the difference is the
    generalized inertia force of the two terms Kim et al. missed in the body's acceleration
    (seed eq. 34): Δa = (-u1 u2 + u2 u3 d cos φ) n3, against ∂v_S/∂u2 = d sin φ n3."""
    A33, C33, k = seed.eq33(kane.speeds)
    A28, C28 = seed.eq28(kane.speeds, k)
    xd, psid, phid = kane.speeds
    mS, d, phi = k["m_S"], k["d"], k["phi"]
    assert sp.simplify(A33 + A28) == sp.zeros(3, 3)
    qd = sp.Matrix(kane.speeds)
    diff = sp.simplify(C33 * qd + C28 * qd)
    delta_a_n3 = -xd * psid + psid * phid * d * sp.cos(phi)
    dv_du = [sp.Matrix([1, 0, 0]), sp.Matrix([0, 0, d * sp.sin(phi)]),
             sp.Matrix([-d * sp.cos(phi), -d * sp.sin(phi), 0])]
    expected = sp.Matrix([mS * sp.Matrix([0, 0, delta_a_n3]).dot(v) for v in dv_du])
    assert sp.simplify(diff - expected) == sp.zeros(3, 1)
    assert diff[0] == 0 and diff[2] == 0


def test_rhs_matches_seed_eq1_to_eq3(kane) -> None:
    """Torques, gravity and an end-effector force: seed §5.3 with r in x0y0z0."""
    s = dict(kane.symbols)
    q = s["q_imu"]
    for n in ("r0_x", "r0_y", "r0_z"):
        s[n] = sp.Symbol(n, real=True)
    rhs_seed = seed.rhs(s)
    # our external load takes the point in x1y1z1; the seed's r is in x0y0z0
    r1 = (s["r_x"], s["r_y"], s["r_z"])
    r0 = (sp.sin(q) * r1[1] - sp.cos(q) * r1[2], -r1[0], sp.cos(q) * r1[1] + sp.sin(q) * r1[2])
    rhs_seed = rhs_seed.subs({s["r0_x"]: r0[0], s["r0_y"]: r0[1], s["r0_z"]: r0[2]},
                             simultaneous=True)
    ours = (kane.input_matrix * sp.Matrix([s["tau_L"], s["tau_R"]]) + kane.gravity
            + kane.external + kane.external_torque)
    assert (ours - rhs_seed).applyfunc(lambda e: sp.simplify(sp.expand_trig(e))) == \
        sp.zeros(3, 1)
