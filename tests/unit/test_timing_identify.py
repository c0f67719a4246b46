"""`krang replay --timing identify` (replay/timing.py) on logs of the virtual Krang with real
bus timing: frames 0.15 / 0.3 ms late (left / right drive) plus 0–0.2 ms, queued by CAN-ID
priority, 20 µs of stamp jitter. The identified timing must never make the replay worse
than the configured one: a spread identified too small gates the encoder."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from estimator.ekf import FlyingInit
from krang_hw.app.bus_recorder import BusTiming
from krang_hw.app.config import KrangConfig
from krang_hw.sim.scenarios import Profile
from replay.engine import Replay
from replay.logs import read_log
from replay.timing import identify_timing, with_timing
from tests.unit.drive_log import record, write_log

TIMING = BusTiming(ready_spread_s=2e-4)


def _gated(log: Path, cfg: KrangConfig) -> dict[str, float]:
    rep = Replay(cfg, start="flying")
    rep.run(read_log(log))
    s = rep.summary()["sensors"]
    return {n: s[n]["gated_fraction"] for n in ("encoder_left", "encoder_right")}


def test_slow_wheels_learn_a_spread_that_does_not_gate_them(tmp_path: Path) -> None:
    # 0.3 m/s: the wheels turn at ~1 rad/s, where the quantization makes most of an
    # innovation and the samples are weighted down by (ω/2 rad/s)⁴. The regression an
    # earlier rule used gave its 20 µs floor here, and the replay then gated the right
    # encoder in 22-29% of its updates.
    rec = record(4.0, Profile(accel=((0.2, 1.0, 0.3),), yaw_rate=((1.0, 10.0, 0.2),)),
                 seed=3, timing=TIMING)
    log = write_log(tmp_path / "slow.log", rec.lines)
    cfg = KrangConfig.default()
    fit = identify_timing(read_log(log), cfg)
    configured = tuple(cfg.ekf_tuning().encoder_time_sigma_s)
    print(f"\nidentified σ_t {[round(s * 1e6) for s in fit.sigma_s]} µs, configured "
          f"{[round(s * 1e6) for s in configured]} µs; latency "
          f"{[round(v * 1e6) for v in fit.latency_s]} µs")
    assert fit.sigma_s != configured  # learned from the slow wheels too
    lo, hi = cfg.ekf_tuning().encoder_time_sigma_range_s
    assert all(lo <= s <= hi for s in fit.sigma_s)
    gated = _gated(log, with_timing(cfg, fit))
    assert max(gated.values()) < 0.01, gated


def test_turning_wheels_learn_a_spread_in_range_and_the_replay_stays_ungated(
        tmp_path: Path) -> None:
    rec = record(6.0, Profile(accel=((0.2, 1.5, 1.2),), yaw_rate=((1.0, 10.0, 1.0),)),
                 seed=4, timing=TIMING)
    log = write_log(tmp_path / "turn.log", rec.lines)
    cfg = KrangConfig.default()
    tn = cfg.ekf_tuning()
    fit = identify_timing(read_log(log), cfg)
    lo, hi = tn.encoder_time_sigma_range_s
    print(f"\nidentified σ_t {[round(s * 1e6) for s in fit.sigma_s]} µs on "
          f"{fit.samples} updates")
    assert fit.sigma_s != tuple(tn.encoder_time_sigma_s)  # learned, not the default
    assert all(lo <= s <= hi for s in fit.sigma_s)
    assert all(0.0 <= v <= 2e-3 for v in fit.latency_s)
    gated = _gated(log, with_timing(cfg, fit))
    assert max(gated.values()) < 0.01, gated


@pytest.mark.parametrize("scheduled", [False, True])
def test_a_wheel_too_slow_to_learn_from_takes_the_other_drives_spread(
        tmp_path: Path, scheduled: bool) -> None:
    # the inner wheel of a tight turn rolls at about 0.1 rad/s relative to the body, under
    # what the spread is learned from; with the DMU at 200 Hz its pair delays every fifth
    # drive frame by 0.26 ms on the documented bus. Dated by their stamps, that is a spread
    # of about 0.1 ms that the outer wheel learns; kept at the configured 20 µs, the inner
    # wheel's encoder was gated in 3.5% of its updates once a shove spun it up
    # (bench_real_bus flying_shove@200, seed 1). Dated on their drives' schedules
    # (frame_schedule), the queued frames are at their slots, and both learn a few µs
    rec = record(4.0, Profile(accel=((0.2, 1.2, 0.5),), yaw_rate=((1.0, 10.0, 0.6),)),
                 seed=5, imu_rate_hz=200.0, timing=BusTiming())
    cfg = KrangConfig.loads(f"[estimator]\nframe_schedule = {str(scheduled).lower()}\n")
    rep = Replay(cfg, start="flying")
    rep.run(read_log(write_log(tmp_path / "tight.log", rec.lines)), t_from=2.0)  # in the turn
    left, right = rep.feed.ekf.encoder_time_sigma()
    print(f"\nσ_t left {left}, right {right}")
    assert left is not None and right is not None
    if scheduled:
        assert right < 1e-5
    else:
        assert right > 5e-5  # the bus's, not the 20 µs prior
    assert abs(left - right) < 0.3 * right


def _queued_window(every: int, phase: int, seed: int, right_lost: int = -1) -> tuple[
        FlyingInit, np.ndarray]:
    """20 ms of 1 kHz position frames of both drives, every ``every``-th 0.26 ms late
    behind the DMU's pair, 20 µs of stamp jitter (the right drive losing frame
    ``right_lost``): the window and the frames' delays."""
    rng = np.random.default_rng(seed)
    k = np.arange(21)
    delay = np.where(k % every == phase, 2.6e-4, 0.0) + rng.normal(0.0, 2e-5, k.size)
    init = FlyingInit()
    for i in k:
        init.add_wheel(0, 1.0 + 1e-3 * i + delay[i], 0.0)
        if i != right_lost:
            init.add_wheel(1, 1.0 + 1e-3 * i + delay[i], 0.0)
    return init, delay


