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

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from estimator.ekf_kernel import SENSOR_DIMS, SENSORS
from krang_hw.app.config import KrangConfig
from krang_hw.app.estimation import FrameEstimator
from krang_hw.app.feed import EstimatorFeed
from krang_hw.bus_timing import frame_bits_worst, load_percent
from krang_hw.protocol import Side
from krang_hw.startup import DriveConstants
from replay.logs import LogFrame

__all__ = ["CSV_COLUMNS", "STATE_COLUMNS", "IdStats", "Replay", "Row", "SensorStats", "TimeBins"]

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
        from scipy.stats import chi2

        n = max(1, self.nis_finite)
        lo, hi = chi2.ppf([(1 - level) / 2, (1 + level) / 2], n * self.dof)
        return float(lo / n), float(hi / n)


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
                 begin_seq: int | None = None, start_after_seq: int | None = None) -> None:
        """``constants``: the drives' (default: the configuration's, said in
        ``assumed_constants``); ``begin_seq``/``start_after_seq``: a daemon log's frame
        sequence numbers where its estimator began and where it left the stand."""
        cfg = config or KrangConfig.default()
        self.config = cfg
        dt = cfg.drivetrain()
        self.assumed_constants = [] if constants is not None else [Side.LEFT, Side.RIGHT]
        if constants is None:
            constants = DriveConstants(dt.k_p, dt.switching_frequency_hz, dt.k_i)
        self.est = FrameEstimator(cfg, start=start, constants=constants)
        self.constants = self.est.constants[Side.LEFT]
        self.proto = self.est.proto
        self.feed: EstimatorFeed = self.est.feed
        if start == "stand" and start_after_seq is None:
            self.feed.auto_start = True  # no one to call start(): as soon as it is ready
        self.begin_seq = begin_seq
        self.start_after_seq = start_after_seq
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

    def frame(self, lf: LogFrame) -> Row | None:
        """One frame of the log; returns the new estimate when the frame completed an IMU
        update."""
        f = lf.frame
        if self.t0 is None:
            self.t0 = f.timestamp
        t_rel = f.timestamp - self.t0
        self.t_last = t_rel
        self.directions["unknown" if lf.tx is None else "tx" if lf.tx else "rx"] += 1
        st = self.ids.get(f.can_id)
        if st is None:
            st = self.ids[f.can_id] = IdStats()
        bits = _BITS[min(len(f.data), 8)]
        st.add(t_rel, bits)
        self.bins_bits.add(t_rel, bits)
        if self.begin_seq is not None and (lf.seq is None or lf.seq < self.begin_seq):
            return None
        step = self.est.frame(f)
        if step.started:
            self.started_at = t_rel
        for r in step.updates:
            for slot, nis, accepted in r.outcomes():
                self.sensors[SENSORS[slot]].add(t_rel, nis, accepted)
                if self.on_update is not None:
                    y, s = r.innovation(slot)
                    self.on_update(SENSORS[slot], f.timestamp, y, s, nis, accepted)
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
                "sensors": sensors, "ids": ids, "bus_load_percent": self.bus_load_percent(),
                "frames": dict(self.proto.frames), "malformed": dict(self.proto.malformed),
                "feed": dict(self.feed.counts), "torque": dict(self.feed.torque.counts),
                "push_alarms": self.feed.ekf.counts["push_alarms"],
                "directions": dict(self.directions)}
