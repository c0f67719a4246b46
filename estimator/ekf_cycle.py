"""The EKF's bookkeeping around the numerical kernels, compiled (numba): time keeping and
the torque commands held ahead of the filter, late samples, lockout recovery, the push
alarm and the wheel-slip detector, i.e. everything one ``KrangEkf.update`` does.

``estimator.ekf.KrangEkf`` keeps its state in the arrays laid out here and calls
``update`` once per measurement; replay's batched loop calls the very same functions from
compiled code, once per event, so the two cannot drift apart: the same frames give the same
bits online and offline. Each rule's reasons are on its function below.

Arrays (all C-contiguous):

- ``cc`` (CC_SIZE,) float64: the tuning's constants this module uses (``constants``);
- ``fs`` (FS_SIZE,) float64: the filter's mutable scalars (time, NaN before
  initialization; the push alarm's average; per sensor slot the start of its current run of
  gated updates and its last NIS; slips; the time of each slot's last result);
- ``ist`` (IS_SIZE,) int64: counters and ring positions;
- ``pend`` (PEND_CAP, 3): torque commands held ahead of the filter's time (t, τ_L, τ_R), a ring;
- ``seen`` (2, SEEN_CAP, 2): per wheel, the (t, innovation) seen during a slip, a ring;
- ``outs`` (N_SLOTS, OUT_SIZE): each sensor slot's last update output.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from estimator import ekf_kernel as kern
from estimator.ekf_kernel import N_SLOTS, OUT_SIZE, SENSOR_DIMS, SENSOR_OFFSETS, N, _Layout
from estimator.kane_kernel import wheel_rates
from estimator.kernel_cache import njit

Vec = NDArray[np.float64]

MAX_PENDING_TORQUES = 256  # torque commands held ahead of the filter's time
PEND_CAP = MAX_PENDING_TORQUES + 1
SEEN_CAP = 256  # innovations kept per wheel during a slip
# wheel slip: gated updates in a row, while the other encoder was accepted within
# SLIP_OTHER_RECENT_S; the slip ends when the least-squares slope of the encoder's innovations
# over SLIP_SETTLE_S is under SLIP_RATE_END rad/s, or after SLIP_MAX_S
SLIP_STREAK = 10  # 10 ms at 1 kHz: 3 let stamp jitter start phantom slips
# ... over which the gated innovation must have grown by this many encoder σ: a slipping
# wheel's runs away (bench_real_bus slip@200: 5-13 mrad over the streak), a state left off
# by a shove gives a steady one (flying_shove@200: 0.45 mrad, within ±0.08 over 10 updates)
SLIP_GROWTH_SIGMAS = 10.0
SLIP_OTHER_RECENT_S = 0.005
SLIP_SETTLE_S = 0.03
SLIP_RATE_END = 0.01
SLIP_MAX_S = 1.0
ENC_L, ENC_R = 4, 5  # the single-encoder slots (SENSORS)
GYRO, ACCEL = 2, 3
PUSH = 14  # the push force's state

_cc = _Layout()
CC_MAX_LATE = _cc.field()  # s
CC_MIN_PREDICT = _cc.field()  # s
CC_MAX_STEP = _cc.field()  # s
CC_RECOVER_AFTER = _cc.field()  # s
CC_PUSH_ALARM_S = _cc.field()  # s
CC_PUSH_ALARM_Z = _cc.field()  # the normal quantile of 1 - push_alarm_probability
CC_PUSH_ALARM_GAIN = _cc.field()
CC_PUSH_ALARM_TORQUE_GAIN = _cc.field()
CC_PUSH_ALARM_HOLD = _cc.field()  # s
CC_PUSH_ONSET_SIGMA = _cc.field()  # N, the tuning's push_onset_sigma
CC_PUSH_HOLD_GAIN = _cc.field()  # the tuning's push_hold_gain
CC_PUSH_ONSET_TORQUE = _cc.field()  # N·m, the tuning's push_onset_torque_sigma
CC_TORQUE_ABS = _cc.field()  # N·m, the tuning's torque_abs_sigma
CC_LATENCY_HOLD_BELOW = _cc.field()  # rad/s, the tuning's latency_hold_below_rad_s
CC_LATENCY_HOLD_AVG = _cc.field()  # s, the tuning's latency_hold_avg_s
CC_RECOVER_MAX_SIGMA = _cc.field(N)  # SI per state
CC_RECOVER_MASK = _cc.field(N_SLOTS * N)  # 1: a recovery of that slot inflates the state
CC_TORQUE_STALE = _cc.field()  # s, the tuning's torque_stale_s
CC_TORQUE_UNKNOWN = _cc.field()  # N·m, the tuning's torque_unknown_sigma
CC_ADAPT_TAU = _cc.field()  # s, time constant of the encoders' timing-spread estimate; 0: off
CC_ADAPT_VAR = _cc.field(2)  # s², its floor and cap
CC_ADAPT_FALLS = _cc.field()  # 1: the learned spread only falls (frames on a fitted schedule)
CC_NIS_AVG = _cc.field()  # s, the time constant of each sensor's running NIS (health)
CC_TORQUE_ADAPT = _cc.field()  # s, the tuning's torque_noise_adapt_s; 0: off
CC_TORQUE_SCALE_RANGE = _cc.field(2)  # the tuning's torque_noise_scale_range
CC_SIZE = _cc.size
# a sample's spread goes as S²/ω⁴: below ADAPT_FULL_RATE it is weighted by (ω/ADAPT_FULL_RATE)⁴
# (the quantization, not the timing, makes most of S there), below ADAPT_MIN_RATE not used
# (the wheel moves by few counts a frame: their errors are no longer independent)
ADAPT_MIN_RATE = 0.5  # rad/s
ADAPT_FULL_RATE = 2.0  # rad/s
ADAPT_AFTER_RECOVERY_S = 1.0  # s without learning after a lockout recovery
# the configured spread weighs as this many samples: the first ones average with it (a
# running mean), and only after CC_ADAPT_TAU's worth of them does the average forget
ADAPT_PRIOR_N = 10.0
ADAPT_MAX_PRIOR = 10.0  # S beyond this many times the encoder's own noise: not a sample
ADAPT_MAX_DT_S = 0.01  # s, the most time one sample stands for

_fs = _Layout()
FS_T = _fs.field()  # s, the filter's time; NaN before initialization
FS_IMU_T = _fs.field()  # s, the last IMU update (push alarm); NaN: none yet
FS_NIS_AVG = _fs.field()  # the push alarm's smoothed IMU NIS
FS_ALARM_UNTIL = _fs.field()  # s, the parameters are held until then (the push alarm's)
FS_PUSH_Q = _fs.field()  # N²/s, the push force's own process noise
FS_LAST_RECOVERY_T = _fs.field()  # s
FS_GATED_SINCE = _fs.field(N_SLOTS)  # s; NaN: the last update was accepted
FS_LAST_NIS = _fs.field(N_SLOTS)
FS_SLIP_SINCE = _fs.field(2)  # s; NaN: no slip under way
FS_SLIP_Y0 = _fs.field(2)  # rad, the gated innovation's size at its streak's start
FS_ENC_OFFSET = _fs.field(2)  # rad, each encoder's offset after slips
FS_LAST_OUT_T = _fs.field(N_SLOTS)  # s; NaN: never updated
FS_ADAPT_T = _fs.field(2)  # s, each encoder's last timing-spread sample; NaN: none yet
FS_ADAPT_N = _fs.field(2)  # the number of timing-spread samples so far, per encoder
# rad/s, each wheel's rate to the body averaged over latency_hold_avg_s (the δ hold's
# reference), and s, when that average was last moved; NaN: none yet
FS_RATE_AVG = _fs.field(2)
FS_RATE_AVG_T = _fs.field()
FS_TAU_T = _fs.field()  # s, the time of the torque information in use; NaN: none yet
# each sensor's NIS, averaged over its updates of the last nis_average_s (health: the
# filter's consistency online, as a replay's mean NIS says it offline); NaN: none yet
FS_NIS_MEAN = _fs.field(N_SLOTS)
FS_NIS_W = _fs.field(N_SLOTS)  # the updates averaged so far, up to the window's 1 / a
FS_NIS_NEFF = _fs.field(N_SLOTS)  # the independent updates the average is worth
FS_START_T = _fs.field()  # s, this start's time (reset)
FS_SIZE = _fs.size
# an update's NIS counts at most this much in the running NIS: one gated outlier (a shove's
# first sample, 10⁴ and more) would otherwise be the average for seconds
NIS_CAP = 100.0

_is = _Layout()
IS_PREDICTS = _is.field()
IS_LATE_DROPPED = _is.field()
IS_LATE_APPLIED = _is.field()
IS_PUSH_ALARMS = _is.field()
IS_PUSH_ALARM = _is.field()  # 1 while the alarm is raised
IS_RECOVERIES = _is.field(N_SLOTS)
IS_SLIPS = _is.field(2)
IS_SLIP_STREAK = _is.field(2)
IS_PEND_HEAD = _is.field()
IS_PEND_LEN = _is.field()
IS_SEEN_HEAD = _is.field(2)
IS_SEEN_LEN = _is.field(2)
IS_SIZE = _is.size

# the torque noise's adaptation (_adapt_torque_noise): not in the first second of a start
# (its prior is still being corrected) nor for ADAPT_AFTER_RECOVERY_S after a recovery; an
# update's NIS counts at most this many times its dimension
TORQUE_ADAPT_AFTER_START_S = 1.0
TORQUE_ADAPT_NIS_CAP = 10.0
# k moves with NIS / dof − 1 − this: k only rises for a NIS 10 % over its dimension, so
# the NIS's own noise does not lift it off its floor (krang-drive-1: k 1.03 on average, 1.16
# without the margin, −39 and −107 nats)
TORQUE_ADAPT_MARGIN = 0.1
# the sensors it reads (bits of slots): both encoders together, the gyro, each encoder
TORQUE_ADAPT_SLOTS = (1 << 0) | (1 << GYRO) | (1 << ENC_L) | (1 << ENC_R)

# update() results besides ``m``: the sample was older than max_late_s (nothing done)
LATE = -1


def new_state() -> tuple[Vec, NDArray[np.int64], Vec, Vec, Vec]:
    """Fresh (fs, ist, pend, seen, outs): not initialized, nothing seen."""
    fs = np.zeros(FS_SIZE)
    fs[FS_T] = math.nan
    fs[FS_IMU_T] = math.nan
    fs[FS_ALARM_UNTIL] = -math.inf
    fs[FS_LAST_RECOVERY_T] = -math.inf
    fs[FS_GATED_SINCE:FS_GATED_SINCE + N_SLOTS] = math.nan
    fs[FS_SLIP_SINCE:FS_SLIP_SINCE + 2] = math.nan
    fs[FS_LAST_OUT_T:FS_LAST_OUT_T + N_SLOTS] = math.nan
    fs[FS_ADAPT_T:FS_ADAPT_T + 2] = math.nan
    fs[FS_RATE_AVG:FS_RATE_AVG + 2] = math.nan
    fs[FS_RATE_AVG_T] = math.nan
    fs[FS_TAU_T] = math.nan
    fs[FS_NIS_MEAN:FS_NIS_MEAN + N_SLOTS] = math.nan
    return (fs, np.zeros(IS_SIZE, dtype=np.int64), np.zeros((PEND_CAP, 3)),
            np.zeros((2, SEEN_CAP, 2)), np.zeros((N_SLOTS, OUT_SIZE)))


def constants(tuning: object, recover_states: tuple[NDArray[np.int64], ...],
              recover_max_sigma: Vec) -> Vec:
    """``cc`` from an ``EkfTuning`` and the recovery's states per slot and caps."""
    cc = np.zeros(CC_SIZE)
    cc[CC_MAX_LATE] = tuning.max_late_s  # type: ignore[attr-defined]
    cc[CC_MIN_PREDICT] = tuning.min_predict_s  # type: ignore[attr-defined]
    cc[CC_MAX_STEP] = tuning.max_step_s  # type: ignore[attr-defined]
    cc[CC_RECOVER_AFTER] = tuning.recover_after_s  # type: ignore[attr-defined]
    cc[CC_PUSH_ALARM_S] = tuning.push_alarm_s  # type: ignore[attr-defined]
    cc[CC_PUSH_ALARM_Z] = push_alarm_z(tuning.push_alarm_probability)  # type: ignore[attr-defined]
    cc[CC_PUSH_ALARM_GAIN] = tuning.push_alarm_gain  # type: ignore[attr-defined]
    cc[CC_PUSH_ALARM_TORQUE_GAIN] = tuning.push_alarm_torque_gain  # type: ignore[attr-defined]
    cc[CC_PUSH_ALARM_HOLD] = tuning.push_alarm_hold_s  # type: ignore[attr-defined]
    cc[CC_PUSH_ONSET_SIGMA] = tuning.push_onset_sigma  # type: ignore[attr-defined]
    cc[CC_PUSH_HOLD_GAIN] = tuning.push_hold_gain  # type: ignore[attr-defined]
    cc[CC_PUSH_ONSET_TORQUE] = tuning.push_onset_torque_sigma  # type: ignore[attr-defined]
    cc[CC_TORQUE_ABS] = tuning.torque_abs_sigma  # type: ignore[attr-defined]
    cc[CC_TORQUE_STALE] = tuning.torque_stale_s  # type: ignore[attr-defined]
    cc[CC_TORQUE_UNKNOWN] = tuning.torque_unknown_sigma  # type: ignore[attr-defined]
    cc[CC_LATENCY_HOLD_BELOW] = tuning.latency_hold_below_rad_s  # type: ignore[attr-defined]
    cc[CC_LATENCY_HOLD_AVG] = tuning.latency_hold_avg_s  # type: ignore[attr-defined]
    cc[CC_RECOVER_MAX_SIGMA:CC_RECOVER_MAX_SIGMA + N] = recover_max_sigma
    cc[CC_ADAPT_TAU] = tuning.encoder_time_adapt_s  # type: ignore[attr-defined]
    lo, hi = tuning.encoder_time_sigma_range_s  # type: ignore[attr-defined]
    cc[CC_ADAPT_VAR], cc[CC_ADAPT_VAR + 1] = lo * lo, hi * hi
    cc[CC_ADAPT_FALLS] = 1.0 if tuning.encoder_times_on_schedule else 0.0  # type: ignore[attr-defined]
    cc[CC_NIS_AVG] = tuning.nis_average_s  # type: ignore[attr-defined]
    cc[CC_TORQUE_ADAPT] = tuning.torque_noise_adapt_s  # type: ignore[attr-defined]
    cc[CC_TORQUE_SCALE_RANGE:CC_TORQUE_SCALE_RANGE + 2] = (
        tuning.torque_noise_scale_range)  # type: ignore[attr-defined]
    mask = cc[CC_RECOVER_MASK:CC_RECOVER_MASK + N_SLOTS * N].reshape(N_SLOTS, N)
    for slot, ix in enumerate(recover_states):
        mask[slot, ix] = 1.0
    return cc


