"""The frames' clock, made monotonic where the host's wall clock stepped.

A SocketCAN frame's timestamp is the kernel's receive time on ``CLOCK_REALTIME``, the clock
NTP or chrony may step. candump writes the same stamps. When the clock steps back by Δ
(e.g. at boot, when chrony first corrects it), every later frame looks Δ older than the
EKF's time. Each one was dropped as late (``EkfTuning.max_late_s``), so the filter got no
data for Δ. Online that meant no state for Δ, and a controller starved of states. On
krang-drive-1 with its stamps moved 1 s back from 20 s on, that was 995 estimates lost, and
the gyro gated 1.9 % of the time as the filter caught up.

The devices' frames keep the time: the kernel stamped them on arrival, in order. The host's
own frames (``own_ids``: its commands, SDO requests, NMT) do not; they are only dated by the
clock's offset. Stamped when sent, they are newer than every received frame the daemon has
yet to read, by however far it is behind (test_daemon on a loaded host: 220 false steps,
when every frame kept the time).

Here a device's frame more than ``STEP_S`` older than the newest one seen is a candidate
step back. ``CONFIRM`` candidates in a row that agree with each other within ``STEP_S`` are
taken as the clock's step. From the first of them on, every frame's time is offset so that the first
one is dated at the newest time seen before the step; up to a frame period is lost or
doubled that way. The candidates before the confirmation keep their own stamps: the EKF
drops them as late (two frames). A lone old stamp, followed by frames on the old clock, is
not a step: it is left as it is and dropped as late.

A forward step looks, in the stamps, like the bus falling silent for the step: the EKF
would predict across it open loop (krang-drive-1 stepped 0.3 s forward: φ 3.2° off for a
moment). Online the host's monotonic clock tells the two apart (``StepDetector``): a frame's
stamp minus the monotonic time it was read at is the offset between the two clocks, less
however long the frame waited to be read. Waiting only lowers it; a silent bus leaves it as
it was; only a step of the wall clock raises it. A frame whose offset is more than
``STEP_S`` above the highest seen is a step forward, and the daemon shifts the clock back
by it (``FrameClock.shift``) before that frame and logs the shift (``/estimator/clock``),
so that replay shifts at the same frame. A candump log has no monotonic time: there the DMU's
sample counter tells (``SequenceSteps``). The bus falling silent loses samples, and the
counter (one byte, wrapping) counts them; the wall clock stepping loses none, so across
the gap the counter moved by one while the stamps moved by the step. Replay shifts the
clock by it at the first frame after the jump, as the daemon would have.

Pure and stateful, on the stamps (and the logged shifts) alone: the daemon and replay (per
frame or batched) pass the same stamps through the same rule, so their estimates stay
bit-identical.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
from numpy.typing import NDArray

from krang_hw.app.frame_schedule import FrameSchedule

__all__ = ["CONFIRM", "DRIFT", "STEP_S", "FrameClock", "SequenceSteps", "StepDetector"]

# s: older than the newest frame by more than this is no reordering a bus makes. The EKF
# drops anything more than 5 ms late, so 4x that is only ever a clock step
STEP_S = 0.02
CONFIRM = 3  # candidate frames in a row that make a step
# s/s: the wall clock's offset from the monotonic one may fall this fast without a step (an
# NTP slew is at most 500 ppm); the highest offset seen falls with it
DRIFT = 1e-3


class FrameClock:
    """``time(stamp, can_id)``: a frame's time for the estimator (s), its stamp plus the
    steps' offset so far. ``own_ids``: the IDs of the host's own frames, which do not keep the
    time. ``steps`` lists each step as (frame time where it happened s, step s: negative for
    a clock that went back)."""

    __slots__ = ("_first", "_n", "_own", "_own_arr", "_sched_arr", "newest", "offset",
                 "schedule", "steps")

    def __init__(self, own_ids: Iterable[int] = (),
                 schedule: FrameSchedule | None = None) -> None:
        """``schedule``: the sensors' frames then dated on their devices' schedules
        (``frame_schedule``), after the clock's steps."""
        self.schedule = schedule or FrameSchedule()
        self._sched_arr = np.array(sorted(self.schedule.ids), dtype=np.int64)
        self._own = frozenset(own_ids)
        self._own_arr = np.array(sorted(self._own), dtype=np.int64)
        self.offset = 0.0  # s, added to every stamp
        self.newest = -np.inf  # s, the newest frame time given out
        self._n = 0  # candidates in a row
        self._first = 0.0  # the first candidate's stamp
        self.steps: list[tuple[float, float]] = []

    def time(self, stamp: float, can_id: int) -> float:
        """The estimator's time of a frame ``can_id`` stamped ``stamp`` s."""
        return self.schedule.time(self._stepped(stamp, can_id), can_id)

    def _stepped(self, stamp: float, can_id: int) -> float:
        """``stamp`` with the clock's steps undone."""
        t = stamp + self.offset
        if can_id in self._own:
            return t  # the host's own: it does not keep the time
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

    def shift(self, step_s: float) -> None:
        """The wall clock stepped forward by ``step_s`` s (``StepDetector``) just before the
        next frame: from it on, frames are dated ``step_s`` earlier."""
        self.offset -= step_s
        self.steps.append((self.newest, step_s))

    def times(self, stamps: NDArray[np.float64],
              can_ids: NDArray[np.int64]) -> NDArray[np.float64]:
        """``time`` of each frame in turn: the same values, the state carried on. A chunk
        with no new step is one addition of the offset (or ``stamps`` itself while the
        clock never stepped), frame by frame only one that holds a candidate; then the
        scheduled IDs' frames one by one."""
        return self._scheduled(self._stepped_all(stamps, can_ids), can_ids)

    def _scheduled(self, t: NDArray[np.float64],
                   can_ids: NDArray[np.int64]) -> NDArray[np.float64]:
        idx = np.flatnonzero(np.isin(can_ids, self._sched_arr)) if len(self._sched_arr) else ()
        if not len(idx):
            return t
        out = t.copy()
        time = self.schedule.time
        for i in idx.tolist():
            out[i] = time(float(t[i]), int(can_ids[i]))
        return out

    def _stepped_all(self, stamps: NDArray[np.float64],
                     can_ids: NDArray[np.int64]) -> NDArray[np.float64]:
        if self._n == 0:
            t = stamps if self.offset == 0.0 else stamps + self.offset
            keep = t[~np.isin(can_ids, self._own_arr)]
            if not len(keep):
                return t
            newest = max(self.newest, float(keep[0]))
            # no device's frame older than the newest before it by STEP_S: no candidate
            run = np.maximum.accumulate(np.concatenate(([newest], keep)))[:-1]
            if bool(np.all(keep >= run - STEP_S)):
                self.newest = max(newest, float(keep.max()))
                return t
        return np.array([self._stepped(float(s), int(c))
                         for s, c in zip(stamps, can_ids, strict=True)])