def test_a_flying_start_reads_the_timing_spread_from_the_stamps() -> None:
    # every fifth frame queued behind a 200 Hz DMU pair: the stamps alone say σ_t, no
    # wheel needs to turn; the right drive lost a frame, an interval that is not timing
    init, delay = _queued_window(5, 2, 1, right_lost=7)
    left, right = init.timing_spreads()
    d = np.diff(delay)  # the interval farthest from the mean left out
    expected = float(np.std(np.delete(d, np.argmax(np.abs(d - d.mean())))) / np.sqrt(2.0))
    assert left == pytest.approx(expected, rel=1e-9)
    assert 7e-5 < left < 1.5e-4  # the bus's ~0.1 ms, not the 20 µs of the prior
    assert right is not None and 7e-5 < right < 1.5e-4
    # on the frames' schedules a queued frame goes to its slot: the stamps' own jitter is the
    # spread (robust: the intervals' median absolute deviation), not the queue's
    r_left, r_right = init.timing_spreads(robust=True)
    assert r_left is not None and 1e-5 < r_left < 3e-5
    assert r_right is not None and 1e-5 < r_right < 3e-5
    few = FlyingInit()
    for i in range(5):
        few.add_wheel(0, 1e-3 * i, 0.0)
    assert few.timing_spreads()[0] is None
    seven = FlyingInit()  # 7 intervals: still too few, the farthest left out or not
    for i in range(8):
        seven.add_wheel(0, 1e-3 * i + delay[i], 0.0)
    assert seven.timing_spreads()[0] is None