def reset(fs: Vec, ist: NDArray[np.int64], t: float) -> None:
    """A new start at ``t`` s: no torque held ahead, no slip under way, no encoder offset."""
    fs[FS_T] = t
    fs[FS_START_T] = t
    ist[IS_PEND_HEAD] = ist[IS_PEND_LEN] = 0
    ist[IS_SLIP_STREAK] = ist[IS_SLIP_STREAK + 1] = 0
    fs[FS_SLIP_SINCE] = fs[FS_SLIP_SINCE + 1] = math.nan
    fs[FS_ENC_OFFSET] = fs[FS_ENC_OFFSET + 1] = 0.0
    fs[FS_RATE_AVG] = fs[FS_RATE_AVG + 1] = fs[FS_RATE_AVG_T] = math.nan
    ist[IS_SEEN_HEAD:IS_SEEN_HEAD + 2] = 0
    ist[IS_SEEN_LEN:IS_SEEN_LEN + 2] = 0


# --- time ---
@njit(cache=True)
def advance(mc: Vec, tc: Vec, cc: Vec, x: Vec, P: Vec, tau: Vec, lin: Vec, F: Vec, Q: Vec,
            fs: Vec, ist: NDArray[np.int64], t: float) -> None:
    """Predict to ``t`` s, in steps of at most max_step_s; nothing for less than
    min_predict_s (the filter's time then stays)."""
    dt = t - fs[FS_T]
    if dt < cc[CC_MIN_PREDICT]:
        return
    stale_from = fs[FS_TAU_T] + cc[CC_TORQUE_STALE]
    if not t > stale_from:  # also with no torque information yet (NaN)
        _steps(mc, tc, cc, x, P, tau, lin, F, Q, fs, ist, t)
        return
    if stale_from - fs[FS_T] >= cc[CC_MIN_PREDICT]:
        _steps(mc, tc, cc, x, P, tau, lin, F, Q, fs, ist, stale_from)
    # no torque seen for torque_stale_s: the bus or the log fell silent, and the controller's
    # commands with it. The torque held since is a guess; its disturbance grows to
    # torque_unknown_sigma (krang-drive-1's commands change by 0.65 N·m (std) in 30 ms,
    # 1.9 N·m in 100 ms), so the filter's covariance says what the gap cost.
    stale = tc.copy()
    stale[kern.TORQUE_ABS] = max(tc[kern.TORQUE_ABS], cc[CC_TORQUE_UNKNOWN])
    _steps(mc, stale, cc, x, P, tau, lin, F, Q, fs, ist, t)


