"""Identifying the EKF's process noise from a log: the torque disturbance's levels and
correlation time and the push's quiet spread, by the likelihood of the innovations.

Every sensor's innovation y, with the covariance S the filter predicted for it, has the
Gaussian log-likelihood -(yᵀS⁻¹y + log det 2πS) / 2. Summed over a replay (the sensors'
cross terms left out: a composite likelihood) it says how well a noise model explains the
log: too much process noise spreads S wider than the innovations (their NIS below the
dof, the rates following the gyro's noise), too little narrows it. ``identify_noise`` moves
one key at a time by a factor up or down and keeps a step that makes the log likelier, as
long as every sensor's mean NIS stays inside (or comes closer to) its 95 % band; a robot
whose innovations call for more noise gets more, one that calls for less gets less.

The defaults were found by the same score over a grid of these keys on krang-drive-1
(docs/results.md, "The process noise from krang-drive-1"); this search is local, so two
starts can end at different points of similar likelihood. It needs some driving in the
log: a robot standing still says little about the terms that scale with the torque. Some
model errors do not show in the innovations at all (a centre of mass higher than the
model's: docs/results.md), and no noise search finds those. The alarm's levels during a shove
(push_alarm_gain × push_sigma², push_alarm_torque_gain × torque_abs_sigma) are kept as
the spreads move, so a shove is followed as before.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass

from estimator.ekf import UpdateResults
from estimator.ekf_kernel import SENSOR_DIMS, SENSORS
from krang_hw.app.config import KrangConfig
from replay.engine import Replay, SensorStats
from replay.logs import LogFrame

__all__ = ["NOISE_KEYS", "NoiseFit", "NoiseScore", "identify_noise", "score_noise",
           "with_noise"]

# the [estimator] keys searched, each on a log scale
NOISE_KEYS = ("torque_abs_sigma", "torque_rel_sigma", "torque_common_sigma", "torque_corr_s",
              "push_sigma")
BAND = 0.95
SETTLE_S = 2.0  # s after the filter's start before the innovations count


@dataclass(frozen=True)
class NoiseScore:
    """One replay's verdict on a noise model: the log-likelihood of its accepted
    innovations (nats), each sensor's mean NIS and its 95 % band, and how far outside
    their bands the sensors are together (each one's distance past its band's edge in
    half-widths of that band; 0 when all are inside)."""

    loglik: float
    nis: dict[str, float]
    band: dict[str, tuple[float, float]]
    violation: float

    def better_than(self, other: NoiseScore) -> bool:
        """Inside the bands beats outside; then closer to them; then likelier."""
        if (self.violation == 0.0) != (other.violation == 0.0):
            return self.violation == 0.0
        if self.violation != other.violation and other.violation > 0.0:
            return self.violation < other.violation
        return self.loglik > other.loglik


@dataclass(frozen=True)
class NoiseFit:
    """The identified noise ([estimator] key → value), its score, the configured values'
    score, and how many replays the search took."""

    values: dict[str, float]
    score: NoiseScore
    prior_values: dict[str, float]
    prior_score: NoiseScore
    replays: int


def with_noise(config: KrangConfig, values: dict[str, float]) -> KrangConfig:
    """``config`` with ``values`` in [estimator], the push alarm's levels kept: its push
    noise push_alarm_gain × push_sigma² and its torque spread push_alarm_torque_gain ×
    torque_abs_sigma stay what ``config`` gives them."""
    tn = config.ekf_tuning()
    est = {k: float(v) for k, v in values.items()}
    if "push_sigma" in values:
        est["push_alarm_gain"] = tn.push_alarm_gain * (tn.push_sigma / values["push_sigma"]) ** 2
    if "torque_abs_sigma" in values:
        est["push_alarm_torque_gain"] = (tn.push_alarm_torque_gain * tn.torque_abs_sigma
                                         / values["torque_abs_sigma"])
    return config.with_estimator(est)


def score_noise(frames: Iterable[LogFrame], config: KrangConfig,
                seconds: float | None = None, settle_s: float = SETTLE_S) -> NoiseScore:
    """Replay ``frames`` (the first ``seconds`` s, or all) with ``config`` from a flying
    start and score its innovations from ``settle_s`` after the start on (``NoiseScore``;
    a flying start's first seconds are below their NIS while it learns the timing)."""
    rep = Replay(config)
    ll = [0.0]
    stats = {n: SensorStats(n, SENSOR_DIMS[i]) for i, n in enumerate(SENSORS)}

    def on_results(r: UpdateResults) -> None:
        if rep.started_at is None or rep.t_last - rep.started_at < settle_s:
            return
        for slot, nis, accepted in r.outcomes():
            stats[SENSORS[slot]].add(rep.t_last, nis, accepted)
            if accepted:
                ll[0] += r.log_likelihood(slot)

    rep.on_results = on_results
    rep.run(frames, t_to=seconds)
    nis, band, violation = {}, {}, 0.0
    for name, st in stats.items():
        if not st.nis_finite:
            continue
        lo, hi = st.nis_band(BAND)
        m = st.mean_nis
        nis[name], band[name] = m, (lo, hi)
        violation += max(0.0, lo - m, m - hi) / (0.5 * (hi - lo))
    return NoiseScore(ll[0], nis, band, violation)


def identify_noise(frames: Callable[[], Iterable[LogFrame]], config: KrangConfig,
                   seconds: float | None = 20.0, keys: tuple[str, ...] = NOISE_KEYS,
                   factor: float = 2.0, rounds: int = 2,
                   progress: Callable[[int, int, NoiseScore], None] | None = None
                   ) -> NoiseFit:
    """Coordinate search from ``config``'s noise: each round tries every key in ``keys``
    times and divided by ``factor`` and keeps the better (``NoiseScore.better_than``);
    the next round halves the factor's logarithm. ``frames()`` gives the log's frames
    afresh for each replay; ``progress(replays so far, replays in all, best score)`` after
    each."""
    tn = config.ekf_tuning()
    prior = {k: float(getattr(tn, k)) for k in keys}
    cur = dict(prior)
    best = prior_score = score_noise(frames(), config, seconds)
    n, total = 1, 1 + 2 * rounds * len(keys)
    if progress is not None:
        progress(n, total, best)
    f = factor
    for _ in range(rounds):
        for k in keys:
            for v in (cur[k] * f, cur[k] / f):
                trial = {**cur, k: v}
                sc = score_noise(frames(), with_noise(config, trial), seconds)
                n += 1
                if sc.better_than(best):
                    best, cur = sc, trial
                if progress is not None:
                    progress(n, total, best)
        f = math.sqrt(f)
    return NoiseFit(cur, best, prior, prior_score, n)
