"""Offline re-estimation: a log's frames through the same protocol object and the same
``EstimatorFeed`` as on the robot, on the frames' own timestamps.

A log may start mid-stream: no start-up SDO exchange (the drives' constants k_p, k_i and the
switching frequency come from the configuration, and ``assumed_constants`` says so), no
standing phase (the feed starts flying unless told otherwise). The host's own current
commands in the log are the EKF's torque input; without them the drives' measured currents
serve, as on the robot.

Everything here is a pure function of the frames: two replays of one log give identical
rows. Statistics (per-sensor NIS and gating, frame rates, gaps and jitter per COB-ID, bus
load) are kept in fixed-size accumulators plus series decimated for the report.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from estimator.ekf import mean_nis_band
from estimator.ekf_kernel import SENSOR_DIMS, SENSORS
from krang_hw.app.config import KrangConfig
from krang_hw.app.estimation import FrameEstimator
from krang_hw.app.feed import EstimatorFeed
from krang_hw.bus_timing import frame_bits_worst, load_percent
from krang_hw.frames import Frame
from krang_hw.protocol import KrangProtocol, Side
from krang_hw.startup import DriveConstants
from replay.logs import LogFrame

if TYPE_CHECKING:
    from estimator.ekf import UpdateResults
    from replay.bulk import FrameChunk

__all__ = ["CSV_COLUMNS", "STATE_COLUMNS", "IdStats", "Replay", "Row", "RowBlock", "SensorStats",
           "TimeBins"]

Vec = NDArray[np.float64]
STATE_COLUMNS = ("t", "x", "psi", "phi", "xdot", "psidot", "phidot", "sigma_x", "sigma_psi",
                 "sigma_phi", "sigma_xdot", "sigma_psidot", "sigma_phidot")
CSV_COLUMNS = (*STATE_COLUMNS, "ok")
BIN_S = 0.1  # s, the report's time bins at first
_BITS = tuple(frame_bits_worst(n) for n in range(9))  # bit times of a frame by data length
MAX_BINS = 4_000  # bins kept per statistic: beyond, neighbours merge and the width doubles
MAX_SERIES = 20_000  # rows kept for the report's state plots


class TimeBins:
    """Sums over time bins of ``width`` s (BIN_S at first), at most MAX_BINS of them: when
    a new bin would make one more, pairs of neighbours merge and the width doubles, so a
    statistic's memory is bounded for any log length and its bins still span the log."""

    __slots__ = ("_last", "_last_k", "bins", "n", "width")

    def __init__(self, n: int) -> None:
        self.n = n  # values summed per bin
        self.width = BIN_S
        self.bins: dict[int, list[float]] = {}
        self._last_k: int | None = None  # the bin of the last add, and its sums
        self._last: list[float] = []

    def add(self, t: float, *values: float) -> None:
        k = int(t // self.width)
        if k == self._last_k:  # most adds land in the bin of the one before
            b = self._last
            for i, v in enumerate(values):
                b[i] += v
            return
        b = self.bins.get(k)
        if b is None:
            if len(self.bins) >= MAX_BINS:
                self._merge()
                k = int(t // self.width)
                b = self.bins.get(k)
            if b is None:
                b = self.bins[k] = [0.0] * self.n
        self._last_k, self._last = k, b
        for i, v in enumerate(values):
            b[i] += v

    def add_many(self, t: NDArray[np.float64], *values: NDArray[np.float64]) -> None:
        """``add`` for arrays of times and values: the sums of each bin's share added at
        once (the report's bins; equal to adding one by one up to rounding)."""
        if not len(t):
            return
        keys = np.floor(t / self.width)
        uniq, first, inv = np.unique(keys, return_index=True, return_inverse=True)
        sums = [np.bincount(inv, weights=v, minlength=len(uniq)) for v in values]
        for j in range(len(uniq)):
            self.add(float(t[first[j]]), *(float(c[j]) for c in sums))

    def _merge(self) -> None:
        merged: dict[int, list[float]] = {}
        for k, vals in self.bins.items():
            m = merged.setdefault(k // 2, [0.0] * self.n)
            for i, v in enumerate(vals):
                m[i] += v
        self.bins = merged
        self.width *= 2.0
        self._last_k = None

    def series(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(bin start times s (N,), sums (N, n)) in time order."""
        keys = sorted(self.bins)
        return (np.array(keys, dtype=float) * self.width,
                np.array([self.bins[k] for k in keys], dtype=float).reshape(len(keys), self.n))


@dataclass(frozen=True, slots=True)
class Row:
    """One estimate, at an IMU update: ``t`` s from the log's first frame, the state
    (x, ψ, φ, ẋ, ψ̇, φ̇) m, rad, rad, m/s, rad/s, rad/s and its σ, the filter's health."""

    t: float
    state: Vec
    sigma: Vec
    ok: bool
    torque_source: str
    t_frame: float = math.nan  # s, the frame clock (absolute, as logged)


@dataclass(frozen=True)
class RowBlock:
    """Consecutive estimates of the batched replay, as arrays: ``t`` (n,) s from the log's
    first frame, ``t_frame`` (n,) s the frame clock, ``state`` and ``sigma`` (n, 6) as in
    ``Row``, ``ok`` (n,) bool and ``torque_source`` (n,) str."""

    t: NDArray[np.float64]
    t_frame: NDArray[np.float64]
    state: NDArray[np.float64]
    sigma: NDArray[np.float64]
    ok: NDArray[np.bool_]
    torque_source: NDArray[np.str_]

    def __len__(self) -> int:
        return len(self.t)

    def row(self, k: int) -> Row:
        return Row(float(self.t[k]), self.state[k].copy(), self.sigma[k].copy(),
                   bool(self.ok[k]), str(self.torque_source[k]), float(self.t_frame[k]))


@dataclass
class SensorStats:
    """One sensor's updates: counts, NIS sum, and time bins of (updates, gated, NIS sum)
    for the report."""

    name: str
    dof: int
    updates: int = 0
    gated: int = 0
    nis_sum: float = 0.0
    nis_finite: int = 0
    bins: TimeBins = field(default_factory=lambda: TimeBins(3))

    def add(self, t: float, nis: float, accepted: bool) -> None:
        self.updates += 1
        if not accepted:
            self.gated += 1
        if math.isfinite(nis):
            self.nis_sum += nis
            self.nis_finite += 1
        self.bins.add(t, 1.0, 0.0 if accepted else 1.0, nis if math.isfinite(nis) else 0.0)

    @property
    def mean_nis(self) -> float:
        return self.nis_sum / self.nis_finite if self.nis_finite else math.nan

    @property
    def gated_fraction(self) -> float:
        return self.gated / self.updates if self.updates else 0.0

    def nis_band(self, level: float = 0.95) -> tuple[float, float]:
        """The band the mean NIS of ``nis_finite`` independent updates falls in with
        probability ``level`` when the filter is consistent (χ²(N·dof)/N)."""
        return mean_nis_band(max(1, self.nis_finite), self.dof, level)


@dataclass
class IdStats:
    """Frames of one COB-ID: count, span, inter-arrival statistics, bit times."""

    count: int = 0
    first: float = math.nan
    last: float = math.nan
    dt_sum: float = 0.0
    dt_sq: float = 0.0
    max_gap: float = 0.0
    bits: int = 0

    def add(self, t: float, bits: int) -> None:
        """A frame at ``t`` s of ``bits`` bit times (``frame_bits_worst``)."""
        if self.count:
            dt = t - self.last
            self.dt_sum += dt
            self.dt_sq += dt * dt
            self.max_gap = max(self.max_gap, dt)
        else:
            self.first = t
        self.count += 1
        self.last = t
        self.bits += bits

    @property
    def rate_hz(self) -> float:
        span = self.last - self.first
        return (self.count - 1) / span if self.count > 1 and span > 0 else 0.0

    @property
    def jitter_s(self) -> float:
        """Standard deviation of the inter-arrival time, s."""
        n = self.count - 1
        if n < 2:
            return 0.0
        mean = self.dt_sum / n
        return math.sqrt(max(0.0, self.dt_sq / n - mean * mean))


class Replay:
    """Frames in (``frame``), estimates out. ``start``: the feed's start mode ("flying" by
    default: a log has no stand to wait for; "auto"; "stand" needs a standstill)."""

    def __init__(self, config: KrangConfig | None = None, start: str = "flying",
                 decimate: int = 10,
                 constants: DriveConstants | dict[Side, DriveConstants] | None = None,
                 begin_seq: int | None = None, start_after_seq: int | None = None,
                 clock_shifts: dict[int, float] | None = None) -> None:
        """``constants``: the drives' (default: the configuration's, said in
        ``assumed_constants``); ``begin_seq``/``start_after_seq``: a daemon log's frame
        sequence numbers where its estimator began and where it left the stand."""
        cfg = config or KrangConfig.default()
        self.config = cfg
        dt = cfg.drivetrain()
        assumed = DriveConstants(dt.k_p, dt.switching_frequency_hz, dt.k_i)
        if isinstance(constants, DriveConstants):
            constants = {Side.LEFT: constants, Side.RIGHT: constants}
        given = dict(constants or {})
        # a drive the caller has no constants for (a log without its start-up) takes the
        # configuration's
        self.assumed_constants = [side for side in Side if side not in given]
        constants = {side: given.get(side, assumed) for side in Side}
        self.est = FrameEstimator(cfg, start=start, constants=constants)
        self.constants = self.est.constants[Side.LEFT]
        self.feed: EstimatorFeed = self.est.feed
        if start == "stand" and start_after_seq is None:
            self.feed.auto_start = True  # no one to call start(): as soon as it is ready
        self.begin_seq = begin_seq
        self.start_after_seq = start_after_seq
        # a daemon log's steps forward of the wall clock: frame seq → s (frame_clock)
        self.clock_shifts = dict(clock_shifts or {})
        self.sensors = {n: SensorStats(n, SENSOR_DIMS[i]) for i, n in enumerate(SENSORS)}
        self.ids: dict[int, IdStats] = {}
        self.t0: float | None = None
        self.t_last = 0.0
        self.rows = 0
        self.decimate = decimate
        # every decimate-th row, for the report; at most MAX_SERIES of them: when full, every
        # other one is dropped and the step doubles, so memory stays bounded for any length
        self.series: list[Row] = []
        self.bins_bits = TimeBins(1)  # bit times on the bus
        self.started_at: float | None = None
        self.directions = {"tx": 0, "rx": 0, "unknown": 0}
        # called for every sensor update: (sensor, t s absolute, y, S diagonal, NIS, accepted)
        self.on_update: Callable[[str, float, Vec, Vec, float, bool], None] | None = None
        # ... and for every update, with all its sensors' results (``UpdateResults``)
        self.on_results: Callable[[UpdateResults], None] | None = None

    @property
    def proto(self) -> KrangProtocol:
        """The estimator's listening protocol (its counters), as of the last frame."""
        return self.est.proto

    def frame(self, lf: LogFrame) -> Row | None:
        """One frame of the log; returns the new estimate when the frame completed an IMU
        update."""
        f = lf.frame
        if self.t0 is None:
            self.t0 = f.timestamp
        # the estimator's frames on its clock (a host clock's step back undone), as the
        # daemon's were; the frames before a daemon log's estimator began on their stamps
        estimated = self.begin_seq is None or (lf.seq is not None and lf.seq >= self.begin_seq)
        if estimated and self.clock_shifts and lf.seq in self.clock_shifts:
            self.est.clock.shift(self.clock_shifts[lf.seq])  # as the daemon did
        t = self.est.clock.time(f.timestamp, f.can_id) if estimated else f.timestamp
        t_rel = t - self.t0
        self.t_last = t_rel
        self.directions["unknown" if lf.tx is None else "tx" if lf.tx else "rx"] += 1
        st = self.ids.get(f.can_id)
        if st is None:
            st = self.ids[f.can_id] = IdStats()
        bits = _BITS[min(len(f.data), 8)]
        st.add(t_rel, bits)
        self.bins_bits.add(t_rel, bits)
        if not estimated:
            return None
        step = self.est.frame(f, t)
        if step.started:
            self.started_at = t_rel
        for r in step.updates:
            if self.on_results is not None:
                self.on_results(r)
            for slot, nis, accepted in r.outcomes():
                self.sensors[SENSORS[slot]].add(t_rel, nis, accepted)
                if self.on_update is not None:
                    y, s = r.innovation(slot)
                    self.on_update(SENSORS[slot], t, y, s, nis, accepted)
        row = self._row() if step.imu_update else None
        if lf.seq is not None and lf.seq == self.start_after_seq and self.est.start():
            self.started_at = t_rel
        return row

    def _row(self) -> Row:
        est = self.feed.estimate()
        assert est is not None and self.t0 is not None
        ok = self.est.ok()
        row = Row(est.t - self.t0, est.state, est.sigma, ok, est.torque_source, est.t)
        if self.rows % self.decimate == 0:
            self.series.append(row)
            if len(self.series) > MAX_SERIES:
                self.series = self.series[::2]
                self.decimate *= 2
        self.rows += 1
        return row

    def run(self, frames: Iterable[LogFrame], t_from: float | None = None,
            t_to: float | None = None, on_row: Callable[[Row], None] | None = None,
            progress: Callable[[float], None] | None = None) -> None:
        """Replay ``frames``; ``t_from``/``t_to`` s from the log's first frame limit what
        is estimated (the estimator starts at ``t_from``)."""
        for lf in frames:
            if self.t0 is None:
                self.t0 = lf.frame.timestamp
            t_rel = lf.frame.timestamp - self.t0
            if t_from is not None and t_rel < t_from:
                continue
            if t_to is not None and t_rel > t_to:
                break
            row = self.frame(lf)
            if row is not None and on_row is not None:
                on_row(row)
            if progress is not None:
                progress(t_rel)

    def run_batched(self, chunks: Iterable[FrameChunk], t_from: float | None = None,
                    t_to: float | None = None, on_rows: Callable[[RowBlock], None] | None = None,
                    progress: Callable[[float], None] | None = None) -> None:
        """``run`` on chunks of frames (``replay.bulk.read_chunks``) through the compiled
        loop of ``replay.batch``: the same estimates bit for bit, the same summary, about
        ten times faster. Estimates come in blocks (``on_rows``); ``on_update`` is not
        called (use ``run`` for per-update innovations)."""
        _Batched(self).run(chunks, t_from, t_to, on_rows, progress)

    # --- summary ---
    def bus_load_percent(self) -> float:
        span = self.t_last - (min((s.first for s in self.ids.values()), default=0.0))
        bits = sum(s.bits for s in self.ids.values())
        return load_percent(bits, span, float(self.config.tables["bus"]["bitrate"]))

    def summary(self) -> dict[str, object]:
        """Everything the report and the closing line say, as plain data."""
        sensors = {}
        for n, s in self.sensors.items():
            if not s.updates:
                continue
            lo, hi = s.nis_band()
            sensors[n] = {"updates": s.updates, "gated": s.gated,
                          "gated_fraction": s.gated_fraction, "mean_nis": s.mean_nis,
                          "nis_band_95": (lo, hi), "dof": s.dof,
                          "recoveries": self.feed.ekf.recoveries.get(n, 0)}
        ids = {f"0x{cid:03X}": {"frames": s.count, "rate_hz": s.rate_hz,
                                "jitter_s": s.jitter_s, "max_gap_s": s.max_gap}
               for cid, s in sorted(self.ids.items())}
        return {"duration_s": self.t_last, "rows": self.rows,
                "start_kind": self.feed.start_kind, "started_at_s": self.started_at,
                "assumed_constants": [s.value for s in self.assumed_constants],
                "constants": {"k_p": self.constants.k_p, "k_s": self.constants.k_s,
                              "k_i": self.constants.k_i},
                "drive_constants": {side.value: {"k_p": c.k_p, "k_s": c.k_s, "k_i": c.k_i}
                                    for side, c in self.est.constants.items()},
                "sensors": sensors, "ids": ids, "bus_load_percent": self.bus_load_percent(),
                "frames": dict(self.proto.frames), "malformed": dict(self.proto.malformed),
                "feed": dict(self.feed.counts), "torque": dict(self.feed.torque.counts),
                "push_alarms": self.feed.ekf.counts["push_alarms"],
                "torque_noise_scale": self.feed.ekf.torque_noise_scale,
                "clock_steps": [{"at_s": at - (self.t0 or 0.0), "step_s": step}
                                for at, step in self.est.clock.steps],
                "frame_schedule": self.est.clock.schedule.report(),
                "directions": dict(self.directions)}


ROW_CAP = 4096  # estimates per block of the batched replay


class _Batched:
    """``Replay.run_batched``: the compiled loop's arrays, the frames it hands back to
    Python, and the statistics written back into the ``Replay``'s objects."""

    def __init__(self, rep: Replay) -> None:
        from replay import batch as B

        self.B = B
        self.rep = rep
        self.ps = rep.est.ps  # the protocol's state, shared with the estimator's Python path
        self.bits = np.array(_BITS, dtype=np.int64)
        # per standard ID (a log reader never gives another: Frame holds 11-bit IDs)
        self.id_i = np.zeros((B.N_IDS, 2), dtype=np.int64)
        self.id_f = np.zeros((B.N_IDS, 5))
        for k, st in rep.ids.items():
            self.id_i[k] = st.count, st.bits
            self.id_f[k] = st.first, st.last, st.dt_sum, st.dt_sq, st.max_gap
        d = rep.directions
        self.dirs = np.array([d["unknown"], d["rx"], d["tx"]], dtype=np.int64)
        self.ss_i = np.zeros((len(SENSORS), 3), dtype=np.int64)
        self.ss_f = np.zeros(len(SENSORS))
        for i, n in enumerate(SENSORS):
            s = rep.sensors[n]
            self.ss_i[i] = s.updates, s.gated, s.nis_finite
            self.ss_f[i] = s.nis_sum
        self.rs = np.array([math.nan if rep.t0 is None else rep.t0, 0.0, 0.0])
        self.rows_t = np.empty(ROW_CAP)
        self.rows_x, self.rows_sig = np.empty((ROW_CAP, 6)), np.empty((ROW_CAP, 6))
        self.rows_ok = np.empty(ROW_CAP, dtype=np.int64)
        self.rows_src = np.empty(ROW_CAP, dtype=np.int64)
        self.ev = np.zeros(12)
        self.sources = np.array(B.cyc.SOURCES)

    def run(self, chunks: Iterable[FrameChunk], t_from: float | None, t_to: float | None,
            on_rows: Callable[[RowBlock], None] | None,
            progress: Callable[[float], None] | None) -> None:
        rep = self.rep
        for ch in chunks:
            if not ch.n:
                continue
            if rep.t0 is None:
                rep.t0 = float(ch.t[0])
                self.rs[0] = rep.t0
            t, cid, dlc, data, tx, seq = ch.t, ch.can_id, ch.dlc, ch.data, ch.tx, ch.seq
            ended = False
            if t_from is not None or t_to is not None:
                t_rel = t - rep.t0
                keep = np.ones(len(t), dtype=bool)
                if t_to is not None:
                    over = np.flatnonzero(t_rel > t_to)
                    if len(over):
                        keep[over[0]:] = False
                        ended = True
                if t_from is not None:
                    keep &= t_rel >= t_from
                if not keep.all():
                    idx = np.flatnonzero(keep)
                    t, cid, dlc, data, tx, seq = (a[idx] for a in (t, cid, dlc, data, tx, seq))
            if len(t):
                self._chunk(t, cid, dlc, data, tx, seq, on_rows)
                if progress is not None:
                    progress(float(t[-1]) - rep.t0)
            if ended:
                break
        self._write_back()

    def _chunk(self, t: NDArray[np.float64], cid: NDArray[np.int64], dlc: NDArray[np.int64],
               data: NDArray[np.uint8], tx: NDArray[np.int64], seq: NDArray[np.int64],
               on_rows: Callable[[RowBlock], None] | None) -> None:
        B, rep, n = self.B, self.rep, len(t)
        # a daemon log's frames before its estimator began count, but are not estimated
        est_mask = (np.ones(n, dtype=bool) if rep.begin_seq is None
                    else seq >= max(rep.begin_seq, 0))
        t = self._clock_times(t, cid, seq, est_mask)
        stop_at = -1
        if rep.start_after_seq is not None:
            hit = np.flatnonzero((seq == rep.start_after_seq) & est_mask)
            stop_at = int(hit[0]) if len(hit) else -1
        fb_t, fb_bits = np.zeros(n), np.zeros(n, dtype=np.int64)
        up_t, up_nis = np.empty(2 * n + 4), np.empty(2 * n + 4)
        up_slot, up_gated = np.empty(2 * n + 4, dtype=np.int64), np.empty(2 * n + 4, dtype=np.int64)
        feed, ps = rep.feed, self.ps
        ts, ti = feed.torque.ts, feed.torque.ti
        i = 0
        while i < n:
            e = feed.ekf.kernel_arrays()
            i, why = B.run_chunk(t, cid, dlc, data, tx, est_mask, i, stop_at, ps.routes,
                                 ps.scales, ps.pi, ps.pf, B.ST_MASK, B.ST_VALUE, B.FAULT,
                                 self.bits, e, ts, ti, feed.ff, feed.fc, self.rs, self.id_i,
                                 self.id_f, self.dirs, self.ss_i, self.ss_f, fb_t, fb_bits,
                                 up_t, up_slot, up_gated, up_nis, self.rows_t, self.rows_x,
                                 self.rows_sig, self.rows_ok, self.rows_src, self.ev)
            self._flush(on_rows, up_t, up_slot, up_gated, up_nis)
            if why == B.DONE:
                break
            if why in (B.PYTHON_FRAME, B.PYTHON_DECODE):
                self._python_frame(i, t, cid, dlc, data, tx, seq, est_mask, fb_t, fb_bits,
                                   up_t, up_slot, up_gated, up_nis,
                                   stats=why == B.PYTHON_FRAME)
                i += 1
            elif why == B.PYTHON_EVENT:
                self._python_event(float(t[i]) - rep.t0)
                self._maybe_leave_stand(i, stop_at, float(t[i]) - rep.t0)
                i += 1
            elif why == B.STOP_AFTER:
                self._maybe_leave_stand(i - 1, stop_at, float(t[i - 1]) - rep.t0)
        self._flush(on_rows, up_t, up_slot, up_gated, up_nis)
        rep.est.frames += int(est_mask.sum())  # as FrameEstimator.frame counts them
        rep.t_last = float(fb_t[n - 1]) if n else rep.t_last
        rep.bins_bits.add_many(fb_t, fb_bits.astype(float))

    def _clock_times(self, t: NDArray[np.float64], cid: NDArray[np.int64],
                     seq: NDArray[np.int64],
                     est_mask: NDArray[np.bool_]) -> NDArray[np.float64]:
        """The estimator's frames on its clock, as ``Replay.frame`` puts them one by one
        (``frame_clock``): the logged shifts applied before their frames."""
        clock, shifts = self.rep.est.clock, self.rep.clock_shifts
        if est_mask.all() and not shifts:
            return clock.times(t, cid)
        idx = np.flatnonzero(est_mask)
        if not len(idx):
            return t
        cuts = {k for k, i in enumerate(idx) if int(seq[i]) in shifts} if shifts else set()
        out = t.copy()
        for a, b in itertools.pairwise(sorted({0, len(idx), *cuts})):
            if a in cuts:
                clock.shift(shifts[int(seq[idx[a]])])
            out[idx[a:b]] = clock.times(t[idx[a:b]], cid[idx[a:b]])
        return out

    def _maybe_leave_stand(self, i: int, stop_at: int, t_rel: float) -> None:
        if i == stop_at and self.rep.est.start():
            self.rep.started_at = t_rel

    def _python_frame(self, i: int, t: NDArray[np.float64], cid: NDArray[np.int64],
                      dlc: NDArray[np.int64], data: NDArray[np.uint8], tx: NDArray[np.int64],
                      seq: NDArray[np.int64], est_mask: NDArray[np.bool_],
                      fb_t: NDArray[np.float64],
                      fb_bits: NDArray[np.int64], up_t: NDArray[np.float64],
                      up_slot: NDArray[np.int64], up_gated: NDArray[np.int64],
                      up_nis: NDArray[np.float64], stats: bool) -> None:
        """Frame ``i`` through ``FrameEstimator.frame`` (KrangProtocol + EstimatorFeed), the
        protocol's state copied in and back."""
        B, rep = self.B, self.rep
        f = Frame(int(cid[i]), bytes(data[i, :dlc[i]]), float(t[i]))  # t: the clock's
        assert rep.t0 is not None
        t_rel = f.timestamp - rep.t0
        if stats:
            fb_t[i] = t_rel
            fb_bits[i] = B.frame_stats(f.can_id, t_rel, len(f.data), int(tx[i]),
                                       self.bits, self.id_i, self.id_f, self.dirs)
            if not est_mask[i]:
                return
        step = rep.est.frame(f, f.timestamp)  # its stamp went through the clock already
        rep.est.frames -= 1  # counted with the chunk
        if step.started:
            rep.started_at = t_rel
        for r in step.updates:
            B.record_update(r._out, t_rel, self.ss_i, self.ss_f, up_t, up_slot, up_gated,
                            up_nis, self.rs)
        if step.imu_update:
            feed = rep.feed
            B.push_row(feed.ekf.kernel_arrays(), feed.ff, feed.torque.ti, self.rs, self.rows_t,
                       self.rows_x, self.rows_sig, self.rows_ok, self.rows_src)
        if rep.start_after_seq is not None and int(seq[i]) == rep.start_after_seq:
            self._maybe_leave_stand(0, 0, t_rel)

    def _python_event(self, t_rel: float) -> None:
        """The event the compiled loop decoded before the filter runs: to the feed's
        initialization, as an Event object."""
        from krang_hw.app.frame_kernel import event_of

        ev, feed = self.ev, self.rep.feed
        obj = event_of(int(ev[0]), float(ev[2]), ev[3:12])
        was = feed.initialized
        feed.before_init(obj)  # feed_event has run on it already
        if not was and feed.initialized:
            self.rep.started_at = t_rel

    def _flush(self, on_rows: Callable[[RowBlock], None] | None, up_t: NDArray[np.float64],
               up_slot: NDArray[np.int64], up_gated: NDArray[np.int64],
               up_nis: NDArray[np.float64]) -> None:
        rep, rs = self.rep, self.rs
        r = int(rs[1])
        if r:
            assert rep.t0 is not None
            t_frame = self.rows_t[:r].copy()
            block = RowBlock(t_frame - rep.t0, t_frame, self.rows_x[:r].copy(),
                             self.rows_sig[:r].copy(), self.rows_ok[:r] != 0,
                             self.sources[self.rows_src[:r]])
            # every decimate-th row for the report, as Replay._row keeps them
            k = (-rep.rows) % rep.decimate
            while k < r:
                rep.series.append(block.row(k))
                if len(rep.series) > MAX_SERIES:
                    rep.series = rep.series[::2]
                    rep.decimate *= 2
                k += rep.decimate - (rep.rows + k) % rep.decimate
            rep.rows += r
            rs[1] = 0
            if on_rows is not None:
                on_rows(block)
        u = int(rs[2])
        if u:
            for slot, name in enumerate(SENSORS):
                m = up_slot[:u] == slot
                if m.any():
                    rep.sensors[name].bins.add_many(up_t[:u][m], np.ones(int(m.sum())),
                                                    up_gated[:u][m].astype(float),
                                                    up_nis[:u][m])
            rs[2] = 0

    def _write_back(self) -> None:
        """The arrays' statistics into the Replay's objects (its summary reads those)."""
        rep = self.rep
        self.ps.store()
        for k in np.flatnonzero(self.id_i[:, 0]):
            cid = int(k)
            st = rep.ids.get(cid)
            if st is None:
                st = rep.ids[cid] = IdStats()
            st.count, st.bits = int(self.id_i[k, 0]), int(self.id_i[k, 1])
            st.first, st.last, st.dt_sum, st.dt_sq, st.max_gap = (float(v) for v in
                                                                  self.id_f[k])
        rep.directions.update(unknown=int(self.dirs[0]), rx=int(self.dirs[1]),
                              tx=int(self.dirs[2]))
        for i, n in enumerate(SENSORS):
            s = rep.sensors[n]
            s.updates, s.gated, s.nis_finite = (int(v) for v in self.ss_i[i])
            s.nis_sum = float(self.ss_f[i])