@njit(cache=True)
def _steps(mc: Vec, tc: Vec, cc: Vec, x: Vec, P: Vec, tau: Vec, lin: Vec, F: Vec, Q: Vec,
           fs: Vec, ist: NDArray[np.int64], t: float) -> None:
    """Predict to ``t`` s in steps of at most max_step_s."""
    dt = t - fs[FS_T]
    n = max(1, math.ceil(dt / cc[CC_MAX_STEP] - 1e-9))
    kern.predict(mc, tc, x, P, tau, dt / n, n, F, Q, lin)
    ist[IS_PREDICTS] += n
    fs[FS_T] = t


@njit(cache=True)
def _apply_oldest(mc: Vec, tc: Vec, cc: Vec, x: Vec, P: Vec, tau: Vec, lin: Vec, F: Vec,
                  Q: Vec, fs: Vec, ist: NDArray[np.int64], pend: Vec) -> None:
    """Predict to the oldest held torque's time and apply it from there."""
    k = ist[IS_PEND_HEAD]
    advance(mc, tc, cc, x, P, tau, lin, F, Q, fs, ist, pend[k, 0])
    tau[0] = pend[k, 1]
    tau[1] = pend[k, 2]
    fs[FS_TAU_T] = pend[k, 0]
    ist[IS_PEND_HEAD] = (k + 1) % PEND_CAP
    ist[IS_PEND_LEN] -= 1


@njit(cache=True)
def predict_to(mc: Vec, tc: Vec, cc: Vec, x: Vec, P: Vec, tau: Vec, lin: Vec, F: Vec,
               Q: Vec, fs: Vec, ist: NDArray[np.int64], pend: Vec, t: float) -> bool:
    """Propagate to ``t`` s, applying the held torques whose time has come on the way.
    False for a sample older than max_late_s (counted, nothing done)."""
    dt = t - fs[FS_T]
    if dt < -cc[CC_MAX_LATE]:
        ist[IS_LATE_DROPPED] += 1
        return False
    if dt < 0.0:
        ist[IS_LATE_APPLIED] += 1
        return True
    while ist[IS_PEND_LEN] > 0 and pend[ist[IS_PEND_HEAD], 0] <= t:
        _apply_oldest(mc, tc, cc, x, P, tau, lin, F, Q, fs, ist, pend)
    advance(mc, tc, cc, x, P, tau, lin, F, Q, fs, ist, t)
    return True


@njit(cache=True)
def set_torque(mc: Vec, tc: Vec, cc: Vec, x: Vec, P: Vec, tau: Vec, lin: Vec, F: Vec,
               Q: Vec, fs: Vec, ist: NDArray[np.int64], pend: Vec, t: float, tau_l: float,
               tau_r: float) -> None:
    """Wheel torques (N·m) from ``t`` s on; held while newer than the filter
    (``KrangEkf.set_torque``)."""
    if math.isnan(fs[FS_T]) or t <= fs[FS_T]:
        tau[0] = tau_l
        tau[1] = tau_r
        if not t <= fs[FS_TAU_T]:  # the newest information (also the first: NaN)
            fs[FS_TAU_T] = t
        return
    n = ist[IS_PEND_LEN]
    if n > 0:
        t_last = pend[(ist[IS_PEND_HEAD] + n - 1) % PEND_CAP, 0]
        if t < t_last:  # out of order: apply at the newest time
            t = t_last
    k = (ist[IS_PEND_HEAD] + n) % PEND_CAP
    pend[k, 0] = t
    pend[k, 1] = tau_l
    pend[k, 2] = tau_r
    ist[IS_PEND_LEN] = n + 1
    if n + 1 > MAX_PENDING_TORQUES:  # no measurements for a while
        _apply_oldest(mc, tc, cc, x, P, tau, lin, F, Q, fs, ist, pend)


