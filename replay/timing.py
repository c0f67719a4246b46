"""Identifying each drive's frame latency and timestamp spread from a log.

A drive samples its encoder, then the frame waits for the bus and is stamped on reception:
the position in a frame stamped t is the wheel's angle at t - L (L the latency, varying by
σ_t from frame to frame). The feed dates it t - L₀ (the configured latency), so each
encoder innovation carries ω (L₀ - L) + ω·(its own timing error) on top of the
quantization, ω the wheel's rate relative to the body. Over a replay of part of the log:

- the latency is L = L₀ - Σ yω / Σ ω² (the innovation's regression on the wheel rate);
- the spread is what the filter itself learned of it over the pass (``KrangEkf.
  encoder_time_sigma``: y² − H P Hᵀ − σ_q² at the wheel's rate, gated updates counted, so
  it errs on the large side); the configured one for a drive whose wheel never turned fast
  enough to learn from, or when learning is off.

The latency is a lower bound of a sort: the filter absorbs part of a constant latency error
into x and ψ (the encoders are what it trusts most), so the innovations show only part of
it. The spread used to come from the regression of the residual² (r = y - ω (L₀ - L)) on
ω²; it ignores H P Hᵀ, and on 4-s logs of a flying start it gave its 20 µs floor for drives
whose frames spread by 60-100 µs: replayed with that, an encoder was gated in 6-31% of its
updates, and one run with the DMU at 200 Hz ended 4.6° RMSE off in φ (bench_real_bus,
2026-12-17).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

from estimator.ekf_kernel import SENSORS
from krang_hw.app.config import KrangConfig
from replay.engine import Replay
from replay.logs import LogFrame

__all__ = ["TimingFit", "identify_timing", "with_timing"]

MIN_RATE = 0.5  # rad/s: slower updates say nothing about timing
_SLOTS = {SENSORS.index("encoder_left"): 0, SENSORS.index("encoder_right"): 1}


@dataclass
class _Sums:
    n: int = 0
    yw: float = 0.0
    ww: float = 0.0


@dataclass
class TimingFit:
    """Per drive (left, right): identified latency s, timestamp spread s, and the number
    of updates at a wheel rate above MIN_RATE that they rest on."""

    latency_s: tuple[float, float]
    sigma_s: tuple[float, float]
    samples: tuple[int, int]
    prior_latency_s: tuple[float, float]
    sums: list[_Sums] = field(default_factory=list, repr=False)


def identify_timing(frames: Iterable[LogFrame], config: KrangConfig,
                    seconds: float = 20.0) -> TimingFit:
    """Replay the first ``seconds`` of ``frames`` with the configured timing and fit each
    drive's latency and spread from the encoder innovations (module docstring)."""
    rep = Replay(config)
    sums = [_Sums(), _Sums()]
    model = rep.feed.ekf.model
    for lf in frames:
        if rep.t0 is not None and lf.frame.timestamp - rep.t0 > seconds:
            break
        before = rep.feed.last_update
        rep.frame(lf)
        r = rep.feed.last_update
        if r is None or r is before:
            continue
        x = rep.feed.ekf.x
        for slot, _nis, accepted in r.outcomes():
            side = _SLOTS.get(slot)
            if side is None or not accepted:
                continue
            w = model.wheel_rates(x[3], x[4], x[5])[side]
            if abs(w) < MIN_RATE:
                continue
            y = float(r.innovation(slot)[0][0])
            s = sums[side]
            s.n += 1
            s.yw += y * w
            s.ww += w * w
    tn = rep.feed.ekf.tuning
    learned = rep.feed.ekf.encoder_time_sigma()
    lat, sig = [], []
    for side, s in enumerate(sums):
        l0 = float(tn.encoder_latency_s[side])
        lat.append(l0 if s.n < 200 else float(min(2e-3, max(0.0, l0 - s.yw / s.ww))))
        sig.append(learned[side] if learned[side] is not None
                   else float(tn.encoder_time_sigma_s[side]))
    return TimingFit((lat[0], lat[1]), (sig[0], sig[1]), (sums[0].n, sums[1].n),
                     (float(tn.encoder_latency_s[0]), float(tn.encoder_latency_s[1])), sums)


def with_timing(config: KrangConfig, fit: TimingFit) -> KrangConfig:
    """``config`` with the identified encoder latencies and spreads in [estimator]."""
    return config.with_estimator({"encoder_latency_s": list(fit.latency_s),
                                  "encoder_time_sigma_s": list(fit.sigma_s)})