class StepDetector:
    """Online only: ``check(stamp, now)`` of each frame the daemon handles (its stamp, and
    the host's monotonic time when it was read, or sent for the host's own, s) returns the
    wall clock's step forward just before it (s), or 0.0. The offset stamp - now is at most
    the clocks' true offset (a frame is handled after it was stamped); it is lower by the
    wait, and only a step raises it."""

    __slots__ = ("_last", "top")

    def __init__(self) -> None:
        self.top: float | None = None  # s, the highest offset seen, falling by DRIFT
        self._last = 0.0  # s, monotonic time of the last check

    def check(self, stamp: float, now: float) -> float:
        o = stamp - now
        top = self.top
        if top is None:
            self.top, self._last = o, now
            return 0.0
        top -= DRIFT * (now - self._last)
        self._last = now
        if o > top + STEP_S:
            self.top = o
            return o - top
        self.top = o if o > top else top
        return 0.0


class SequenceSteps:
    """Offline, for a log with no monotonic record (candump): the wall clock's steps forward
    told from the DMU's sample counter (byte 7 of its rate frame ``dmu_id``, wrapping at
    ``wrap``). ``feed`` each chunk of the log in file order (stamps s, IDs, lengths, data
    (n, 8), the frames' keys: ``seq``); ``steps`` maps the key of the frame before which the
    clock stepped to the step (s), for ``FrameClock.shift``.

    Across a gap in the DMU's stamps of Δ > ``STEP_S`` the counter moved by m (mod
    ``wrap``). A silent bus loses samples: Δ is (m + k·wrap) sample periods for some k ≥ 0,
    within ``tolerance`` (jitter, and the DMU's crystal against the host's). A step loses
    none: the step is Δ - m periods, and m is 1 (2 if a sample was lost with it: any other m
    is a counter reset, a robot powered off and on, and no step). It is one only when every
    frame's stamp jumps at once (the DMU alone falling silent while the drives go on is no
    step), and it is placed at the first frame past the jump. The period is the median of
    the counter's single steps, and nothing is told before ``min_intervals`` of them (a DMU
    whose counter does not count tells nothing). A step that lands within ``tolerance`` of
    a whole number of counter wraps (a chance of about 2·tolerance / (wrap · period): 1.6 %
    at 1 kHz) is taken for a silence."""

    KEEP = 1024  # single steps of the counter the period is the median of
    MAX_MOVED = 2  # the counter's move across a step: one sample (and one lost with it)

    def __init__(self, dmu_id: int, wrap: int = 256, min_intervals: int = 32) -> None:
        self.dmu_id, self.wrap, self.min_intervals = dmu_id, wrap, min_intervals
        self.steps: dict[int, float] = {}
        self._intervals = np.empty(0)  # s, recent single steps of the counter
        # the last DMU frame and the frames after it: stamps, keys, counters (-1: not DMU)
        self._t = np.empty(0)
        self._key = np.empty(0, dtype=np.int64)
        self._ctr = np.empty(0, dtype=np.int64)

    @staticmethod
    def tolerance(gap_s: float) -> float:
        """s: how far a silence's gap may be from a whole number of sample periods (2 ms of
        jitter, and 1,000 ppm between the DMU's crystal and the host's clock)."""
        return 2e-3 + 1e-3 * gap_s

    def period(self, intervals: NDArray[np.float64] | None = None) -> float | None:
        """s: the DMU's sample period, the median of the last ``KEEP`` single steps of its
        counter (seen so far, or ``intervals``); None before ``min_intervals``."""
        iv = self._intervals if intervals is None else intervals
        if len(iv) < self.min_intervals:
            return None
        return float(np.median(iv))

    def feed(self, t: NDArray[np.float64], can_id: NDArray[np.int64],
             dlc: NDArray[np.int64], data: NDArray[np.uint8],
             key: NDArray[np.int64]) -> None:
        dmu = (can_id == self.dmu_id) & (dlc >= 8)
        ctr = np.where(dmu, data[:, 7].astype(np.int64), -1)
        ct = np.concatenate((self._t, t))
        ck = np.concatenate((self._key, key))
        cc = np.concatenate((self._ctr, ctr))
        pos = np.flatnonzero(cc >= 0)
        if len(pos) >= 2:
            dt = np.diff(ct[pos])
            dm = np.diff(cc[pos]) % self.wrap
            single = (dm == 1) & (dt > 0) & (dt < STEP_S)
            for g in np.flatnonzero(dt > STEP_S):  # the period from the intervals before it
                before = np.concatenate((self._intervals, dt[:g][single[:g]]))
                self._judge(ct, ck, int(pos[g]), int(pos[g + 1]), float(dt[g]), int(dm[g]),
                            before[-self.KEEP:])
            self._intervals = np.concatenate((self._intervals, dt[single]))[-self.KEEP:]
        # keep the last DMU frame and what follows it; none in a whole chunk: the DMU is
        # gone, and there is nothing to measure the next gap from
        start = int(pos[-1]) if len(pos) else len(ct)
        self._t, self._key, self._ctr = ct[start:], ck[start:], cc[start:]

    def _judge(self, ct: NDArray[np.float64], ck: NDArray[np.int64], a: int, b: int,
               gap: float, moved: int, intervals: NDArray[np.float64]) -> None:
        period = self.period(intervals)
        if period is None:
            return
        moved = moved or self.wrap
        k = max(0, round((gap / period - moved) / self.wrap))
        if abs(gap - (moved + k * self.wrap) * period) <= self.tolerance(gap):
            return  # samples lost: a silence
        if moved > self.MAX_MOVED:
            # neither: a step loses no sample, so the counter moved by one (two, if one
            # was lost with it). A counter that jumped elsewhere was reset: the DMU (the
            # robot) powered off and on across a silence
            return
        step = gap - moved * period
        if step <= STEP_S:
            return
        # the first frame past the jump: every frame's stamp jumps at once in a step
        seg = ct[a:b + 1]
        before = np.maximum.accumulate(seg)[:-1]
        jump = np.flatnonzero(seg[1:] - before > STEP_S)
        if not len(jump):
            return  # the other devices' frames went on: the DMU alone was silent
        i = a + 1 + int(jump[0])
        if ck[i] >= 0:
            self.steps[int(ck[i])] = step