# --- the rules around an update ---
@njit(cache=True)
def _adapt_timing(tc: Vec, cc: Vec, fs: Vec, out: Vec, t: float, i: int) -> None:
    """Learn encoder ``i``'s frame-timing spread σ_t from its innovations: with the wheel
    turning at ω, y² − (H P Hᵀ + σ_q²) is a sample of ω² σ_t² (the part of the innovation
    the frame's timing makes); averaged over CC_ADAPT_TAU s of such updates (slow wheels'
    weighted down, ADAPT_FULL_RATE), within the floor and cap. Until that many have come,
    the average is their running mean with the configured spread as ADAPT_PRIOR_N
    samples: a drive whose frames trail their sampling by the same time within 3 µs, not
    the configured 120, would otherwise take 20 s to be trusted (krang-drive-1's left). A
    sample's y² is capped at the gate's (a gated update still counts, so a spread
    estimated too small grows back instead of locking the encoder out)."""
    off = SENSOR_OFFSETS[ENC_L + i]
    w = out[kern.OUT_W + i]
    if abs(w) < ADAPT_MIN_RATE:
        return
    k = min(1.0, (w / ADAPT_FULL_RATE) ** 4)
    S = out[kern.OUT_S + off * kern.N_SENSOR_ROWS + off]
    y = out[kern.OUT_Y + off]
    v = tc[kern.VAR_ENC_TIME + i]
    y2 = min(y * y, tc[kern.GATES + 1] * S)
    sample = (y2 - (S - w * w * v)) / (w * w)
    last = fs[FS_ADAPT_T + i]
    fs[FS_ADAPT_T + i] = t
    if math.isnan(last):
        return
    own = tc[kern.VAR_ENC] + w * w * v  # the encoder's own noise, quantization and timing
    if S > ADAPT_MAX_PRIOR * own:  # noqa: SIM300 (S is the innovation covariance)
        # the state's own uncertainty makes S (after a gap in the bus, a restart): y says
        # how wrong the state is, not how the frames are timed. One such sample 80 ms after
        # the last, weighted by that time, took the spread to its floor, and the encoders
        # were gated for 10 ms a gap
        return
    n = fs[FS_ADAPT_N + i] + k
    fs[FS_ADAPT_N + i] = n
    # a sample weighs the time since the last, up to ADAPT_MAX_DT_S: a gap is no average
    dt = min(max(0.0, t - last), ADAPT_MAX_DT_S)
    a = min(1.0, k * max(dt / cc[CC_ADAPT_TAU], 1.0 / (n + ADAPT_PRIOR_N)))
    v_was = v
    v += a * (sample - v)
    v = min(cc[CC_ADAPT_VAR + 1], max(cc[CC_ADAPT_VAR], v))
    if cc[CC_ADAPT_FALLS] != 0.0:
        # frames dated on a fitted schedule: their timing error is the fit's, which only
        # shrinks as it gathers frames; what else moves y² (δ while the wheel speeds up,
        # a young filter) is not timing (krang-drive-1's right learned 5 µs at 11 s, where
        # its schedule is within 1 µs: encoder NIS 0.91)
        v = min(v, v_was)
    tc[kern.VAR_ENC_TIME + i] = v
    # the two drives' frames queue on one bus behind the same frames: until the other
    # drive has learned its own (the inner wheel of a turn rolls too slowly to learn from),
    # it takes this one's rather than the configured prior (a 200 Hz DMU's pair delays
    # every fifth drive frame 0.26 ms: a spread of about 0.1 ms, not 20 µs)
    if fs[FS_ADAPT_N + 1 - i] < ADAPT_PRIOR_N and (
            cc[CC_ADAPT_FALLS] == 0.0 or v < tc[kern.VAR_ENC_TIME + 1 - i]):
        tc[kern.VAR_ENC_TIME + 1 - i] = v



@njit(cache=True)
def _recover(cc: Vec, P: Vec, fs: Vec, ist: NDArray[np.int64], t: float, slot: int) -> None:
    """Lockout recovery: ``slot`` has been gated for recover_after_s. Add to the variance of
    each state it sees (P_ii := λ P_ii, the rest of P as it was: a positive semidefinite
    diagonal added, so P stays positive definite) with λ ≈ its last NIS over its dimension,
    which makes that innovation about one σ: the sensor is trusted again and pulls the states
    back instead of being rejected for good. The added part is independent of everything
    else, an unforeseen kick: scaling P's rows and columns instead (D P D, until
    2026-12-18) kept the correlations the filter had built when it was right, and the next
    precise update turned them into certainty (φ's σ 0.075° → 0.002° after a gyro recovery
    in a side shove, its error 0.10°). No state is inflated beyond its cap
    (CC_RECOVER_MAX_SIGMA) and none is shrunk."""
    m = SENSOR_DIMS[slot]
    nis = fs[FS_LAST_NIS + slot]
    lam = min(1e6, max(4.0, nis / m if math.isfinite(nis) else 1e6))
    for i in range(N):
        if cc[CC_RECOVER_MASK + slot * N + i] != 0.0:
            s = cc[CC_RECOVER_MAX_SIGMA + i]
            P[i, i] *= max(1.0, min(lam, (s * s) / max(P[i, i], 1e-300)))
    ist[IS_RECOVERIES + slot] += 1
    fs[FS_LAST_RECOVERY_T] = t
    fs[FS_GATED_SINCE + slot] = math.nan


@njit(cache=True)
def _seen_slope(seen: Vec, i: int, head: int, n: int) -> float:
    """rad/s, the least-squares slope of wheel ``i``'s innovations in the ring (n ≥ 2
    entries from ``head``): a third of the two end points' noise over 30 samples."""
    t0 = seen[i, head, 0]
    st = sy = 0.0
    for j in range(n):
        k = (head + j) % SEEN_CAP
        st += seen[i, k, 0] - t0
        sy += seen[i, k, 1]
    mt, my = st / n, sy / n
    stt = sty = 0.0
    for j in range(n):
        k = (head + j) % SEEN_CAP
        dt = seen[i, k, 0] - t0 - mt
        stt += dt * dt
        sty += dt * (seen[i, k, 1] - my)
    return sty / stt if stt > 0.0 else 0.0


