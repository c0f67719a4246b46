"""`krang replay --noise identify` (replay/noise.py): the process noise from the likelihood
of a log's innovations, on logs of the virtual Krang whose wheel-torque disturbance is
known."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from estimator.ekf import UpdateResults
from estimator.ekf_kernel import SENSOR_DIMS, SENSORS
from estimator.params import TorqueDisturbance
from krang_hw.app.config import KrangConfig
from replay.engine import Replay
from replay.logs import read_log
from replay.noise import identify_noise, score_noise, with_noise
from tests.unit.drive_log import DRIVE_AND_TURN, record, write_log


def _log(tmp_path: Path, dist: TorqueDisturbance, name: str) -> Path:
    rec = record(4.0, DRIVE_AND_TURN, seed=6, disturbance=dist)
    return write_log(tmp_path / name, rec.lines)


def test_an_updates_log_likelihood_is_its_gaussian_density(tmp_path: Path) -> None:
    # against the density written out from each sensor's innovation and its S block
    rec = record(1.0, DRIVE_AND_TURN, seed=2)
    rep = Replay(KrangConfig.default())
    seen: list[tuple[float, float]] = []

    def on_results(r: UpdateResults) -> None:
        for slot, _nis, _ok in r.outcomes():
            res = r[SENSORS[slot]]
            _sign, logdet = np.linalg.slogdet(2 * np.pi * res.S)
            want = -0.5 * (res.y @ np.linalg.solve(res.S, res.y) + logdet)
            seen.append((r.log_likelihood(slot), float(want)))

    rep.on_results = on_results
    rep.run(read_log(write_log(tmp_path / "short.log", rec.lines)))
    assert len(seen) > 1000
    got, want = np.array(seen).T
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-6)


def test_the_alarms_levels_stay_as_the_spreads_move() -> None:
    cfg = KrangConfig.default()
    tn = cfg.ekf_tuning()
    new = with_noise(cfg, {"push_sigma": 4 * tn.push_sigma,
                           "torque_abs_sigma": 0.5 * tn.torque_abs_sigma}).ekf_tuning()
    assert new.push_alarm_gain * new.push_sigma ** 2 == pytest.approx(
        tn.push_alarm_gain * tn.push_sigma ** 2, rel=1e-12)
    assert new.push_alarm_torque_gain * new.torque_abs_sigma == pytest.approx(
        tn.push_alarm_torque_gain * tn.torque_abs_sigma, rel=1e-12)
    assert new.torque_rel_sigma == tn.torque_rel_sigma  # what was not named stays


def test_a_noisier_drive_train_is_identified_as_noisier(tmp_path: Path) -> None:
    # the plant's disturbance 20 times the configured one: the search raises the spread,
    # and the log is likelier and its NIS closer to its band with what it found
    cfg = KrangConfig.default()
    tn = cfg.ekf_tuning()
    loud = TorqueDisturbance(torque_abs_sigma=20 * tn.torque_abs_sigma,
                             torque_rel_sigma=tn.torque_rel_sigma, corr_s=tn.torque_corr_s)
    log = _log(tmp_path, loud, "loud.log")
    fit = identify_noise(lambda: read_log(log), cfg, seconds=None,
                         keys=("torque_abs_sigma",), factor=4.0, rounds=2)
    print(f"\ntorque_abs_sigma {fit.prior_values['torque_abs_sigma']} -> "
          f"{fit.values['torque_abs_sigma']:.4f} N·m; log-likelihood "
          f"{fit.prior_score.loglik:.0f} -> {fit.score.loglik:.0f}; NIS "
          f"{ {k: round(v, 3) for k, v in fit.prior_score.nis.items()} } -> "
          f"{ {k: round(v, 3) for k, v in fit.score.nis.items()} }")
    assert fit.values["torque_abs_sigma"] > 2 * tn.torque_abs_sigma
    assert fit.score.loglik > fit.prior_score.loglik
    assert fit.score.violation <= fit.prior_score.violation
    assert fit.replays == 5


def test_the_configured_noise_is_kept_on_a_plant_that_has_it(tmp_path: Path) -> None:
    # the plant draws the disturbance the filter models: a step up or down by 4 must not
    # be both likelier and as consistent, so the search keeps (about) what it had
    cfg = KrangConfig.default()
    log = _log(tmp_path, TorqueDisturbance.reference(), "ref.log")
    base = score_noise(read_log(log), cfg)
    up = score_noise(read_log(log), with_noise(
        cfg, {"torque_abs_sigma": 4 * cfg.ekf_tuning().torque_abs_sigma}))
    assert math.isfinite(base.loglik) and base.loglik > up.loglik
    assert not up.better_than(base)


def _running_nis(log: Path, window: float) -> tuple[dict, dict[str, np.ndarray]]:
    """(KrangEkf.nis_running() at the log's end, per sensor its updates' (t, NIS capped))."""
    from estimator import ekf_cycle as cyc

    rep = Replay(KrangConfig.loads(f"[estimator]\nnis_average_s = {window}\n"))
    seen: dict[str, list[tuple[float, float]]] = {}

    def on_results(r: UpdateResults) -> None:
        for slot, nis, _ok in r.outcomes():
            capped = min(nis, cyc.NIS_CAP) if math.isfinite(nis) else cyc.NIS_CAP
            seen.setdefault(SENSORS[slot], []).append((rep.t_last, capped))

    rep.on_results = on_results
    rep.run(read_log(log))
    return rep.feed.ekf.nis_running(), {k: np.array(v).T for k, v in seen.items()}


def test_the_running_nis_is_the_replays_mean_then_a_window(tmp_path: Path) -> None:
    # the daemon's health carries each sensor's running NIS (KrangEkf.nis_running): with a
    # window longer than the log it is the mean of every update's NIS (each capped at
    # NIS_CAP), as a replay would compute it; with a 0.2-s window, the last 0.2 s's
    rec = record(2.0, DRIVE_AND_TURN, seed=3)
    log = write_log(tmp_path / "nis.log", rec.lines)
    for window in (100.0, 0.2):
        running, seen = _running_nis(log, window)
        assert set(running) == set(seen)
        for name, v in running.items():
            t, nis = seen[name]
            if window > 10:
                assert v["mean"] == pytest.approx(nis.mean(), rel=1e-9)
                assert v["updates"] == len(nis)
            else:  # an exponential average: mostly the last window's, little of before
                assert v["updates"] == pytest.approx(2 * window / np.median(np.diff(t)),
                                                     rel=0.05)
                w = np.exp(-(t[-1] - t) / window)
                assert v["mean"] == pytest.approx((w * nis).sum() / w.sum(), rel=0.05)
            assert v["band_low"] < SENSOR_DIMS[SENSORS.index(name)] < v["band_high"]
