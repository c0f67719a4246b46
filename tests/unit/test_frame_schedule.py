"""The sensors' frames dated on their devices' fitted schedules (krang_hw.app.frame_schedule)."""

from __future__ import annotations

import numpy as np
import pytest

from krang_hw.app.frame_clock import FrameClock
from krang_hw.app.frame_schedule import LOCK, RELOCK, TRUST, FrameSchedule

T0 = 1_765_036_413.842812  # s: a host's wall-clock stamp, where a double resolves 0.24 µs
ID = 0x2E3


def _stamps(n: int, period: float = 1e-3, jitter: float = 20e-6, seed: int = 0,
            latency: float = 4e-4) -> tuple[np.ndarray, np.ndarray]:
    """(sampling instants, stamps) of a device on its own clock, stamped with white jitter."""
    rng = np.random.default_rng(seed)
    sample = T0 + period * np.arange(n)
    return sample, sample + latency + rng.normal(0.0, jitter, n)


def _run(s: FrameSchedule, stamps: np.ndarray, cid: int = ID) -> np.ndarray:
    return np.array([s.time(float(t), cid) for t in stamps])


def test_the_jitter_of_the_stamps_goes_and_the_latency_stays() -> None:
    sample, stamps = _stamps(20_000)
    s = FrameSchedule([ID])
    out = _run(s, stamps)
    late = out[2000:] - sample[2000:]  # each frame's time minus its sampling instant
    assert np.std(stamps[2000:] - sample[2000:]) == pytest.approx(20e-6, rel=0.05)
    assert np.std(late) < 2e-6  # the fit's error: about 20 µs √(4 / 1000)
    assert np.mean(late) == pytest.approx(4e-4, abs=2e-6)  # the latency is the EKF's to take
    period, jitter, fitted = s.summary()[ID]
    # on the fit's own origin: on the stamps themselves the corrections rounded away, and
    # the period came out 43 ppm long
    assert period == pytest.approx(1e-3, rel=5e-6)
    assert jitter == pytest.approx(20e-6, rel=0.05)
    assert fitted == 20_000 - LOCK
    assert s.outliers == 0 and s.relocks == 0
    # what the daemon's health and the replay's summary publish: the same numbers, by name
    assert s.report() == {"ids": {f"0x{ID:03X}": {"period_s": period, "stamp_jitter_s": jitter,
                                                   "frames": fitted}},
                          "outliers": 0, "relocks": 0}


def test_the_period_is_measured_not_assumed() -> None:
    sample, stamps = _stamps(3000, period=5e-3, seed=1)  # the DMU at 200 Hz
    s = FrameSchedule([0x40])
    out = _run(s, stamps, 0x40)
    assert s.summary()[0x40][0] == pytest.approx(5e-3, rel=1e-5)
    assert np.std(out[1000:] - sample[1000:]) < 3e-6


def test_a_frame_that_queued_behind_others_is_dated_by_its_slot() -> None:
    """Every fifth frame 0.26 ms late (queued behind the DMU's pair at 200 Hz): dated where
    its slot is, and the fit not moved by it."""
    sample, stamps = _stamps(10_000, seed=2)
    stamps[::5] += 2.6e-4
    s = FrameSchedule([ID])
    out = _run(s, stamps)
    late = out[1000:] - sample[1000:]
    assert np.max(np.abs(late - 4e-4)) < 1e-5
    assert s.outliers >= (10_000 - TRUST) // 5 - 10  # judged once the fit has TRUST frames
    assert s.relocks == 0


@pytest.mark.parametrize("start", [0, 1])
def test_every_other_frame_queued_does_not_halve_the_period(start: int) -> None:
    """A 1-kHz drive behind a 500-Hz DMU: every other frame queued 0.26 ms behind the DMU's
    pair, so the first intervals alternate 1.26 / 0.74 ms and their median is one or the
    other (a flying start at 500 Hz locked on 0.75 ms and gated 89 % of the encoders).
    The schedule is the devices' 1 ms, and every frame lands on its own slot."""
    sample, stamps = _stamps(4000, seed=5)
    stamps[start::2] += 2.6e-4
    s = FrameSchedule([ID])
    out = _run(s, stamps)
    assert s.summary()[ID][0] == pytest.approx(1e-3, rel=1e-5)
    late = out - sample
    # the line halfway between the two (the mean latency is the EKF's to take), within
    # 0.05 ms of it while the fit is young, 10 µs once it has 1000 frames
    assert np.max(np.abs(late[LOCK:] - np.mean(late[1000:]))) < 5e-5
    assert np.max(np.abs(late[1000:] - np.mean(late[1000:]))) < 1e-5
    assert s.relocks == 0
    assert np.all(np.diff(out[LOCK - 1:]) > 0.9e-3)  # once locked: one frame a slot