@njit(cache=True)
def _slipping(mc: Vec, tc: Vec, x: Vec, tau: Vec, lin: Vec, fs: Vec, ist: NDArray[np.int64],
              seen: Vec, t: float, i: int, z: float) -> None:
    """During a slip of wheel ``i``: watch the encoder's innovation against the model's
    wheel angle. The slip is over when that innovation stops changing (the encoder's rate
    agrees with the model's again, over SLIP_SETTLE_S); the angle it gained is then that
    encoder's offset, so it rejoins without a jump. After SLIP_MAX_S it rejoins in any
    case (the other sensors may be the ones that are wrong)."""
    h = np.zeros(3)
    H = np.zeros((3, N))
    R = np.zeros((3, 3))
    kern.sensor_model(mc, tc, ENC_L + i, x, tau, lin, h, H, R)
    y = z - h[0]
    head, n = ist[IS_SEEN_HEAD + i], ist[IS_SEEN_LEN + i]
    if n == SEEN_CAP:  # full: the oldest goes
        head = (head + 1) % SEEN_CAP
        n -= 1
    k = (head + n) % SEEN_CAP
    seen[i, k, 0] = t
    seen[i, k, 1] = y
    n += 1
    while n > 0 and t - seen[i, head, 0] > SLIP_SETTLE_S:
        head = (head + 1) % SEEN_CAP
        n -= 1
    since = fs[FS_SLIP_SINCE + i]
    settled = False
    if n >= 3 and t - since >= SLIP_SETTLE_S:
        last = (head + n - 1) % SEEN_CAP
        span = seen[i, last, 0] - seen[i, head, 0]
        settled = (span >= 0.8 * SLIP_SETTLE_S
                   and abs(_seen_slope(seen, i, head, n)) < SLIP_RATE_END)
    if settled or t - since > SLIP_MAX_S:
        fs[FS_ENC_OFFSET + i] += y
        fs[FS_SLIP_SINCE + i] = math.nan
        head, n = 0, 0
    ist[IS_SEEN_HEAD + i] = head
    ist[IS_SEEN_LEN + i] = n


@njit(cache=True)
def _slip_detector(fs: Vec, ist: NDArray[np.int64], outs: Vec, t: float, i: int,
                   accepted: bool, ahead: bool, y: float, grow_min: float) -> None:
    """A wheel slips (loses traction: its encoder runs fast) when its encoder is gated
    SLIP_STREAK times in a row, each time ``ahead`` of the model (it read more than the
    model in the wheel's own direction: a frame stamped late reads behind, a spinning wheel
    ahead), while the other wheel's is accepted and the IMU agrees with the model (no
    shove), and its innovation ``y`` (rad) has grown by ``grow_min`` (rad) over the streak
    (a steady one is a state left off, for the lockout recovery). From then on that encoder
    is left out (``_slipping``), and the lockout recovery, which would pull x and ψ to the
    slipping wheel, is not run for it."""
    other = ENC_L + 1 - i
    t_other = fs[FS_LAST_OUT_T + other]
    other_ok = (not math.isnan(t_other) and t - t_other < SLIP_OTHER_RECENT_S
                and outs[other, kern.OUT_ACCEPTED + other] != 0.0)
    if accepted or not ahead or not other_ok or ist[IS_PUSH_ALARM] != 0:
        ist[IS_SLIP_STREAK + i] = 0
        return
    ist[IS_SLIP_STREAK + i] += 1
    if ist[IS_SLIP_STREAK + i] == 1:
        fs[FS_SLIP_Y0 + i] = abs(y)
    if ist[IS_SLIP_STREAK + i] >= SLIP_STREAK:
        ist[IS_SLIP_STREAK + i] = 0
        if abs(y) - fs[FS_SLIP_Y0 + i] < grow_min:
            return
        fs[FS_SLIP_SINCE + i] = t
        ist[IS_SEEN_HEAD + i] = 0
        ist[IS_SEEN_LEN + i] = 0
        fs[FS_GATED_SINCE + ENC_L + i] = math.nan
        ist[IS_SLIPS + i] += 1


def _max2_moments() -> tuple[float, float]:
    """Mean and variance of the larger of two independent χ²₃ (the IMU's two NIS):
    ∫ x dF² over a fine grid (F the χ²₃ CDF)."""
    from scipy.special import gammainc

    x = np.linspace(0.0, 120.0, 240_001)
    f2 = gammainc(1.5, x / 2.0) ** 2
    dx = x[1] - x[0]
    tail = 1.0 - f2
    mean = float(np.sum(tail) * dx)  # E[X] = ∫ (1 - F²)
    ex2 = float(np.sum(2.0 * x * tail) * dx)  # E[X²] = ∫ 2x (1 - F²)
    return mean, ex2 - mean * mean


# the smoothed NIS as a gamma variable: the larger of two χ²₃ (mean 4.27, variance 6.92)
# moment-matched by Gamma(MAX2_SHAPE, MAX2_SCALE); an EMA of n samples of it by
# Gamma(n · shape, scale / n)
_m, _v = _max2_moments()
MAX2_SHAPE, MAX2_SCALE = _m * _m / _v, _v / _m


def push_alarm_z(probability: float) -> float:
    """The standard normal quantile of 1 - ``probability`` (the alarm threshold's)."""
    from scipy.special import ndtri

    return float(ndtri(1.0 - probability))


@njit(cache=True)
def push_alarm_threshold(a: float, z: float) -> float:
    """The smoothed NIS a consistent filter exceeds with the probability of ``z`` (its
    normal quantile), for an EMA of weight ``a`` per IMU sample: it holds n = (2 - a) / a
    samples' worth (the variance of an EMA of iid samples is a / (2 - a) of theirs), so the
    threshold is the quantile of Gamma(n · shape, scale / n), by Wilson–Hilferty on the
    χ² with 2 n · shape dof. 6.9 at 1 kHz and 12.4 at 200 Hz (push_alarm_s 10 ms, 1e-4)."""
    n = (2.0 - a) / a
    k = 2.0 * n * MAX2_SHAPE
    h = 2.0 / (9.0 * k)
    q = k * (1.0 - h + z * math.sqrt(h)) ** 3
    return q * MAX2_SCALE / (2.0 * n)


