"""The reference LQR balances the plant through every scenario of the library."""

from __future__ import annotations

import math

import numpy as np
import pytest

from estimator.model import RobotParams, WipModel
from estimator.params import DriveTrain
from krang_hw.sim.control import LqrController, Reference
from krang_hw.sim.scenarios import SCENARIOS, Profile, run_closed_loop

REF = RobotParams.reference()


def test_lqr_stabilizes_the_linearization() -> None:
    c = LqrController(WipModel(REF), DriveTrain.reference())
    assert max(c.closed_loop_poles().real) < -0.5
    assert max(np.linalg.eigvals(c.lin.F).real) > 5.0  # and the open loop is unstable


def test_feedforward_is_a_steady_state_of_the_linear_model() -> None:
    """At constant acceleration the flat reference has φ̈ = 0 and ẍ = a exactly."""
    c = LqrController(WipModel(REF), DriveTrain.reference())
    s_ref, tau = c.feedforward(Reference(accel=1.5))
    sdot = c.lin.F @ s_ref + c.lin.G @ tau
    assert sdot[3] == pytest.approx(1.5, rel=1e-9)
    assert sdot[5] == pytest.approx(0.0, abs=1e-9)
    assert s_ref[2] < 0  # accelerating forward leans the centre of mass forward (φ < 0)


def test_profile_derivatives_are_consistent() -> None:
    p = SCENARIOS["accel_brake"].profile
    h = 1e-5
    for t in np.linspace(0.9, 6.0, 60):
        _v, _, a, j, _sn = p(t)
        assert (p(t + h)[0] - p(t - h)[0]) / (2 * h) == pytest.approx(a, abs=1e-4)
        assert (p(t + h)[2] - p(t - h)[2]) / (2 * h) == pytest.approx(j, abs=1e-3)
    assert max(p(t)[2] for t in np.linspace(0, 8, 801)) == pytest.approx(2.0)
    assert max(p(t)[0] for t in np.linspace(0, 8, 801)) == pytest.approx(2.0, rel=1e-6)
    assert Profile()(1.0) == (0.0, 0.0, 0.0, 0.0, 0.0)


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_scenario_balances_and_tracks(name: str) -> None:
    sc = SCENARIOS[name]
    log = run_closed_loop(sc).arrays()
    truth, ref, cur = log["truth"], log["ref"], log["currents"]
    assert np.all(np.isfinite(truth))
    assert np.abs(truth[:, 2]).max() < math.radians(25)  # never close to falling
    assert np.abs(cur).max() <= 49.0
    err = truth - ref
    tail = slice(-500, None)  # the last 0.5 s
    assert np.abs(err[tail, 2]).max() < math.radians(0.5)
    assert np.abs(err[tail, 3]).max() < 0.1
    assert np.abs(err[tail, 4]).max() < 0.1
    if name == "accel_brake":
        assert truth[:, 3].max() > 1.9 and abs(truth[-1, 3]) < 0.05
    if name == "spin":
        assert truth[:, 4].max() == pytest.approx(1.5, abs=0.15)
    if name == "circle":
        assert truth[:, 3].max() == pytest.approx(1.0, abs=0.25)
    if name == "recover_tilt":
        assert truth[0, 2] == pytest.approx(math.radians(5))
        assert abs(truth[-1, 2]) < math.radians(0.2)


def test_runs_are_deterministic() -> None:
    sc = SCENARIOS["recover_tilt"]
    a = run_closed_loop(sc, seed=4, duration=0.5).arrays()
    b = run_closed_loop(sc, seed=4, duration=0.5).arrays()
    assert all(np.array_equal(a[k], b[k]) for k in a)
