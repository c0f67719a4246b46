"""Invariants of the numeric model and the plant: energy, Jacobians, equilibrium,
linearization, symmetry."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from estimator.model import RobotParams, WipModel
from estimator.params import DriveTrain
from krang_hw.sim.plant import IX, Plant

REF = RobotParams.reference()


def symmetric_params() -> RobotParams:
    """The reference robot without lateral asymmetry: MX_B = XY_B = XZ_B = 0."""
    return REF.replace(MX_B=0.0, XY_B=0.0, XZ_B=0.0)


def test_energy_conserved_without_torque_or_friction() -> None:
    """Zero current, no friction, from a state that exercises every term (pitch, forward
    and yaw motion); the body falls and swings through the ground plane, which the model
    allows. Measured: |ΔE| ≤ 1.3e-6 J of E = 640 J over 10 s with RK4 at 1 kHz (2e-9
    relative); the bound is 3e-6 J (5e-9 relative)."""
    plant = Plant(REF, DriveTrain.reference(), dt=1e-3, friction=False)
    plant.set_pitch(0.2, phid=0.5)
    plant.state[IX.XD] = 1.0
    plant.state[IX.PSID] = 2.0
    e0 = plant.energy()
    worst = 0.0
    for _ in range(10_000):
        plant.step((0.0, 0.0))
        worst = max(worst, abs(plant.energy() - e0))
    assert abs(e0) > 100.0
    assert worst < 3e-6, f"energy drift {worst:.3e} J"
    assert abs(plant.phi) > 1.0  # it really fell: the test covered large angles


def test_friction_only_dissipates() -> None:
    plant = Plant(REF, DriveTrain.reference(), dt=1e-3, friction=True)
    plant.set_pitch(0.1, phid=0.3)
    plant.state[IX.XD] = 1.0
    plant.state[IX.PSID] = 1.0
    e = plant.energy()
    for _ in range(2000):
        plant.step((0.0, 0.0))
        e_new = plant.energy()
        assert e_new <= e + 1e-9
        e = e_new


def test_power_balance_with_torque() -> None:
    """dE/dt = τ_L (θ̇_L + φ̇) + τ_R (θ̇_R + φ̇): the motors do work on the wheels' rate
    relative to the body, and nothing else does (no friction)."""
    m = WipModel(REF)
    rng = np.random.default_rng(3)
    for _ in range(20):
        q = REF.kappa + rng.normal(0, 0.3)
        qd = rng.normal(0, 1, 3)
        tau = rng.normal(0, 20, 2)
        qdd = m.accelerations(q, qd, tau)
        A = m.mass_matrix(q)
        h = 1e-6
        dA = (m.mass_matrix(q - h * qd[2]) - m.mass_matrix(q + h * qd[2])) / (2 * h)  # q̇ = -φ̇
        dT = qd @ A @ qdd + 0.5 * qd @ dA @ qd
        dV = (m.potential_energy(q - h * qd[2]) - m.potential_energy(q + h * qd[2])) / (2 * h)
        rel_l = qd[0] / REF.R - REF.L * qd[1] / (2 * REF.R) + qd[2]
        rel_r = qd[0] / REF.R + REF.L * qd[1] / (2 * REF.R) + qd[2]
        assert dT + dV == pytest.approx(tau[0] * rel_l + tau[1] * rel_r, rel=1e-6, abs=1e-6)


finite = st.floats(-3.0, 3.0, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(phi=st.floats(-1.2, 1.2), xd=finite, psid=finite, phid=finite,
       tl=st.floats(-60, 60), tr=st.floats(-60, 60))
def test_analytic_jacobians_match_finite_differences(phi, xd, psid, phid, tl, tr) -> None:
    m = WipModel(REF)
    s = np.array([0.3, -0.2, phi, xd, psid, phid])
    tau = np.array([tl, tr])
    jac = m.jacobians(s, tau)
    F_fd = np.zeros((6, 6))
    G_fd = np.zeros((6, 2))
    for i in range(6):
        h = 1e-6
        e = np.zeros(6)
        e[i] = h
        F_fd[:, i] = (m.dynamics(s + e, tau) - m.dynamics(s - e, tau)) / (2 * h)
    for i in range(2):
        h = 1e-4
        e = np.zeros(2)
        e[i] = h
        G_fd[:, i] = (m.dynamics(s, tau + e) - m.dynamics(s, tau - e)) / (2 * h)
    np.testing.assert_allclose(jac.F, F_fd, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(jac.G, G_fd, rtol=1e-6, atol=1e-9)


def test_upright_is_an_equilibrium() -> None:
    m = WipModel(REF)
    np.testing.assert_allclose(m.accelerations(REF.kappa, np.zeros(3), np.zeros(2)), 0.0,
                               atol=1e-12)
    assert m.gravity_forces(REF.kappa) == pytest.approx([0.0, 0.0, 0.0], abs=1e-12)
    # and it is the only one near upright: tipped, gravity pulls further (φ > 0 → φ̈ > 0)
    assert m.dynamics(np.array([0, 0, 0.01, 0, 0, 0]), np.zeros(2))[5] > 0


def textbook_pitch_pole(p: RobotParams) -> float:
    """Unstable pole of the planar wheeled pendulum from its Lagrangian written directly:
    T = ½ M ẋ² - m d cos φ ẋ φ̇ + ½ J φ̇², V = m g d cos φ, with M = m_B + 2 m_w +
    2 YY_w/R² (wheels rolling), J = XX_B + m_B d² (pitch inertia about the axle)."""
    d = p.com_distance
    M = p.m_B + 2 * p.m_w + 2 * p.YY_w / p.R**2
    J = p.XX_B + p.m_B * d**2
    md = p.m_B * d
    return math.sqrt(md * p.g * M / (M * J - md**2))


def test_unstable_pitch_pole_matches_textbook() -> None:
    p = symmetric_params()
    F = WipModel(p).jacobians(np.zeros(6), np.zeros(2)).F
    eig = np.linalg.eigvals(F)
    lam = max(eig.real)
    assert lam == pytest.approx(textbook_pitch_pole(p), rel=1e-10)
    assert lam == pytest.approx(5.9, abs=0.1)  # about 1 s⁻¹ of doubling time / 6


def test_pitch_pole_of_full_model_matches_simulated_growth() -> None:
    """With the reference robot's asymmetry, the pole from the analytic Jacobian equals the
    growth rate of a small tilt in the nonlinear RK4 plant."""
    lam = max(np.linalg.eigvals(WipModel(REF).jacobians(np.zeros(6), np.zeros(2)).F).real)
    plant = Plant(REF, DriveTrain.reference(), dt=1e-4, friction=False)
    # start on the unstable eigenvector so the stable mode does not pollute the estimate
    F = WipModel(REF).jacobians(np.zeros(6), np.zeros(2)).F
    w, V = np.linalg.eig(F)
    v = np.real(V[:, np.argmax(w.real)])
    v = v / v[2] * 1e-6
    plant.set_pitch(v[2], phid=v[5])
    plant.state[IX.XD], plant.state[IX.PSID] = v[3], v[4]
    for _ in range(5000):  # 0.5 s
        plant.step((0.0, 0.0))
    growth = math.log(plant.phi / v[2]) / 0.5
    assert growth == pytest.approx(lam, rel=1e-3)


@settings(max_examples=40, deadline=None)
@given(phi=st.floats(-1.0, 1.0), xd=finite, phid=finite, t=st.floats(-50, 50))
def test_no_yaw_coupling_for_a_symmetric_body(phi, xd, phid, t) -> None:
    """MX_B = XY_B = XZ_B = 0 and ψ̇ = 0: equal torques never yaw, and the planar and yaw
    dynamics decouple in the linearization."""
    m = WipModel(symmetric_params())
    s = np.array([0.0, 0.0, phi, xd, 0.0, phid])
    tau = np.array([t, t])
    assert m.dynamics(s, tau)[4] == pytest.approx(0.0, abs=1e-10)
    F = m.jacobians(s, tau).F
    np.testing.assert_allclose(F[4, [2, 3, 5]], 0.0, atol=1e-10)  # ψ̈ vs planar states
    np.testing.assert_allclose(F[[3, 5], 4], 0.0, atol=1e-10)  # planar accels vs ψ̇


def test_left_right_mirror_symmetry() -> None:
    """Swapping τ_L and τ_R on a symmetric robot flips the yaw motion and nothing else."""
    m = WipModel(symmetric_params())
    rng = np.random.default_rng(5)
    for _ in range(10):
        s = np.array([0, 0, rng.normal(0, 0.3), rng.normal(), rng.normal(), rng.normal()])
        tau = rng.normal(0, 20, 2)
        mirrored = s * np.array([1, -1, 1, 1, -1, 1])
        a = m.dynamics(s, tau)
        b = m.dynamics(mirrored, tau[::-1])
        np.testing.assert_allclose(b, a * np.array([1, -1, 1, 1, -1, 1]), atol=1e-10)


def test_coriolis_matrix_consistent_with_velocity_terms() -> None:
    m = WipModel(REF)
    rng = np.random.default_rng(1)
    for _ in range(10):
        q = rng.uniform(-1, 1)
        qd = rng.normal(0, 2, 3)
        np.testing.assert_allclose(m.coriolis_matrix(q, qd) @ qd, m.velocity_terms(q, qd),
                                   rtol=1e-12, atol=1e-12)


def test_phi_conversions() -> None:
    assert REF.kappa == pytest.approx(math.atan2(17.642, 57.031))
    assert REF.kappa == pytest.approx(0.30, abs=2e-3)
    assert REF.com_distance == pytest.approx(0.45, abs=1e-3)
    assert REF.phi_from_q_imu(REF.q_imu_from_phi(0.123)) == pytest.approx(0.123)
