"""The numeric model equals the symbolic Kane derivation, term by term, at random points."""

from __future__ import annotations

import numpy as np
import pytest
import sympy as sp

from estimator.derivation import derive, seed_factorization
from estimator.model import RobotParams, WipModel

PARAM_NAMES = [
    "m_B", "m_w", "L", "R", "g", "YY_w", "ZZ_w", "MX_B", "MY_B", "MZ_B",
    "XX_B", "YY_B", "ZZ_B", "XY_B", "XZ_B", "YZ_B",
]


@pytest.fixture(scope="module")
def kane():
    return derive()


def random_params(rng: np.random.Generator) -> RobotParams:
    ref = RobotParams.reference().to_mapping()
    # perturb every parameter, including signs of the small ones, so no term hides
    vals = {k: v * rng.uniform(0.5, 1.5) for k, v in ref.items() if k != "XX_w"}
    for k in ("MX_B", "XY_B", "XZ_B", "YZ_B"):
        vals[k] = rng.uniform(-1.0, 1.0) * max(abs(ref[k]), 0.5)
    return RobotParams(**vals)


def subs_for(kane, p: RobotParams, q: float, qd) -> dict:
    s = kane.symbols
    d = {s[n]: getattr(p, n) for n in PARAM_NAMES}
    d[s["q_imu"]] = q
    d.update(dict(zip(kane.speeds, qd, strict=True)))
    return d


def ev(expr, d) -> np.ndarray:
    return np.array(sp.Matrix(expr).subs(d).evalf(), dtype=float)


@pytest.mark.parametrize("seed", range(6))
def test_numeric_terms_equal_derivation(kane, seed: int) -> None:
    rng = np.random.default_rng(seed)
    p = random_params(rng)
    m = WipModel(p)
    q = rng.uniform(-1.5, 1.5)
    qd = rng.normal(0, 2, 3)
    d = subs_for(kane, p, q, qd)
    np.testing.assert_allclose(m.mass_matrix(q), ev(kane.mass_matrix, d), rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(m.velocity_terms(q, qd), ev(kane.velocity_terms, d).ravel(),
                               rtol=1e-11, atol=1e-9)
    np.testing.assert_allclose(m.gravity_forces(q), ev(kane.gravity, d).ravel(), atol=1e-9)
    np.testing.assert_allclose(m.input_matrix(), ev(kane.input_matrix, d), atol=1e-12)
    C_sym = seed_factorization(kane.velocity_terms, kane.speeds)
    np.testing.assert_allclose(m.coriolis_matrix(q, qd), ev(C_sym, d), rtol=1e-11, atol=1e-9)
    # external force at a body point, and a torque
    s = kane.symbols
    r1 = rng.normal(0, 1, 3)
    f0 = rng.normal(0, 50, 3)
    t0 = rng.normal(0, 10, 3)
    d.update({s["r_x"]: r1[0], s["r_y"]: r1[1], s["r_z"]: r1[2],
              s["F_x"]: f0[0], s["F_y"]: f0[1], s["F_z"]: f0[2],
              s["T_x"]: t0[0], s["T_y"]: t0[1], s["T_z"]: t0[2]})
    np.testing.assert_allclose(m.external_force(q, r1, f0), ev(kane.external, d).ravel(),
                               rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(m.external_torque(t0), ev(kane.external_torque, d).ravel(),
                               atol=1e-12)
    # energies
    assert m.kinetic_energy(q, qd) == pytest.approx(float(kane.kinetic_energy.subs(d)), rel=1e-11)
    assert m.potential_energy(q) == pytest.approx(float(kane.potential_energy.subs(d)), rel=1e-11)


def test_mass_matrix_is_hessian_of_kinetic_energy(kane) -> None:
    H = sp.hessian(kane.kinetic_energy, kane.speeds)
    assert (H - kane.mass_matrix).applyfunc(sp.simplify) == sp.zeros(3, 3)


def test_velocity_terms_are_quadratic_in_speeds(kane) -> None:
    for i in range(3):
        poly = sp.Poly(kane.velocity_terms[i], *kane.speeds)
        assert all(sum(mon) == 2 for mon in poly.monoms())


def test_seed_factorization_reproduces_velocity_terms(kane) -> None:
    C = seed_factorization(kane.velocity_terms, kane.speeds)
    assert (C * sp.Matrix(kane.speeds) - kane.velocity_terms).applyfunc(sp.expand) == \
        sp.zeros(3, 1)
