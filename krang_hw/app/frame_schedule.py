"""Each sensor frame's sampling instant on its device's own schedule, from the stamps.

The drives send their Timer-1 TPDOs and the DMU its samples on their own clocks, every
period; the host stamps each frame when it arrives, with its interrupt's and the bus's
jitter on top. In krang-drive-1 every received ID's stamps are an exact 1-ms schedule plus
white noise of σ 20.0 µs (intervals' lag-1 correlation -0.50, skew 0; one drive's TPDOs
share their burst's jitter, the two drives and the DMU do not), and a wheel at 5 rad/s
turns 1e-4 rad in 20 µs: three times the encoder's quantization. Dated by a fitted
schedule instead, the log's encoder innovations fall from 5.9e-9 to 1.1e-9 rad² (the
quantization's 0.9e-9) and its log likelihood rises by 52,700 nats (docs/estimator.md,
"The frames on their devices' schedules").

Per tracked ID a line t = p + k T is fitted to the stamps by recursive least squares (an
α-β tracker with the gains of a growing window, held at ``WINDOW`` frames; the first
``LOCK`` stamps locate it): the period T is measured, not assumed (the DMU's rate is not
documented), and a device's clock that runs some ppm off the host's, or drifts with
temperature, is followed. A frame's time is the fitted line at its slot k, so the mean
latency stays in the times (the EKF's configured latency and δ take it), only the jitter
goes.

A stamp further than ``OUTLIER_FRACTION`` of a period off its slot (a frame that queued
behind others on the bus) is dated by its slot without moving the fit, once the fit has
``TRUST`` frames. ``RELOCK`` of them in a row are a lasting step of the frames' latency
(they queue behind a device that began to send: the DMU after its start-up moves the
drives' frames 0.26 ms later), not of the grid the devices sample on (a device's clock
does not jump without a restart, and a restart is a silence): a new line is fitted to the
stamps, and until it has ``ALIGN`` frames the times stay on the old grid; then the new
line takes over, the step between the two taken off from there on, so the times never
step. A filter running through such a step saw one otherwise (recover_tilt of
bench_real_bus, whose DMU starts with its log: φ RMSE 0.07° instead of 0.02°). A silence
of more than ``MAX_GAP_S`` starts the fit again on the stamps as they come.

Pure and stateful, on the stamps alone, in Python floats: the daemon and replay (per frame
or batched) give the same times bit for bit.
"""

from __future__ import annotations

import itertools
import math
import statistics
from collections.abc import Iterable

__all__ = ["ALIGN", "LOCK", "MAX_GAP_S", "OUTLIER_FRACTION", "RELOCK", "TRUST", "WINDOW",
           "FrameSchedule"]

# frames: the fit's memory. The phase's error is about σ √(4 / WINDOW): 1.3 µs for 20 µs of
# jitter; a 1-kHz device's clock that drifts is followed within a second
WINDOW = 1000
OUTLIER_FRACTION = 0.2  # of a period: 10 σ of krang-drive-1's jitter at 1 kHz
RELOCK = 10  # outliers in a row: a lasting step of the latency, the line fitted again
LOCK = 12  # frames taken as they are before a line is fitted to them
ALIGN = 200  # frames of a new line before it takes over from the old grid (2.8 µs off)
# frames in a fit before it judges every stamp off by OUTLIER_FRACTION an outlier: a young
# line extrapolates its period's error (12 stamps with 0-0.2 ms of queueing: 5 µs a frame,
# 0.5 ms in 100), and gating the stamps that would correct it froze it there (202
# outliers, a false relock). Before, only one in a row is: a frame queued behind the DMU's
# pair (every fifth at 200 Hz, 0.26 ms) is one, and taken into the young fit it moved the
# drives' times by tens of µs over their first 0.1 s
TRUST = 100
MAX_GAP_S = 1.0  # s: a longer silence starts the fit again
MIN_PERIOD_S, MAX_PERIOD_S = 1e-4, 0.1  # s: a median interval outside is not a period
MAD_TO_SIGMA = 1.4826  # a normal sample's σ per median absolute deviation


