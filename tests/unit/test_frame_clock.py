"""``FrameClock``: frames' stamps to the estimator's time, a host clock's step back undone
from the stamps alone, the same per frame and over arrays."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from krang_hw.app.frame_clock import CONFIRM, STEP_S, FrameClock, StepDetector

DMU = 0x040  # a device's frame: it keeps the time
OWN = (0x2E2, 0x2E9)  # the host's commands: they do not


def _stamps(n: int, period: float = 1e-3, t0: float = 1000.0) -> np.ndarray:
    return t0 + period * np.arange(n)


def test_a_clock_that_never_steps_changes_nothing() -> None:
    s = _stamps(500) + np.random.default_rng(1).normal(0, 2e-5, 500)
    c = FrameClock()
    assert [c.time(float(x), DMU) for x in s] == list(s)
    assert FrameClock().times(s, np.full(len(s), DMU)) is s
    assert c.steps == [] and c.offset == 0.0


def test_a_step_back_is_undone_after_its_confirming_frames() -> None:
    """The clock steps back 1 s after frame 99: from the first frame of the step on, the
    times go on from the newest before it; the first CONFIRM - 1 keep their old stamps
    (the EKF drops them as late)."""
    s = _stamps(300)
    s[100:] -= 1.0
    c = FrameClock()
    t = np.array([c.time(float(x), DMU) for x in s])
    assert t[:100].tolist() == s[:100].tolist()
    assert t[100:CONFIRM - 1 + 100].tolist() == s[100:CONFIRM - 1 + 100].tolist()
    k = 100 + CONFIRM - 1
    # frame 100, the step's first, is dated at frame 99's time; the rest 1 ms apart
    assert t[k:] == pytest.approx(s[99] + 1e-3 * (np.arange(k, 300) - 100), abs=1e-9)
    assert np.all(np.diff(t[k:]) > 0)
    ((at, step),) = c.steps
    assert at == s[99] and step == pytest.approx(-1.0 + 1e-3, abs=1e-9)


def test_a_lone_old_stamp_is_no_step() -> None:
    s = _stamps(200)
    s[50] -= 5.0
    s[120] -= 0.5
    s[121] -= 0.5  # two in a row: still fewer than CONFIRM
    c = FrameClock()
    t = [c.time(float(x), DMU) for x in s]
    assert t == list(s) and c.steps == []


def test_the_hosts_own_frames_do_not_keep_the_time() -> None:
    """A daemon 60 ms behind its bus reads DMU and drive frames stamped 60 ms ago between
    its own commands, stamped as they are sent: no step. The commands are only offset,
    whatever their stamps, per frame and in arrays alike."""
    n = 600
    ids = np.array([0x040, 0x050, 0x2E3, 0x2E2] * (n // 4))
    s = 1000.0 + 2.5e-4 * np.arange(n)
    s[ids == 0x2E2] += 0.06  # the host's commands, sent now
    c = FrameClock(OWN)
    assert [c.time(float(x), int(i)) for x, i in zip(s, ids, strict=True)] == list(s)
    assert c.steps == [] and FrameClock(OWN).times(s, ids) is s
    assert FrameClock().times(s, ids) is not s  # every frame keeping time: false steps
    s[300:] -= 1.0  # then the clock steps back 1 s: the DMU's frames see it
    c = FrameClock(OWN)
    t = np.array([c.time(float(x), int(i)) for x, i in zip(s, ids, strict=True)])
    assert len(c.steps) == 1 and c.steps[0][1] == pytest.approx(-1.0, abs=2e-3)
    assert np.all(t[310:][ids[310:] != 0x2E2] > 1000.07)
    b = FrameClock(OWN)
    assert b.times(s, ids).tolist() == t.tolist() and b.steps == c.steps


def test_reordering_within_the_step_threshold_is_left_alone() -> None:
    s = _stamps(200)
    s[[10, 11, 12, 13]] -= STEP_S * 0.9  # late by less than STEP_S: the EKF's business
    c = FrameClock()
    assert [c.time(float(x), DMU) for x in s] == list(s) and c.steps == []


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 400), st.floats(-3.0, 3.0)), max_size=4),
       st.lists(st.integers(0, 399), max_size=5), st.integers(1, 7))
def test_arrays_give_what_frames_give(steps: list[tuple[int, float]], outliers: list[int],
                                      chunks: int) -> None:
    """``times`` over chunks is ``time`` frame by frame, whatever the steps (back or
    forward) and lone outliers: the batched replay's estimates stay the daemon's."""
    s = _stamps(400)
    for k, d in steps:
        s[k:] += d
    for k in outliers:
        s[k] -= 1.0
    a = FrameClock()
    per_frame = [a.time(float(x), DMU) for x in s]
    b = FrameClock()
    ids = np.full(len(s), DMU)
    arrays = np.concatenate([b.times(p, i) for p, i in
                             zip(np.array_split(s, chunks), np.array_split(ids, chunks),
                                 strict=True)])
    assert arrays.tolist() == per_frame
    assert a.steps == b.steps and a.offset == b.offset


def test_the_monotonic_clock_tells_a_step_forward_from_a_silence() -> None:
    """Frames read 0-60 ms after their stamp (a loaded host), the wall clock slewing at
    500 ppm, the bus silent for 0.5 s: no step. The wall clock 0.3 s forward: one step,
    within the frames' wait of 0.3 s. Back: none (FrameClock sees those in the stamps)."""
    rng = np.random.default_rng(3)
    d = StepDetector()
    mono = 50.0 + 1e-3 * np.arange(6000)
    mono[3000:] += 0.5  # a silent bus: nothing read for 0.5 s
    wall = 1e9 + mono * (1 + 5e-4)
    wait = rng.uniform(0.0, 1e-4, 6000)
    wait[1000:1100] += np.linspace(0.0, 0.06, 100)  # a backlog building up ...
    stamps = wall - wait
    steps = [d.check(float(s), float(m)) for s, m in zip(stamps, mono, strict=True)]
    assert not any(steps)
    jumped = stamps.copy()
    jumped[4000:] += 0.3
    jumped[5000:] -= 1.0
    d = StepDetector()
    steps = [d.check(float(s), float(m)) for s, m in zip(jumped, mono, strict=True)]
    (k,) = np.flatnonzero(steps)
    assert k == 4000 and steps[k] == pytest.approx(0.3, abs=2e-4)