@njit(cache=True)
def _push_detector(tc: Vec, cc: Vec, P: Vec, lin: Vec, fs: Vec, ist: NDArray[np.int64],
                   t: float, nis: float) -> None:
    """Raise the push force's process noise, and the spread of the wheel-torque
    disturbances (a shove from the side turns the robot: a yaw moment the push state, along
    x0, cannot carry), while the IMU disagrees with the model, and only then: ``nis``, the
    larger of the accelerometer's and the gyro's NIS, smoothed over push_alarm_s, against
    the threshold its push_alarm_probability gives at this IMU rate (fewer samples in the
    smoothing window spread the average wider: ``push_alarm_threshold``). Writes both into
    ``tc``, and the time until which ``update`` holds the parameters: push_alarm_hold_s
    after the alarm last was raised (the raised noise lets the states follow a shove, which
    brings the NIS down, and the alarm off, while the shove goes on). Through that hold the
    push keeps push_hold_gain × its own noise; when the alarm rises, P gets the shove's
    first interval (``_push_onset``)."""
    alarm_s = cc[CC_PUSH_ALARM_S]
    dt = alarm_s if math.isnan(fs[FS_IMU_T]) else max(0.0, t - fs[FS_IMU_T])
    fs[FS_IMU_T] = t
    a = min(1.0, dt / alarm_s)
    nis = min(nis, 1e4) if math.isfinite(nis) else 1e4
    fs[FS_NIS_AVG] += a * (nis - fs[FS_NIS_AVG])
    alarm = fs[FS_NIS_AVG] > push_alarm_threshold(max(a, 1e-3), cc[CC_PUSH_ALARM_Z])
    if alarm:
        fs[FS_ALARM_UNTIL] = t + cc[CC_PUSH_ALARM_HOLD]
    was = ist[IS_PUSH_ALARM] != 0
    if alarm and not was:
        ist[IS_PUSH_ALARMS] += 1
        _push_onset(cc, P, lin, dt)
    if alarm != was:
        ist[IS_PUSH_ALARM] = 1 if alarm else 0
        tc[kern.TORQUE_ABS] = cc[CC_TORQUE_ABS] * (cc[CC_PUSH_ALARM_TORQUE_GAIN] if alarm
                                                  else 1.0)
    # the disturbances' means and spreads decay with the push's time while the parameters
    # are held (the alarm and push_alarm_hold_s after it): the shove's yaw moment lasts as
    # long as the shove, past the alarm's flicker off
    held = t <= fs[FS_ALARM_UNTIL]
    # ... and so does the push's raised noise: the model's push fades back to its quiet
    # spread over push_time_s, a shove's force stays until the shove ends, and with the
    # quiet noise back at the alarm's first flicker off that fading was 0.2 N/ms of error
    # a 0.02 N/ms spread did not cover (balance_push's 60-N steps, closed loop: ANEES
    # 7.78 -> 6.72)
    gain = cc[CC_PUSH_ALARM_GAIN] if alarm else cc[CC_PUSH_HOLD_GAIN] if held else 1.0
    tc[kern.Q_RATE + PUSH] = fs[FS_PUSH_Q] * gain
    tc[kern.TORQUE_DECAY] = tc[kern.PUSH_TIME] if held else tc[kern.TORQUE_CORR]


@njit(cache=True)
def _push_onset(cc: Vec, P: Vec, lin: Vec, tau: float) -> None:
    """The push alarm rose: a shove began since the IMU sample before, ``tau`` s ago, and
    the states have moved with it while the filter did not know (a 60-N step's first
    millisecond puts φ̇ 30 of its σ off). Add the covariance of a push of spread
    push_onset_sigma held over tau, and of each wheel's torque disturbance with spread
    push_onset_torque_sigma (a side shove's yaw moment): P += σ² v vᵀ per term, v the
    states' response to a unit step of that input, (J τ²/2, J τ) on (q, q̇) and 1 on the
    input, J its column of ∂q̈/∂state from the last linearization. Positive semidefinite;
    nothing with both spreads 0."""
    for col in (PUSH, 16, 17):
        s = cc[CC_PUSH_ONSET_SIGMA] if col == PUSH else cc[CC_PUSH_ONSET_TORQUE]
        if s > 0.0:
            _add_step_covariance(P, lin, col, tau, s * s)


@njit(cache=True)
def _add_step_covariance(P: Vec, lin: Vec, col: int, tau: float, var: float) -> None:
    """P += var · v vᵀ, v the response to a unit step of state ``col`` held over tau s."""
    v = np.zeros(N)
    for i in range(3):
        j = lin[kern.LIN_J + N * i + col]
        v[i] = j * 0.5 * tau * tau
        v[3 + i] = j * tau
    v[col] = 1.0
    for i in range(N):
        if v[i] != 0.0:
            for k in range(N):
                P[i, k] += var * v[i] * v[k]


@njit(cache=True)
def _adapt_torque_noise(tc: Vec, cc: Vec, fs: Vec, t: float, slot: int, nis: float) -> None:
    """Sensor ``slot``'s update at ``t`` s into the torque noise's factor k (tc's
    TORQUE_SCALE). The gyro's and the encoders' innovations carry the torque disturbances'
    error (the accelerometer's mostly its own noise); a NIS above their dimension on average
    says the drive train is noisier than the tuning: log k += (NIS / dof − 1 − m) Δt / τ,
    m = TORQUE_ADAPT_MARGIN, Δt the time since that sensor's last update (at most 10 ms), k
    held in torque_noise_scale_range. A stochastic approximation of covariance matching:
    with the tuning right, E[NIS] = dof and k stays at its floor of 1. k does not go below 1:
    the encoders' NIS is under 1 whenever a wheel stands (a repeated count has one
    quantization error, not independent ones), and a floor of 0.1 let that take balance_push's
    NEES from 5.8 to 10.8. Not during a push alarm or the parameters' hold after it, a slip,
    the first second of a start or a second after a lockout recovery: their innovations are
    the detectors', not the drive train's."""
    tau = cc[CC_TORQUE_ADAPT]
    if tau <= 0.0 or not (TORQUE_ADAPT_SLOTS >> slot) & 1:
        return
    prev = fs[FS_LAST_OUT_T + slot]
    if (math.isnan(prev) or t <= fs[FS_ALARM_UNTIL]
            or t - fs[FS_START_T] < TORQUE_ADAPT_AFTER_START_S
            or t - fs[FS_LAST_RECOVERY_T] < ADAPT_AFTER_RECOVERY_S
            or not (math.isnan(fs[FS_SLIP_SINCE]) and math.isnan(fs[FS_SLIP_SINCE + 1]))):
        return
    m = SENSOR_DIMS[slot]
    r = min(nis, TORQUE_ADAPT_NIS_CAP * m) / m if math.isfinite(nis) else TORQUE_ADAPT_NIS_CAP
    dt = min(max(t - prev, 0.0), ADAPT_MAX_DT_S)
    k = tc[kern.TORQUE_SCALE] * math.exp((r - 1.0 - TORQUE_ADAPT_MARGIN) * dt / tau)
    lo, hi = cc[CC_TORQUE_SCALE_RANGE], cc[CC_TORQUE_SCALE_RANGE + 1]
    tc[kern.TORQUE_SCALE] = min(hi, max(lo, k))


@njit(cache=True)
def _average_nis(cc: Vec, fs: Vec, slot: int, t: float, nis: float) -> None:
    """Sensor ``slot``'s update at ``t`` s into its running NIS: the mean of its updates
    so far until they fill the window, then an exponential average of time constant
    nis_average_s (weight a = Δt / nis_average_s, worth (2 - a) / a independent updates);
    each update counts at most NIS_CAP. Monitoring only: nothing reads it back."""
    v = min(nis, NIS_CAP) if math.isfinite(nis) else NIS_CAP
    prev = fs[FS_LAST_OUT_T + slot]
    if math.isnan(fs[FS_NIS_MEAN + slot]) or math.isnan(prev):
        fs[FS_NIS_MEAN + slot] = v
        fs[FS_NIS_W + slot] = 1.0
        fs[FS_NIS_NEFF + slot] = 1.0
        return
    a = min(1.0, max(t - prev, 1e-6) / cc[CC_NIS_AVG])
    w = min(fs[FS_NIS_W + slot] + 1.0, 1.0 / a)
    fs[FS_NIS_MEAN + slot] += (v - fs[FS_NIS_MEAN + slot]) / w
    fs[FS_NIS_W + slot] = w
    fs[FS_NIS_NEFF + slot] = w if w < 1.0 / a else (2.0 - a) / a