class FrameSchedule:
    """``time(t, can_id)``: a tracked frame's time on its ID's fitted schedule (s), any other
    frame's ``t`` unchanged. ``ids``: the tracked IDs (the sensors' frames). ``outliers``
    counts the frames dated by their slot alone, ``relocks`` the fits started again."""

    __slots__ = ("_first", "_miss", "_n", "_old", "_org", "_p", "_period", "_r2", "_shift",
                 "_slot", "outliers", "relocks")

    def __init__(self, ids: Iterable[int] = ()) -> None:
        self._slot = {int(cid): i for i, cid in enumerate(sorted(set(ids)))}
        m = len(self._slot)
        self._org = [0.0] * m  # s: the fit's origin, its first stamp
        self._p = [0.0] * m  # s: the fitted time of the last slot, from the origin
        self._period = [0.0] * m  # s
        self._n = [0] * m  # frames in the fit (at most WINDOW); below LOCK: gathering
        self._miss = [0] * m  # outliers in a row
        self._first: list[list[float]] = [[] for _ in range(m)]  # the stamps before a lock
        self._r2 = [[0.0, 0] for _ in range(m)]  # the fitted frames' squared residuals, count
        # s: taken off every time: the lasting steps of the latency so far
        self._shift = [0.0] * m
        # the grid before a lasting step, (origin, p, period), until the new line takes over
        self._old: list[tuple[float, float, float] | None] = [None] * m
        self.outliers = 0
        self.relocks = 0

    @property
    def ids(self) -> frozenset[int]:
        """The tracked CAN IDs."""
        return frozenset(self._slot)

    def summary(self) -> dict[int, tuple[float, float, int]]:
        """Per tracked ID that has locked: (period s, the stamps' spread about the schedule
        s, frames fitted): the bus's jitter the schedule takes out."""
        out = {}
        for cid, i in self._slot.items():
            r2, m = self._r2[i]
            if self._n[i] >= LOCK and m:
                out[cid] = (self._period[i], math.sqrt(r2 / m), int(m))
        return out

    def report(self) -> dict[str, object]:
        """``summary`` for people and JSON, as the daemon's health and the replay's summary
        both give it: ``ids`` {"0x040": {"period_s", "stamp_jitter_s", "frames"}} (s, s,
        count), ``outliers`` and ``relocks`` (counts)."""
        return {"ids": {f"0x{cid:03X}": {"period_s": per, "stamp_jitter_s": jit, "frames": m}
                        for cid, (per, jit, m) in sorted(self.summary().items())},
                "outliers": self.outliers, "relocks": self.relocks}

    def time(self, t: float, can_id: int) -> float:
        """The time of frame ``can_id`` stamped ``t`` s (after the clock's steps): on its
        schedule if tracked."""
        i = self._slot.get(can_id)
        return t if i is None else self._time(i, t)

    def _time(self, i: int, t: float) -> float:
        if self._n[i] < LOCK:
            return self._gather(i, t)
        # on the fit's own origin: a host's stamp is ~1.8e9 s, where a double resolves
        # 0.24 µs, and the fit's corrections (α r: 0.16 µs for 20 µs) would round away, one
        # way: krang-drive-1's period came out 43 ppm long
        org, period = self._org[i], self._period[i]
        rel = t - org
        k = math.floor((rel - self._p[i]) / period + 0.5)
        if k < 1:
            return t - self._shift[i]  # not a new slot: reordered, or two in one period
        if k * period > MAX_GAP_S:
            self._restart(i, t)
            return t - self._shift[i]
        slot = self._p[i] + k * period
        r = rel - slot
        if abs(r) > OUTLIER_FRACTION * period and (self._n[i] >= TRUST
                                                   or self._miss[i] == 0):
            self.outliers += 1
            self._miss[i] += 1
            self._p[i] = slot
            out = self._on_grid(i, org + slot)
            if self._miss[i] >= RELOCK:  # the grid kept: the first one, if it steps again
                old = self._old[i] or (org, slot, period)
                self._restart(i, t)
                self._old[i] = old
            return out
        self._miss[i] = 0
        acc = self._r2[i]
        acc[0] += r * r
        acc[1] += 1
        n = min(self._n[i] + 1, WINDOW)
        # the recursive least-squares line through the last n frames' stamps
        self._p[i] = slot + (2.0 * (2 * n - 1) / (n * (n + 1))) * r
        self._period[i] = period + (6.0 / (n * (n + 1))) * r / k
        self._n[i] = n
        return self._on_grid(i, org + self._p[i])

    def _on_grid(self, i: int, fitted: float) -> float:
        """A frame whose slot on the current line is at ``fitted`` s: its time, on the old
        grid while a new line is young, the step between them taken off once it is not."""
        old = self._old[i]
        if old is None:
            return fitted - self._shift[i]
        o_org, o_p, o_period = old
        rel = fitted - o_org
        on_old = o_org + (o_p + math.floor((rel - o_p) / o_period + 0.5) * o_period)
        out = on_old - self._shift[i]
        if self._n[i] >= ALIGN:
            self._shift[i] = fitted - out
            self._old[i] = None
        return out

    def _gather(self, i: int, t: float) -> float:
        """The first LOCK stamps, as they are (or on the old grid after a lasting step);
        then the line through them (``_lock_line``)."""
        first = self._first[i]
        if first and t <= first[-1]:
            return t - self._shift[i]
        first.append(t)
        if len(first) < LOCK:
            return self._on_grid(i, t) if self._old[i] is not None else t - self._shift[i]
        org = first[0]
        line = _lock_line([v - org for v in first])
        if line is None:
            self._restart(i, t)
            return t - self._shift[i]
        period, p, m = line
        self._org[i] = org
        self._period[i] = period
        self._p[i] = p
        self._n[i] = max(m, LOCK)
        first.clear()
        return self._on_grid(i, org + self._p[i])

    def _restart(self, i: int, t: float) -> None:
        """The fit starts again from ``t``; after a silence on the stamps as they come (the
        lasting steps so far still taken off)."""
        self.relocks += 1
        self._n[i], self._miss[i] = 0, 0
        self._first[i][:] = [t]
        self._old[i] = None


