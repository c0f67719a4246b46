"""The compiled plant step (krang_hw/sim/plant_kernel.py) against the NumPy RK4 it replaced,
written here from the model's public functions as the oracle: the same bits over 1,000
steps with two pushes (one of them off the body's axis), friction and the random torque
disturbance (with its part common to both wheels, and without it), so the Monte Carlo
results recorded before the change still hold."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from estimator.params import DriveTrain, RobotParams, TorqueDisturbance
from krang_hw.sim.plant import IX, Plant, Push

PUSHES = (Push(0.2, 0.3, (60.0, 10.0, 5.0)), Push(0.35, 0.3, (-20.0, 30.0, 0.0),
                                                  (0.1, 0.5, -0.05)))


def oracle_deriv(p: Plant, t: float, s: np.ndarray, i: np.ndarray, u: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    m, prm, d = p.model, p.params, p.disturbance
    q = float(s[IX.Q_IMU])
    xd, psid, phid = float(s[IX.XD]), float(s[IX.PSID]), float(s[IX.PHID])
    rel_l, rel_r = m.wheel_rates(xd, psid, phid)
    m_l, m_r = i[0] * p.torque_per_amp, i[1] * p.torque_per_amp
    tau = np.array([m_l - p.friction * rel_l, m_r - p.friction * rel_r])
    if d is not None:
        tau[0] += (d.torque_abs_sigma + d.torque_rel_sigma * abs(m_l)) * u[0]
        tau[1] += (d.torque_abs_sigma + d.torque_rel_sigma * abs(m_r)) * u[1]
        if d.torque_common_sigma:
            tau += d.torque_common_sigma * np.array([m_l, m_r]) * u[2]
    q_ext = None
    for push in p.pushes:
        if push.active(t):
            f = m.external_force(q, np.array(push.point_body), np.array(push.force_0))
            q_ext = f if q_ext is None else q_ext + f
    qdd = m.accelerations(q, s[IX.XD:], tau, q_ext)
    ds = np.empty(10)
    psi = float(s[IX.PSI])
    ds[IX.X0], ds[IX.Y0], ds[IX.PSI] = xd * math.cos(psi), xd * math.sin(psi), psid
    ds[IX.TH_L] = xd / prm.R - prm.L * psid / (2 * prm.R)
    ds[IX.TH_R] = xd / prm.R + prm.L * psid / (2 * prm.R)
    ds[IX.Q_IMU], ds[IX.X], ds[IX.XD:] = -phid, xd, qdd
    return ds, qdd, tau


@pytest.mark.parametrize("common", [True, False])
def test_the_compiled_step_is_the_numpy_rk4_bit_for_bit(common: bool) -> None:
    rp, dt = RobotParams.reference(), DriveTrain.reference()
    dist = TorqueDisturbance.reference()
    assert dist.torque_common_sigma > 0.0
    if not common:  # two draws a step, as every plant had before the common part
        dist = replace(dist, torque_common_sigma=0.0)
    fast = Plant(rp, dt, pushes=PUSHES, disturbance=dist, rng=np.random.default_rng(1))
    ref = Plant(rp, dt, pushes=PUSHES, disturbance=dist, rng=np.random.default_rng(1))
    for p in (fast, ref):
        p.set_pitch(0.02, 0.1)
    currents = np.random.default_rng(5).normal(0.0, 5.0, (1000, 2))
    u = ref._u
    a = math.exp(-ref.dt / dist.corr_s)
    for i in currents:
        fast.step(i)
        h, t, s = ref.dt, ref.t, ref.state
        k1 = oracle_deriv(ref, t, s, i, u)[0]
        k2 = oracle_deriv(ref, t + h / 2, s + h / 2 * k1, i, u)[0]
        k3 = oracle_deriv(ref, t + h / 2, s + h / 2 * k2, i, u)[0]
        k4 = oracle_deriv(ref, t + h, s + h * k3, i, u)[0]
        ref.state = s + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        ref.t = t + h
        u = a * u + math.sqrt(1.0 - a * a) * ref._rng.standard_normal(3 if common else 2)
        _, qdd, tau = oracle_deriv(ref, ref.t, ref.state, i, u)
        assert np.array_equal(fast.state, ref.state)
        assert np.array_equal(fast.last_qdd, qdd) and np.array_equal(fast.last_tau, tau)
    assert fast.t == ref.t
    assert abs(fast.phi) > 0.01  # it moved: the pushes and currents acted