@njit(cache=True)
def _rows(z: Vec, present: int, slot: int) -> Vec:
    """Sensor ``slot``'s rows of ``z``, or an empty view when it is absent."""
    if present & (1 << slot):
        off = SENSOR_OFFSETS[slot]
        return z[off:off + SENSOR_DIMS[slot]]
    return z[0:0]


@njit(cache=True)
def _holds(mc: Vec, tc: Vec, cc: Vec, x: Vec, fs: Vec, t: float) -> float:
    """The hold conditions (``kern.HOLD_*`` bits) in force for an update at ``t`` s; moves
    the wheel rates' average on to ``t``.

    During a shove, and push_alarm_hold_s after, the biases and the drive train's
    parameters hold: the push state and the torque disturbances carry it, and a filter not
    yet converged (a flying start) would otherwise put it into η and the biases.

    A drive's latency error δ holds while its wheel turns at nearly the rate it has turned
    at over the last latency_hold_avg_s: an encoder reads its angle (ω − ω₀) δ off, which
    x absorbs while ω stays, so only a change of ω tells δ; with none, the EKF moves δ by
    the estimate's own noise in ω (standing in balance, 2 s: δ −1.4 ms, 6 σ off; at a
    constant 0.5 m/s, 10 s: +1.3 ms; docs/estimator.md, "δ holds while the wheel is
    steady")."""
    on = kern.HOLD_SHOVE if t <= fs[FS_ALARM_UNTIL] else 0
    below = cc[CC_LATENCY_HOLD_BELOW]
    if below > 0.0:
        rates = wheel_rates(mc, x[3], x[4], x[5])
        if math.isnan(fs[FS_RATE_AVG_T]):  # the first update of this start: the zero's rates
            fs[FS_RATE_AVG] = tc[kern.ZERO_RATE]
            fs[FS_RATE_AVG + 1] = tc[kern.ZERO_RATE + 1]
            fs[FS_RATE_AVG_T] = t
        # moved by the time passed, not per update: one update of both wheels holds what
        # two one-wheel updates at the same instant hold
        a = -math.expm1(-max(t - fs[FS_RATE_AVG_T], 0.0) / max(cc[CC_LATENCY_HOLD_AVG], 1e-9))
        for i in range(2):
            avg = fs[FS_RATE_AVG + i]
            if abs(rates[i] - avg) < below:
                on |= kern.HOLD_SLOW_L if i == 0 else kern.HOLD_SLOW_R
            fs[FS_RATE_AVG + i] = avg + a * (rates[i] - avg)
        fs[FS_RATE_AVG_T] = max(t, fs[FS_RATE_AVG_T])
    return float(on)


@njit(cache=True)
def update(mc: Vec, tc: Vec, cc: Vec, x: Vec, P: Vec, tau: Vec, lin: Vec, F: Vec, Q: Vec,
           K: Vec, stats: NDArray[np.int64], last_t: Vec, fs: Vec, ist: NDArray[np.int64],
           pend: Vec, seen: Vec, outs: Vec, z: Vec, present: int, t: float,
           out: Vec) -> int:
    """One ``KrangEkf.update`` at ``t`` s with the measurements ``z`` (12,), laid out at
    SENSOR_OFFSETS, of the slots whose bit is set in ``present`` (bit k: SENSORS[k]); the
    single encoders' values are before their slip offsets. Returns LATE (the sample is
    older than max_late_s: nothing done) or m, the rows applied; ``out`` gets the update's
    results (``kern.measure``)."""
    zz = z.copy()
    if present & (1 << ENC_L):
        zz[SENSOR_OFFSETS[ENC_L]] = z[SENSOR_OFFSETS[ENC_L]] - fs[FS_ENC_OFFSET]
    if present & (1 << ENC_R):
        zz[SENSOR_OFFSETS[ENC_R]] = z[SENSOR_OFFSETS[ENC_R]] - fs[FS_ENC_OFFSET + 1]
    if not predict_to(mc, tc, cc, x, P, tau, lin, F, Q, fs, ist, pend, t):
        return LATE
    # what predict_to left between the filter's time and the sample's (less than
    # min_predict_s, or late): the encoders' model reads their angles at the sample's time
    tc[kern.SAMPLE_AHEAD] = t - fs[FS_T]
    for i in range(2):
        slot = ENC_L + i
        if present & (1 << slot) and not math.isnan(fs[FS_SLIP_SINCE + i]):
            _slipping(mc, tc, x, tau, lin, fs, ist, seen, t, i, zz[SENSOR_OFFSETS[slot]])
            present &= ~(1 << slot)  # de-weighted completely while the wheel slips
    for slot in range(N_SLOTS):
        since = fs[FS_GATED_SINCE + slot]
        if present & (1 << slot) and not math.isnan(since) and t - since >= cc[
                CC_RECOVER_AFTER]:
            _recover(cc, P, fs, ist, t, slot)
    tc[kern.HOLD_ON] = _holds(mc, tc, cc, x, fs, t)  # the states this update must not move
    m = kern.measure(mc, tc, x, P, tau, lin, _rows(zz, present, 0), _rows(zz, present, 1),
                     _rows(zz, present, 2), _rows(zz, present, 3), _rows(zz, present, 4),
                     _rows(zz, present, 5), t, out, K, stats, last_t)
    tc[kern.SAMPLE_AHEAD] = 0.0
    tc[kern.HOLD_ON] = 0.0
    for slot in range(N_SLOTS):
        if present & (1 << slot):
            _adapt_torque_noise(tc, cc, fs, t, slot, out[kern.OUT_NIS + slot])
            _average_nis(cc, fs, slot, t, out[kern.OUT_NIS + slot])
            fs[FS_LAST_OUT_T + slot] = t
            outs[slot, :] = out
            fs[FS_LAST_NIS + slot] = out[kern.OUT_NIS + slot]
            if out[kern.OUT_ACCEPTED + slot] != 0.0:
                fs[FS_GATED_SINCE + slot] = math.nan
            elif math.isnan(fs[FS_GATED_SINCE + slot]):
                fs[FS_GATED_SINCE + slot] = t
    imu = present & ((1 << ACCEL) | (1 << GYRO))
    if imu:
        nis = max(out[kern.OUT_NIS + ACCEL] if present & (1 << ACCEL) else 0.0,
                  out[kern.OUT_NIS + GYRO] if present & (1 << GYRO) else 0.0)
        _push_detector(tc, cc, P, lin, fs, ist, t, nis)
    for i in range(2):
        slot = ENC_L + i
        if present & (1 << slot):
            # ahead: the encoder read more than the model in the wheel's own direction
            y = out[kern.OUT_Y + SENSOR_OFFSETS[slot]]
            ahead = y * out[kern.OUT_W + i] > 0.0
            _slip_detector(fs, ist, outs, t, i, out[kern.OUT_ACCEPTED + slot] != 0.0, ahead,
                           y, SLIP_GROWTH_SIGMAS * math.sqrt(tc[kern.VAR_ENC]))
            # not during a slip or a push alarm, nor for a while after a lockout recovery:
            # its inflated P is no one's error, and y² − H P Hᵀ would pull σ_t to its floor
            if (cc[CC_ADAPT_TAU] > 0.0 and ist[IS_PUSH_ALARM] == 0
                    and math.isnan(fs[FS_SLIP_SINCE + i])
                    and t - fs[FS_LAST_RECOVERY_T] > ADAPT_AFTER_RECOVERY_S):
                _adapt_timing(tc, cc, fs, out, t, i)
    return m


