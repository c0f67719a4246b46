"""The frames' clock, made monotonic where the host's clock stepped back.

A SocketCAN frame's timestamp is the kernel's receive time on ``CLOCK_REALTIME``, the clock
NTP or chrony may step. candump writes the same stamps. When the clock steps back by Δ
(e.g. at boot, when chrony first corrects it), every later frame looks Δ older than the
EKF's time. Each one was dropped as late (``EkfTuning.max_late_s``), so the filter got no
data for Δ. Online that meant no state for Δ, and a controller starved of states. On
krang-drive-1 with its stamps moved 1 s back from 20 s on, that was 995 estimates lost, and
the gyro gated 1.9 % of the time as the filter caught up.

Here a frame more than ``STEP_S`` older than the newest one seen is a candidate step.
``CONFIRM`` candidates in a row that agree with each other within ``STEP_S`` are taken as
the clock's step. From the first of them on, every frame's time is offset so that the first
one is dated at the newest time seen before the step; up to a frame period is lost or
doubled that way. The candidates before the confirmation keep their own stamps: the EKF
drops them as late (two frames). A lone old stamp, followed by frames on the old clock, is
not a step: it is left as it is and dropped as late.

A forward step looks like the bus falling silent for the step. The EKF predicts across it,
and a filter that diverged on the way restarts in flight, x and ψ carried on
(``feed.EstimatorFeed``). That case is not handled here.

Pure and stateful, on the stamps alone: the daemon and replay (per frame or batched) pass
the same stamps through the same rule, so their estimates stay bit-identical.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

__all__ = ["CONFIRM", "STEP_S", "FrameClock"]

# s: older than the newest frame by more than this is no reordering a bus makes. The EKF
# drops anything more than 5 ms late, so 4x that is only ever a clock step
STEP_S = 0.02
CONFIRM = 3  # candidate frames in a row that make a step


class FrameClock:
    """``time(stamp)``: a frame's time for the estimator (s), its stamp plus the steps'
    offset so far. ``steps`` lists each step as (frame time where it happened s, step s:
    negative for a clock that went back)."""

    __slots__ = ("_first", "_n", "newest", "offset", "steps")

    def __init__(self) -> None:
        self.offset = 0.0  # s, added to every stamp
        self.newest = -np.inf  # s, the newest frame time given out
        self._n = 0  # candidates in a row
        self._first = 0.0  # the first candidate's stamp
        self.steps: list[tuple[float, float]] = []

    def time(self, stamp: float) -> float:
        """The estimator's time of a frame stamped ``stamp`` s."""
        t = stamp + self.offset
        if t >= self.newest - STEP_S:
            self._n = 0
            if t > self.newest:
                self.newest = t
            return t
        if self._n == 0 or abs(stamp - self._first) > STEP_S:
            self._n, self._first = 1, stamp  # a new run of candidates
        else:
            self._n += 1
        if self._n < CONFIRM:
            return t  # old: dropped as late, unless more like it follow
        step = self._first + self.offset - self.newest
        self.offset -= step
        self.steps.append((self.newest, step))
        self._n = 0
        t = stamp + self.offset
        if t > self.newest:
            self.newest = t
        return t

    def times(self, stamps: NDArray[np.float64]) -> NDArray[np.float64]:
        """``time`` of each stamp in turn: the same values, the state carried on. Returns
        ``stamps`` itself while the clock never stepped (the batched replay's chunks)."""
        if self.offset == 0.0 and len(stamps) and self._n == 0:
            newest = max(self.newest, float(stamps[0]))
            # no stamp older than the newest before it by STEP_S: nothing to do
            run = np.maximum.accumulate(np.concatenate(([newest], stamps)))[:-1]
            if bool(np.all(stamps >= run - STEP_S)):
                self.newest = max(newest, float(stamps.max()))
                return stamps
        return np.array([self.time(float(s)) for s in stamps])