def test_a_young_schedule_is_not_moved_by_the_queued_frames() -> None:
    """A 1-kHz drive behind a 200-Hz DMU from its first stamp: every fifth frame queued
    0.26 ms. Its first 100 frames on the schedule, while the fit is young, within 40 µs of
    the sampling grid (20 phases and jitters of 20 µs; taken into the lock's and the young
    fit's lines the queued frames put them up to 108 µs off, 89 µs in half the runs)."""
    worst = []
    for seed in range(20):
        sample, stamps = _stamps(LOCK + TRUST, seed=seed)
        stamps[seed % 5::5] += 2.6e-4
        s = FrameSchedule([ID])
        late = _run(s, stamps) - sample - 4e-4
        worst.append(np.max(np.abs(late[LOCK:])))
    assert max(worst) < 4e-5
    assert np.median(worst) < 2.5e-5


def test_a_gap_keeps_the_schedule_and_a_long_one_starts_it_again() -> None:
    sample, stamps = _stamps(6000, seed=3)
    keep = np.ones(6000, dtype=bool)
    keep[2000:2500] = False  # 0.5 s without a frame: the slots go on
    keep[3000:5000] = False  # 2 s: the fit starts again
    s = FrameSchedule([ID])
    out = _run(s, stamps[keep])
    err = out - sample[keep] - 4e-4
    idx = np.flatnonzero(keep)
    assert np.max(np.abs(err[(idx >= 2500) & (idx < 3000)])) < 1e-5  # on from the gap
    assert s.relocks == 1
    assert np.max(np.abs(err[idx >= 5500])) < 1e-5


def test_a_lasting_step_of_the_latency_leaves_the_times_on_the_sampling_grid() -> None:
    """The stamps 0.26 ms later for good from frame 3000 on (the drives' frames queue behind
    the DMU's once it sends): the devices still sample on their grid, so the times go on
    from it without the step (a filter running through it saw one otherwise: recover_tilt,
    whose DMU starts while its log does, 0.07° φ RMSE instead of 0.02°); the fit follows
    the stamps again, drift and all."""
    sample, stamps = _stamps(8000, seed=4)
    stamps[3000:] += 2.6e-4
    stamps[3000:] += 20e-6 * 1e-3 * np.arange(5000)  # and the host's clock slews 20 ppm
    sample[3000:] += 20e-6 * 1e-3 * np.arange(5000)
    s = FrameSchedule([ID])
    out = _run(s, stamps)
    assert s.relocks == 1
    late = out - sample - 4e-4
    # while it relocks (RELOCK outliers, then LOCK stamps taken as they are, less the
    # outliers' median step) and after
    assert np.max(np.abs(late[3000:3000 + RELOCK + LOCK])) < 1e-4
    assert np.std(late[6000:]) < 3e-6 and abs(np.mean(late[6000:])) < 3e-6


def test_after_a_silence_the_fit_starts_again_on_the_stamps() -> None:
    """A device that restarted (a silence of more than MAX_GAP_S) may sample on another
    phase: the new fit takes it as it is."""
    sample, stamps = _stamps(6000, seed=7)
    stamps[3000:] += 4.3e-4
    sample[3000:] += 4.3e-4
    keep = np.ones(6000, dtype=bool)
    keep[1500:3000] = False  # 1.5 s without a frame
    s = FrameSchedule([ID])
    out = _run(s, stamps[keep])
    late = out - sample[keep] - 4e-4
    assert s.relocks == 1
    assert np.std(late[-2000:]) < 3e-6 and abs(np.mean(late[-2000:])) < 3e-6


def test_other_ids_and_stamps_out_of_order_keep_their_time() -> None:
    _, stamps = _stamps(100, seed=5)
    s = FrameSchedule([ID])
    _run(s, stamps)
    assert s.time(stamps[50], ID) == stamps[50]  # older than the last slot
    assert s.time(stamps[99] + 1e-3, 0x2E5) == stamps[99] + 1e-3  # not tracked


def test_the_clock_gives_the_same_times_frame_by_frame_and_in_chunks() -> None:
    """FrameClock.times (the batched replay) and FrameClock.time (the daemon, per frame)
    agree bit for bit, through a step of the host's clock."""
    rng = np.random.default_rng(6)
    n = 3000
    t = T0 + 1e-3 * np.repeat(np.arange(n), 3) + rng.normal(0, 20e-6, 3 * n)
    cid = np.tile(np.array([0x40, ID, 0x2E2], dtype=np.int64), n)  # 0x2E2: the host's own
    t[4500:] -= 0.5  # the host's clock stepped back
    one = FrameClock([0x2E2], FrameSchedule([0x40, ID]))
    per_frame = np.array([one.time(float(a), int(c)) for a, c in zip(t, cid, strict=True)])
    other = FrameClock([0x2E2], FrameSchedule([0x40, ID]))
    chunks = np.concatenate([other.times(t[a:a + 700], cid[a:a + 700])
                             for a in range(0, len(t), 700)])
    assert per_frame.tobytes() == chunks.tobytes()
    assert len(one.steps) == 1
    assert not np.array_equal(per_frame[cid == ID], t[cid == ID])  # the schedule did work