# --- the torque input (estimator.online.TorqueInput) ---
_ts = _Layout()
TS_LAST_COMMAND_T = _ts.field()  # s; NaN: no command yet
TS_PER_AMP = _ts.field()  # N·m per A at the wheel
TS_TIMEOUT = _ts.field()  # s: measured currents serve after this long without a command
TS_SIZE = _ts.size
_ti = _Layout()
TI_SOURCE = _ti.field()  # SOURCES index: what the EKF's torque came from last
TI_COMMANDED = _ti.field()
TI_MEASURED = _ti.field()
TI_MEASURED_IGNORED = _ti.field()
TI_SIZE = _ti.size
SOURCES = ("none", "commanded", "measured")


@njit(cache=True)
def torque_commanded(mc: Vec, tc: Vec, cc: Vec, x: Vec, P: Vec, tau: Vec, lin: Vec, F: Vec,
                     Q: Vec, fs: Vec, ist: NDArray[np.int64], pend: Vec, ts: Vec,
                     ti: NDArray[np.int64], t: float, tau_l: float, tau_r: float) -> None:
    """A torque command (N·m per wheel) sent at ``t`` s: the EKF's input from then on."""
    set_torque(mc, tc, cc, x, P, tau, lin, F, Q, fs, ist, pend, t, tau_l, tau_r)
    ts[TS_LAST_COMMAND_T] = t
    ti[TI_SOURCE] = 1
    ti[TI_COMMANDED] += 1


@njit(cache=True)
def torque_measured(mc: Vec, tc: Vec, cc: Vec, x: Vec, P: Vec, tau: Vec, lin: Vec, F: Vec,
                    Q: Vec, fs: Vec, ist: NDArray[np.int64], pend: Vec, ts: Vec,
                    ti: NDArray[np.int64], t: float, i_l: float, i_r: float) -> bool:
    """The drives' measured currents (A) at ``t`` s; True when the EKF now uses them (no
    command for the timeout)."""
    last = ts[TS_LAST_COMMAND_T]
    if not math.isnan(last) and t - last <= ts[TS_TIMEOUT]:
        ti[TI_MEASURED_IGNORED] += 1
        # ... but it says the drive applies the held command still: the torque is known.
        # A drive's current frame comes just after its position's, ahead of the filter's
        # time by µs to a millisecond; one further ahead than torque_stale_s is the first
        # after a gap, which must still count as one
        if t <= fs[FS_T] + cc[CC_TORQUE_STALE] and not t <= fs[FS_TAU_T]:
            fs[FS_TAU_T] = t
        return False
    k = ts[TS_PER_AMP]
    set_torque(mc, tc, cc, x, P, tau, lin, F, Q, fs, ist, pend, t, i_l * k, i_r * k)
    ti[TI_SOURCE] = 2
    ti[TI_MEASURED] += 1
    return True


# --- health ---
HEALTH_STALE = 0  # bits 0-5: sensor slot silent for stale_s
HEALTH_OFTEN = N_SLOTS  # bits 6-11: gated in more than 20 % of its last RING updates
HEALTH_DIVERGING = 2 * N_SLOTS  # bit 12
PHI_VAR_MAX = (2 * (math.pi / 180.0)) ** 2  # rad²: φ's variance beyond (2°)² is diverging
# a state no balancing Krang reaches: past these the filter has diverged, and its feed starts
# it anew (``diverged``)
PHI_LIMIT = 0.5 * math.pi  # rad: the body beyond horizontal
RATE_LIMIT = 20.0  # rad/s, |ψ̇| and |φ̇| (1,150 °/s)
SPEED_LIMIT = 10.0  # m/s, |ẋ|


@njit(cache=True)
def _not_finite(x: Vec, P: Vec) -> bool:
    """A state or variance not finite, or a negative variance."""
    for i in range(N):
        if not (math.isfinite(x[i]) and math.isfinite(P[i, i]) and P[i, i] >= 0.0):
            return True
    return False


@njit(cache=True)
def diverged(x: Vec, P: Vec) -> bool:
    """True when the filter is lost for good: a state or variance not finite, a negative
    variance, or the body's pitch, rates or speed past what the robot can do (PHI_LIMIT,
    RATE_LIMIT, SPEED_LIMIT). Gating and recovery cannot bring such a filter back; its
    feed re-initializes it from the sensors (``EstimatorFeed``)."""
    if _not_finite(x, P):
        return True
    return (abs(x[2]) > PHI_LIMIT or abs(x[3]) > SPEED_LIMIT or abs(x[4]) > RATE_LIMIT
            or abs(x[5]) > RATE_LIMIT)


# ist's counters that add up over a run (kept by ``forget``); the rest is one start's state
_IS_CUMULATIVE = (IS_PREDICTS, IS_LATE_DROPPED, IS_LATE_APPLIED, IS_PUSH_ALARMS,
                  *range(IS_RECOVERIES, IS_RECOVERIES + N_SLOTS), IS_SLIPS, IS_SLIPS + 1)


def forget(fs: Vec, ist: NDArray[np.int64], stats: NDArray[np.int64], last_t: Vec) -> None:
    """Back to not initialized, in place, before a new start: the detectors' state (push
    alarm, gating runs, slips, timing samples), the torques held ahead and the gating ring
    as ``new_state`` makes them; the counters of the run so far kept."""
    fresh_fs, fresh_is = new_state()[:2]
    fs[:] = fresh_fs
    for i in range(IS_SIZE):
        if i not in _IS_CUMULATIVE:
            ist[i] = fresh_is[i]
    stats[kern.ST_POS:] = 0
    last_t[:] = math.nan


@njit(cache=True)
def health_bits(x: Vec, P: Vec, stats: NDArray[np.int64], last_t: Vec, now: float,
                stale_s: float) -> int:
    """The filter's health flags at ``now`` s as bits (HEALTH_*); 0 is healthy."""
    bits = 0
    for i in range(N_SLOTS):
        if not math.isnan(last_t[i]) and now - last_t[i] > stale_s:
            bits |= 1 << (HEALTH_STALE + i)
        fill = stats[kern.ST_FILL + i]
        if fill >= 50 and stats[kern.ST_SUM + i] > 0.2 * fill:
            bits |= 1 << (HEALTH_OFTEN + i)
    bad = _not_finite(x, P)
    for i in range(N):  # and the covariances
        for j in range(N):
            if not math.isfinite(P[i, j]):
                bad = True
    if bad or P[2, 2] > PHI_VAR_MAX:
        bits |= 1 << HEALTH_DIVERGING
    return bits