def _lock_line(rel: list[float]) -> tuple[float, float, int] | None:
    """The line through LOCK stamps (s from the first): (period s, the line at the last
    stamp's slot s, stamps fitted), or None when no period in [MIN_PERIOD_S, MAX_PERIOD_S]
    fits. A first period is the median of the intervals over one, two and three frames (a
    frame that queued behind others moves two intervals of LOCK - 1, a lost one doubles
    one; but when every other frame queues, as a 1-kHz drive's behind a 500-Hz DMU's pair
    does, 0.26 ms, the one-frame intervals alternate 1.26 / 0.74 ms and their median is
    either); each numbers the stamps' slots, and the one that puts the most stamps within
    OUTLIER_FRACTION of a period of the slots' Theil-Sen line wins (the earlier on a tie).
    Its line is the least-squares fit of those, refitted without the stamps more than 3
    robust σ off it (``_refit``)."""
    best: tuple[float, list[int], list[bool]] | None = None
    for span in (1, 2, 3):
        period = statistics.median((b - a) / span
                                   for a, b in zip(rel[:-span], rel[span:], strict=True))
        if not MIN_PERIOD_S <= period <= MAX_PERIOD_S:
            continue
        k = [math.floor(v / period + 0.5) for v in rel]
        # the slots' line by Theil-Sen (the median of the pairwise slopes): a queued frame
        # tilts a least-squares line through its neighbours, most at the window's ends
        slope = statistics.median((b - a) / (kb - ka) for (ka, a), (kb, b)
                                  in itertools.combinations(zip(k, rel, strict=True), 2)
                                  if kb != ka)
        base = statistics.median(v - j * slope for v, j in zip(rel, k, strict=True))
        keep = [abs(v - (base + j * slope)) <= OUTLIER_FRACTION * period
                for v, j in zip(rel, k, strict=True)]
        if best is None or sum(keep) > sum(best[2]):
            best = (period, k, keep)
    return None if best is None else _refit(rel, *best)


def _refit(rel: list[float], period: float, k: list[int], keep: list[bool]
           ) -> tuple[float, float, int]:
    """The least-squares line through the kept stamps at their slots ``k``, fitted again
    without those more than 3 σ off it (σ robust: 1.4826 × the kept residuals' median
    absolute deviation, at least 1 % of a period), at most three times: a frame queued
    0.26 ms behind the DMU's pair is within OUTLIER_FRACTION of a line the other frames'
    jitter tilts (0.2 ms), and fitted with them it put a young schedule's times up to 90 µs
    off (1 kHz drives, 200 Hz DMU, 20 µs of jitter); every other frame queued (500 Hz)
    spreads the residuals evenly and none goes."""
    line = (period, 0.0, 0)
    for _ in range(4):
        fit = [(j, v) for v, j, ok in zip(rel, k, keep, strict=True) if ok]
        m = len(fit)
        kk = sum(j for j, _ in fit) / m
        tt = sum(v for _, v in fit) / m
        sxx = sum((j - kk) ** 2 for j, _ in fit)
        if m >= 2 and sxx > 0.0:
            period = sum((j - kk) * (v - tt) for j, v in fit) / sxx
        line = (period, tt + (k[-1] - kk) * period, m)
        r = [v - (tt + (j - kk) * period) for v, j in zip(rel, k, strict=True)]
        kept = [x for x, ok in zip(r, keep, strict=True) if ok]
        med = statistics.median(kept)
        sigma = max(MAD_TO_SIGMA * statistics.median(abs(x - med) for x in kept),
                    0.01 * period)
        again = [ok and abs(x) <= 3.0 * sigma for x, ok in zip(r, keep, strict=True)]
        if again == keep or sum(again) < LOCK // 2:
            break
        keep = again
    return line