def test_every_other_frame_queued_is_no_spread_on_the_schedules() -> None:
    # the DMU at 500 Hz: every other 1 kHz position frame queues 0.26 ms behind its pair.
    # Half the one-frame intervals move, and their median deviation with them (the old
    # robust spread: 0.28 ms); no two-frame interval does, so on the schedules the spread
    # is the stamps' 20 µs jitter. The stamps' own spread (a frame dated by its stamp) is
    # the queue's
    init, delay = _queued_window(2, 1, 2)
    d = np.diff(delay)
    one_frame = 1.4826 * float(np.median(np.abs(d - np.median(d)))) / np.sqrt(2.0)
    assert one_frame > 1e-4  # what the spread was before it took the least over k
    r_left, r_right = init.timing_spreads(robust=True)
    assert r_left is not None and 5e-6 < r_left < 3e-5
    assert r_right == r_left
    left, _ = init.timing_spreads()
    assert left is not None and left > 1e-4


def test_a_step_of_the_latency_in_the_window_is_no_spread() -> None:
    """The DMU starts streaming in the window's last millisecond: from then on its pair goes
    first, and each drive frame is 0.27 ms later. One interval holds that step, a change of
    latency (δ's), not a spread: the prior is the stamps' 12 µs, not 45."""
    rng = np.random.default_rng(3)
    k = np.arange(21)
    jitter = rng.uniform(-2e-5, 2e-5, k.size)  # ±20 µs: σ 11.5 µs
    init = FlyingInit()
    for i in k:
        init.add_wheel(0, 1.0 + 1e-3 * i + jitter[i] + (2.7e-4 if i == 20 else 0.0), 0.0)
        init.add_wheel(1, 1.0 + 1e-3 * i + jitter[i], 0.0)
    left, right = init.timing_spreads()
    assert left is not None and right is not None
    assert 6e-6 < left < 2e-5 and 6e-6 < right < 2e-5


@pytest.mark.parametrize("falls", [False, True])
def test_on_a_schedule_the_learned_spread_only_falls(falls: bool) -> None:
    # the learner's rule itself (ekf_cycle._adapt_timing) on the EKF's own arrays: samples
    # of a wheel at 5 rad/s whose innovations say 20 µs, then 0.5 µs. Learning both ways it
    # rises, then falls; on a fitted schedule (encoder_times_on_schedule) it only falls
    import math

    from estimator import ekf_cycle as cyc
    from estimator import ekf_kernel as kern
    from estimator.ekf import EkfTuning, KrangEkf
    from estimator.params import ImuParams, RobotParams

    ekf = KrangEkf(RobotParams.reference(), ImuParams.reference(),
                   EkfTuning(encoder_times_on_schedule=falls, encoder_time_adapt_s=0.1))
    tc, cc, fs = ekf._tc, ekf._cc, ekf._fs
    out = np.zeros(kern.OUT_SIZE)
    off = cyc.SENSOR_OFFSETS[cyc.ENC_L]
    w, start = 5.0, math.sqrt(tc[kern.VAR_ENC_TIME])
    out[kern.OUT_W] = w
    spreads = []
    t = 0.0
    for sigma_t in (20e-6,) * 300 + (0.5e-6,) * 3000:
        own = tc[kern.VAR_ENC] + w * w * tc[kern.VAR_ENC_TIME]
        out[kern.OUT_S + off * kern.N_SENSOR_ROWS + off] = own
        # an innovation of exactly the size that spread gives
        out[kern.OUT_Y + off] = math.sqrt(tc[kern.VAR_ENC] + (w * sigma_t) ** 2)
        t += 1e-3
        cyc._adapt_timing(tc, cc, fs, out, t, 0)
        spreads.append(math.sqrt(tc[kern.VAR_ENC_TIME]))
    s = np.array(spreads)
    assert s[-1] < start  # the 0.5-µs samples take it down either way
    if falls:
        assert np.all(np.diff(s) <= 0.0) and s.max() <= start
    else:
        assert s.max() > 2.0 * start
