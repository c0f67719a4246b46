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
