"""Wheel slip (estimator robustness, item 5): one wheel loses traction for 0.3 s — its
encoder runs 30% fast — in a log of the virtual Krang driving at about 1.5 m/s and
turning. The EKF sees it, leaves that encoder out while it lasts, and neither φ nor x
follow the spinning wheel."""

from __future__ import annotations

import math

import numpy as np
import pytest

from krang_hw.app.bus_recorder import Slip
from krang_hw.app.config import KrangConfig
from krang_hw.sim.scenarios import Profile
from replay.engine import Replay
from replay.logs import read_log
from tests.unit.drive_log import DRIVE_AND_TURN, T0, record, truth_at, write_log

SLIP_T, SLIP_S, SLIP_GAIN = 3.0, 0.3, 0.3


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory
         ) -> dict[str, tuple[Replay, np.ndarray, np.ndarray]]:
    """The same drive twice (seed 3), once with the left wheel slipping; replayed from 2 s."""
    d = tmp_path_factory.mktemp("slip")
    res = {}
    for name in ("clean", "slip"):
        slip = Slip(SLIP_T, SLIP_S, SLIP_GAIN, "left") if name == "slip" else None
        lines, truth = record(5.0, DRIVE_AND_TURN, seed=3, slip=slip)
        log = write_log(d / f"{name}.log", lines)
        rep = Replay(KrangConfig.default(), start="flying")
        rows = []
        rep.run(read_log(log), t_from=2.0, on_row=rows.append)
        t = np.array([r.t_frame for r in rows])
        est = np.array([r.state for r in rows])
        res[name] = (rep, t, est - truth_at(truth, t))
    return res


def test_the_slip_is_detected_once_on_the_slipping_wheel(runs: dict) -> None:
    rep = runs["slip"][0]
    assert rep.feed.ekf.slips == {"encoder_left": 1, "encoder_right": 0}
    assert runs["clean"][0].feed.ekf.slips == {"encoder_left": 0, "encoder_right": 0}
    assert not rep.feed.ekf.slipping  # over by the end, the encoder rejoined


def test_phi_and_x_do_not_follow_the_spinning_wheel(runs: dict) -> None:
    _, t, err = runs["slip"]
    _, t_c, err_c = runs["clean"]
    during = (t - T0 >= SLIP_T) & (t - T0 < SLIP_T + SLIP_S + 0.2)
    after = t - T0 >= SLIP_T + SLIP_S + 0.2
    phi_rmse = math.degrees(float(np.sqrt(np.mean(err[during, 2] ** 2))))
    during_c = (t_c - T0 >= SLIP_T) & (t_c - T0 < SLIP_T + SLIP_S + 0.2)
    phi_rmse_clean = math.degrees(float(np.sqrt(np.mean(err_c[during_c, 2] ** 2))))
    assert phi_rmse < phi_rmse_clean + 0.01, (phi_rmse, phi_rmse_clean)
    # the wheel gained 0.3 x 0.3 s x ~6 rad/s ≈ 0.5 rad ≈ 0.13 m: x must not take it
    x0 = err[0, 0]
    assert np.max(np.abs(err[during | after, 0] - x0)) < 0.01
    assert np.max(np.abs(err[after, 3])) < 0.02  # ẋ within 2 cm/s once it rejoined


# the inner wheel of a tight turn (about 0.18 m/s at 0.6 rad/s: its contact point rolls at
# 2.5 cm/s, 0.1 rad/s) slipping: its encoder gains 40% of that, 0.04 rad/s. With the end
# points of the slip's innovations under a 0.05 rad/s threshold, the slip ended while it went
# on, restarted and ended again 9 times, and each restart let a few slipping samples into ψ,
# which no other sensor takes out again: 16 σ off at the end
TIGHT_TURN = Profile(accel=((0.2, 1.2, 0.5),), yaw_rate=((1.0, 10.0, 0.6),))


def test_a_slow_slip_is_one_slip_and_x_psi_stay_consistent(tmp_path) -> None:
    lines, truth = record(5.0, TIGHT_TURN, seed=5, slip=Slip(3.0, 0.4, 0.4, "left"))
    rep = Replay(KrangConfig.default(), start="flying")
    rows = []
    rep.run(read_log(write_log(tmp_path / "slow.log", lines)), t_from=2.0, on_row=rows.append)
    t = np.array([r.t_frame for r in rows])
    err = np.array([r.state for r in rows]) - truth_at(truth, t)
    assert rep.feed.ekf.slips == {"encoder_left": 1, "encoder_right": 0}
    assert not rep.feed.ekf.slipping
    # x and ψ (relative to where the filter started) within 3 σ at the end: the filter
    # says what it knows
    e = err[-1, :2] - err[0, :2]
    sigma = np.sqrt(np.diag(rep.feed.ekf.P)[:2])
    assert np.all(np.abs(e) < 3.0 * sigma), (e, sigma)


@pytest.mark.parametrize("growth", [0.0, 1e-3])
def test_a_steady_gated_innovation_is_no_slip(growth: float) -> None:
    # the detector's rule itself (ekf_cycle._slip_detector) on the EKF's own arrays: the
    # left encoder gated ahead of the model SLIP_STREAK times in a row while the right is
    # accepted and no push alarm is up. An innovation that stays (0.45 mrad: the state a
    # shove left off, bench_real_bus flying_shove@200) is no slip, the lockout recovery's;
    # one that runs away (1 mrad over the streak: a wheel spinning) is
    from estimator import ekf_cycle as cyc
    from estimator import ekf_kernel as kern
    from estimator.ekf import KrangEkf
    from estimator.params import ImuParams, RobotParams

    ekf = KrangEkf(RobotParams.reference(), ImuParams.reference())
    fs, ist, outs = ekf._fs, ekf._is, ekf._outs
    right = cyc.ENC_R
    outs[right, kern.OUT_ACCEPTED + right] = 1.0
    grow_min = cyc.SLIP_GROWTH_SIGMAS * ekf.tuning.encoder_sigma
    t = 1.0
    for k in range(cyc.SLIP_STREAK):
        t += 1e-3
        fs[cyc.FS_LAST_OUT_T + right] = t
        y = 4.5e-4 + growth * k / (cyc.SLIP_STREAK - 1)
        cyc._slip_detector(fs, ist, outs, t, 0, False, True, y, grow_min)
    assert ist[cyc.IS_SLIPS] == (1 if growth else 0)