def test_a_shift_dates_the_later_frames_earlier() -> None:
    c = FrameClock()
    s = _stamps(10)
    assert c.time(float(s[0]), DMU) == s[0]
    c.shift(0.3)
    assert c.time(float(s[1]) + 0.3, DMU) == pytest.approx(s[1], abs=1e-12)
    assert c.steps == [(s[0], 0.3)]


# --- a forward step told from the DMU's sample counter (offline) ---
DRIVE = 0x2E3


def _bus(n: int, period: float = 1e-3, per_sample: int = 3, counter: bool = True,
         seed: int = 2) -> tuple[np.ndarray, ...]:
    """``n`` DMU samples ``period`` apart, each followed by ``per_sample`` - 1 drive frames
    within it; stamps with 20 µs of jitter. (stamps, IDs, lengths, data, keys, sample
    number of each frame)."""
    rng = np.random.default_rng(seed)
    k = np.repeat(np.arange(n), per_sample)
    slot = np.tile(np.arange(per_sample), n)
    t = 1000.0 + k * period + slot * period / (per_sample + 1) + rng.normal(0, 2e-5, len(k))
    ids = np.where(slot == 0, DMU, DRIVE).astype(np.int64)
    data = np.zeros((len(k), 8), dtype=np.uint8)
    data[:, 7] = np.where(slot == 0, (k % 256) if counter else 7, 0)
    return t, ids, np.full(len(k), 8, dtype=np.int64), data, np.arange(len(k)), k


def _scan(bus: tuple[np.ndarray, ...], cuts: tuple[int, ...] = ()) -> dict[int, float]:
    from krang_hw.app.frame_clock import SequenceSteps

    t, ids, dlc, data, key, _ = bus
    s = SequenceSteps(DMU)
    for a, b in zip((0, *cuts), (*cuts, len(t)), strict=True):
        s.feed(t[a:b], ids[a:b], dlc[a:b], data[a:b], key[a:b])
    return s.steps


@pytest.mark.parametrize(("period", "step"), [(1e-3, 0.3), (1e-3, 0.03), (1e-3, 2.0),
                                              (5e-3, 0.3), (1e-2, 0.05)])
def test_a_step_forward_is_told_by_the_dmu_counter(period: float, step: float) -> None:
    """The clock steps forward after sample 600: every frame from the first one after
    the jump is keyed with the step (within the stamps' jitter); the counter moved by one
    sample across it."""
    bus = _bus(1200, period)
    t, k = bus[0], bus[5]
    i = int(np.flatnonzero(k == 600)[0]) + 1  # a drive frame: the first after the jump
    t[i:] += step
    ((key, found),) = _scan(bus).items()
    assert key == i and found == pytest.approx(step, abs=1e-4)


@pytest.mark.parametrize("lost_s", [0.03, 0.3, 0.9, 3.0])
def test_a_silent_bus_is_no_step(lost_s: float) -> None:
    """Every frame lost for ``lost_s`` (the counter moved on meanwhile): a silence, whatever
    number of wraps it spans."""
    t, ids, dlc, data, key, k = _bus(6000)
    keep = (k < 1000) | (k >= 1000 + round(lost_s / 1e-3))
    bus = (t[keep], ids[keep], dlc[keep], data[keep], key[keep], k[keep])
    assert _scan(bus) == {}


def test_the_dmu_alone_silent_or_a_counter_that_does_not_count_is_no_step() -> None:
    # the DMU's frames stop for 0.1 s and come back one sample on, the drives' go on
    t, ids, dlc, data, key, k = _bus(1200)
    gone = (ids == DMU) & (k > 500) & (k < 600)
    data[(ids == DMU) & (k >= 600), 7] = ((k[(ids == DMU) & (k >= 600)] - 99) % 256)
    assert _scan((t[~gone], ids[~gone], dlc[~gone], data[~gone], key[~gone], k[~gone])) == {}
    # a counter stuck at one value tells nothing: no step, whatever the stamps do
    bus = _bus(1200, counter=False)
    bus[0][1800:] += 0.3
    assert _scan(bus) == {}


@settings(max_examples=30, deadline=None)
@given(st.lists(st.integers(1, 3599), max_size=6, unique=True))
def test_the_counter_scan_is_the_same_in_any_chunks(cuts: list[int]) -> None:
    bus = _bus(1200)
    bus[0][1500:] += 0.3
    bus[0][3000:] += 0.05
    whole = _scan(bus)
    assert sorted(whole) == [1500, 3000]
    assert _scan(bus, tuple(sorted(cuts))) == whole


def test_a_counter_reset_across_a_silence_is_no_step() -> None:
    """The robot powered off for 5 s: every frame stops, and the DMU's counter starts again
    from 0. Its move across the gap is no whole number of samples, but no step either."""
    t, ids, dlc, data, key, k = _bus(12000)
    keep = (k < 1000) | (k >= 6000)
    t, ids, dlc, data, key, k = (a[keep] for a in (t, ids, dlc, data, key, k))
    after = (ids == DMU) & (k >= 6000)
    data[after, 7] = (k[after] - 6000) % 256
    assert _scan((t, ids, dlc, data, key, k)) == {}
