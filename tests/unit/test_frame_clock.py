"""``FrameClock``: frames' stamps to the estimator's time, a host clock's step back undone
from the stamps alone, the same per frame and over arrays."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from krang_hw.app.frame_clock import CONFIRM, STEP_S, FrameClock


def _stamps(n: int, period: float = 1e-3, t0: float = 1000.0) -> np.ndarray:
    return t0 + period * np.arange(n)


def test_a_clock_that_never_steps_changes_nothing() -> None:
    s = _stamps(500) + np.random.default_rng(1).normal(0, 2e-5, 500)
    c = FrameClock()
    assert [c.time(float(x)) for x in s] == list(s)
    assert FrameClock().times(s) is s
    assert c.steps == [] and c.offset == 0.0


def test_a_step_back_is_undone_after_its_confirming_frames() -> None:
    """The clock steps back 1 s after frame 99: from the first frame of the step on, the
    times go on from the newest before it; the first CONFIRM - 1 keep their old stamps
    (the EKF drops them as late)."""
    s = _stamps(300)
    s[100:] -= 1.0
    c = FrameClock()
    t = np.array([c.time(float(x)) for x in s])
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
    t = [c.time(float(x)) for x in s]
    assert t == list(s) and c.steps == []


def test_reordering_within_the_step_threshold_is_left_alone() -> None:
    s = _stamps(200)
    s[[10, 11, 12, 13]] -= STEP_S * 0.9  # late by less than STEP_S: the EKF's business
    c = FrameClock()
    assert [c.time(float(x)) for x in s] == list(s) and c.steps == []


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
    per_frame = [a.time(float(x)) for x in s]
    b = FrameClock()
    parts = np.array_split(s, chunks)
    arrays = np.concatenate([b.times(p) for p in parts])
    assert arrays.tolist() == per_frame
    assert a.steps == b.steps and a.offset == b.offset
