"""Identifying each drive's frame latency and timestamp spread from a log.

A drive samples its encoder, then the frame waits for the bus and is stamped on reception:
the position in a frame stamped t is the wheel's angle at t - L (L the latency, varying by
σ_t from frame to frame). The feed dates it t - L₀ (the configured latency), so each
encoder innovation carries ω (L₀ - L) + ω·(its own timing error) on top of the
quantization, ω the wheel's rate relative to the body. Over a replay of part of the log:

- the latency is L = L₀ - Σ yω / Σ ω² (the innovation's regression on the wheel rate);
- the spread is the slope b of the regression of the residual² on ω² (residual
  r = y - ω (L₀ - L)): σ_t² = b.

Both are lower bounds of a sort: the filter absorbs part of a constant latency error into
x and ψ (the encoders are what it trusts most), so the innovations show only part of it.
The identified σ_t is floored at ``MIN_SIGMA_S`` (the host's own timestamp jitter).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field, replace

from estimator.ekf_kernel import SENSORS
from krang_hw.app.config import KrangConfig
from replay.engine import Replay
from replay.logs import LogFrame

__all__ = ["TimingFit", "identify_timing", "with_timing"]

MIN_SIGMA_S = 2e-5
MIN_RATE = 0.5  # rad/s: slower updates say nothing about timing
_SLOTS = {SENSORS.index("encoder_left"): 0, SENSORS.index("encoder_right"): 1}


@dataclass
class _Sums:
    n: int = 0
    yw: float = 0.0
    ww: float = 0.0
    yy: float = 0.0
    yyww: float = 0.0
    yw3: float = 0.0
    w4: float = 0.0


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
            s.yy += y * y
            s.yyww += y * y * w * w
            s.yw3 += y * w**3
            s.w4 += w**4
    tn = rep.feed.ekf.tuning
    lat, sig = [], []
    for side, s in enumerate(sums):
        l0 = float(tn.encoder_latency_s[side])
        if s.n < 200:
            lat.append(l0)
            sig.append(float(tn.encoder_time_sigma_s[side]))
            continue
        d = s.yw / s.ww
        lat.append(float(min(2e-3, max(0.0, l0 - d))))
        # regression of r² on u = ω²: Σr² and Σr²u from the sums with r = y - d ω
        r2 = s.yy - 2 * d * s.yw + d * d * s.ww
        r2u = s.yyww - 2 * d * s.yw3 + d * d * s.w4
        n, su, suu = s.n, s.ww, s.w4
        den = n * suu - su * su
        b = (n * r2u - r2 * su) / den if den > 0 else 0.0
        sig.append(float(max(MIN_SIGMA_S, math.sqrt(max(b, 0.0)))))
    return TimingFit((lat[0], lat[1]), (sig[0], sig[1]), (sums[0].n, sums[1].n),
                     (float(tn.encoder_latency_s[0]), float(tn.encoder_latency_s[1])), sums)


def with_timing(config: KrangConfig, fit: TimingFit) -> KrangConfig:
    """``config`` with the identified encoder latencies and spreads in [estimator]."""
    import copy

    tables = copy.deepcopy(config.tables)
    tables["estimator"]["encoder_latency_s"] = list(fit.latency_s)
    tables["estimator"]["encoder_time_sigma_s"] = list(fit.sigma_s)
    return replace(config, tables=tables)
