"""``EstimatorFeed``'s rules once the filter runs, compiled (numba): one protocol event
(IMU sample, wheel position, wheel current, current command seen) into the EKF, and the
health flag held per ``OK_EVERY_S``.

The daemon's ``EstimatorFeed.on_event`` calls ``feed_event`` once per event; replay's
batched loop (``replay.batch``) calls the same function from compiled code, so both give the
same bits from the same frames. What happens before the filter starts (standing and flying
initialization) stays in Python: ``feed_event`` returns PRE_INIT and does nothing then.

Events as numbers: ``kind`` (EV_*), ``side`` (0 left, 1 right), ``t`` the frame's
timestamp (s) and ``v`` (6,): gyro (rad/s) and accelerometer (m/s²) in sensor axes for
EV_IMU; v[0] the value for the others (rad, A, A).

Arrays: ``e``, the EKF's (``KrangEkf.kernel_arrays``); ``ts``/``ti`` the torque input's
(``TorqueInput``); ``ff`` (FF_SIZE,) float64 and ``fc`` (len(COUNTS),) int64 the feed's.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from estimator import ekf_cycle as cyc
from estimator import ekf_kernel as kern
from estimator.ekf_kernel import N_SENSOR_ROWS, SENSOR_OFFSETS, _Layout
from estimator.kane_kernel import BL
from estimator.kernel_cache import njit

Vec = NDArray[np.float64]

EV_IMU, EV_POSITION, EV_CURRENT, EV_COMMAND, EV_OTHER = range(5)
IGNORED, UPDATED, PRE_INIT = range(3)  # feed_event's results
OK_EVERY_S = 0.01  # s: the health flag is evaluated once per this much frame time
# a wheel's position that moved by more than this since its last one (plus what its rate
# then explains) jumped: its drive's counter was reset (a drive that rebooted counts from
# 0 again) or the frame was corrupted; the wheel did not turn that far (50 rad/s is 12 m/s)
JUMP_RAD = 0.05  # rad
JUMP_RATE = 50.0  # rad/s

_ff = _Layout()
FF_LAT_ENC = _ff.field(2)  # s, per drive: measurement time = frame time - latency
FF_LAT_IMU = _ff.field()  # s
FF_ZERO = _ff.field(2)  # rad, the encoders' zero (their angles at initialization)
FF_POSITION = _ff.field(2)  # rad, the last position per wheel, jumps taken out; NaN: none
FF_RAW_POSITION = _ff.field(2)  # rad, ... as the drive sent it; NaN: none yet
FF_JUMPS = _ff.field(2)  # rad, per wheel, the sum of the jumps of its position counter
FF_WHEEL_RATE = _ff.field(2)  # rad/s, per wheel, between its last two positions
FF_CURRENT = _ff.field(2)  # A, the last measured current per wheel
FF_COMMANDED = _ff.field(2)  # A, the last current command seen per wheel
FF_LAST_STAMP = _ff.field(2)  # s, the previous position's frame time per wheel
FF_MIN_SPACING = _ff.field()  # s, feed.MIN_SAMPLE_SPACING_S
FF_OK_BUCKET = _ff.field()  # the OK_EVERY_S bucket the health flag was evaluated in; NaN
FF_OK = _ff.field()  # 1.0: that flag was ok
FF_STALE_S = _ff.field()  # s, the tuning's stale_s
FF_MAX_GAP = _ff.field()  # s, the tuning's restart_after_gap_s
FF_LAST_MEAS_T = _ff.field()  # s, the last measurement the running filter took; NaN: none
# after the last update that had not diverged: x, ψ, ẋ, ψ̇ (m, rad, m/s, rad/s) and its time
FF_KEPT = _ff.field(4)
FF_KEPT_T = _ff.field()  # s
FF_SIZE = _ff.size
COUNTS = ("imu_updates", "position_updates", "currents", "commands", "late_dropped",
          "before_init", "other", "bunched", "restarts", "gap_restarts", "encoder_jumps")
(C_IMU, C_POSITION, C_CURRENTS, C_COMMANDS, C_LATE, C_BEFORE_INIT, C_OTHER, C_BUNCHED,
 C_RESTARTS, C_GAP_RESTARTS, C_JUMPS) = range(len(COUNTS))

_GYRO_ACCEL = (1 << cyc.GYRO) | (1 << cyc.ACCEL)


def new_state(lat_enc: tuple[float, float], lat_imu: float, min_spacing_s: float,
              stale_s: float, max_gap_s: float = math.inf) -> tuple[Vec, NDArray[np.int64]]:
    """(ff, fc) of a feed that has seen nothing."""
    ff = np.zeros(FF_SIZE)
    ff[FF_LAT_ENC:FF_LAT_ENC + 2] = lat_enc
    ff[FF_LAT_IMU] = lat_imu
    ff[FF_POSITION:FF_POSITION + 2] = math.nan
    ff[FF_RAW_POSITION:FF_RAW_POSITION + 2] = math.nan
    ff[FF_LAST_STAMP:FF_LAST_STAMP + 2] = -math.inf
    ff[FF_MIN_SPACING] = min_spacing_s
    ff[FF_OK_BUCKET] = math.nan
    ff[FF_KEPT_T] = math.nan
    ff[FF_STALE_S] = stale_s
    ff[FF_MAX_GAP] = max_gap_s
    ff[FF_LAST_MEAS_T] = math.nan
    return ff, np.zeros(len(COUNTS), dtype=np.int64)


@njit(cache=True)
def _lost(fs: Vec, ff: Vec, fc: NDArray[np.int64]) -> int:
    """The filter stops: not initialized any more, the event is the first of a new flying
    start (the caller's, as before the first start; x and ψ go on from FF_KEPT)."""
    fs[cyc.FS_T] = math.nan
    ff[FF_LAST_MEAS_T] = math.nan
    fc[C_RESTARTS] += 1
    return PRE_INIT


@njit(cache=True)
def _after_gap(fs: Vec, ff: Vec, fc: NDArray[np.int64], tm: float) -> bool:
    """A measurement at ``tm`` s after more than restart_after_gap_s without any: the bus
    or the log fell silent, and with it the controller's torques. Predicted open-loop
    across the gap, a balancing robot's estimate is not worth keeping (0.5 s of
    krang-drive-1 cut out: φ 6.2° off with σ 0.04°, ψ̇ 60 °/s off): it starts again in
    flight from what the sensors say after the gap."""
    if tm - ff[FF_LAST_MEAS_T] > ff[FF_MAX_GAP]:
        fc[C_GAP_RESTARTS] += 1
        _lost(fs, ff, fc)
        return True
    return False


@njit(cache=True)
def _applied(m: int, x: Vec, P: Vec, fs: Vec, ff: Vec, fc: NDArray[np.int64],
             counter: int, tm: float) -> int:
    if m == cyc.LATE:  # too old: the EKF dropped it
        fc[C_LATE] += 1
        return IGNORED
    fc[counter] += 1
    if cyc.diverged(x, P):  # lost for good
        return _lost(fs, ff, fc)
    if not tm <= ff[FF_LAST_MEAS_T]:  # the newest (also when NaN: the first)
        ff[FF_LAST_MEAS_T] = tm
    ff[FF_KEPT], ff[FF_KEPT + 1], ff[FF_KEPT + 2], ff[FF_KEPT + 3] = x[0], x[1], x[3], x[4]
    ff[FF_KEPT_T] = fs[cyc.FS_T]
    return UPDATED


@njit(cache=True)
def _unjump(ff: Vec, fc: NDArray[np.int64], side: int, dt: float, v: Vec) -> bool:
    """v[0], a wheel's position (rad) ``dt`` s after its last, with its counter's jumps
    taken out (JUMP_RAD): a jump leaves the pose where the wheel's rate took it, so x and ψ
    do not follow a drive that rebooted (they went 5.4 m and 888° off with the lockout
    recovery that pulled them to the new count). True when it jumped."""
    raw, prev = v[0], ff[FF_RAW_POSITION + side]
    ff[FF_RAW_POSITION + side] = raw
    jumped = False
    if not math.isnan(prev):
        step = raw - prev
        rate = ff[FF_WHEEL_RATE + side]
        if abs(step - rate * dt) > JUMP_RAD + JUMP_RATE * dt:
            ff[FF_JUMPS + side] += step - rate * dt
            fc[C_JUMPS] += 1
            jumped = True
        elif dt > 0.0:
            ff[FF_WHEEL_RATE + side] = step / dt
    v[0] = raw - ff[FF_JUMPS + side]
    ff[FF_POSITION + side] = v[0]
    return jumped


@njit(cache=True)
def _zero_moved(mc: Vec, tc: Vec, P: Vec, side: int, dt: float) -> None:
    """A jump taken out guessed the wheel's motion over its ``dt`` s from the rate before
    (``_unjump``): that encoder's zero is now off by the guess's error, about two counts'
    quantization and 0.5 rad/s of rate over dt. Its variance goes into c and ζ, the
    encoders' common zero and their difference (the left reading moves by δc - BL δζ, the
    right by δc + BL δζ), so that the filter lets the encoder move its zero rather than
    gate it (ten gated updates a jump without)."""
    var = 24.0 * tc[kern.VAR_ENC] + (0.5 * dt) ** 2
    sign = -1.0 if side == 0 else 1.0
    bl = mc[BL]
    P[15, 15] += 0.25 * var
    P[20, 20] += 0.25 * var / (bl * bl)
    P[15, 20] += sign * 0.25 * var / bl
    P[20, 15] += sign * 0.25 * var / bl


@njit(cache=True)
def feed_event(e: tuple, ts: Vec, ti: NDArray[np.int64], ff: Vec, fc: NDArray[np.int64],
               kind: int, side: int, t: float, v: Vec, out: Vec) -> int:
    """One event (module docstring); UPDATED when it updated the filter (``out`` then
    holds the update's results), PRE_INIT for an IMU sample or position before the filter
    runs (a position is checked for bunching and kept first; the caller initializes) or
    after which it had diverged (``ekf_cycle.diverged``: it no longer runs, C_RESTARTS
    counts it), IGNORED otherwise."""
    mc, tc, cc, x, P, tau, lin, F, Q, K, stats, last_t, fs, ist, pend, seen, outs = e
    if kind == EV_POSITION:
        # a position stamped too close after its predecessor was not stamped on arrival
        last = ff[FF_LAST_STAMP + side]
        ff[FF_LAST_STAMP + side] = t
        if t - last < ff[FF_MIN_SPACING]:
            fc[C_BUNCHED] += 1
            return IGNORED
        if _unjump(ff, fc, side, t - last, v) and not math.isnan(fs[cyc.FS_T]):
            _zero_moved(mc, tc, P, side, t - last)
    if kind in (EV_IMU, EV_POSITION):
        if math.isnan(fs[cyc.FS_T]):
            return PRE_INIT
        z = np.zeros(N_SENSOR_ROWS)
        tm = t - (ff[FF_LAT_IMU] if kind == EV_IMU else ff[FF_LAT_ENC + side])
        if _after_gap(fs, ff, fc, tm):
            return PRE_INIT
        if kind == EV_IMU:
            off_g, off_a = SENSOR_OFFSETS[cyc.GYRO], SENSOR_OFFSETS[cyc.ACCEL]
            for i in range(3):
                z[off_g + i] = v[i]
                z[off_a + i] = v[3 + i]
            m = cyc.update(mc, tc, cc, x, P, tau, lin, F, Q, K, stats, last_t, fs, ist, pend,
                           seen, outs, z, _GYRO_ACCEL, tm, out)
            return _applied(m, x, P, fs, ff, fc, C_IMU, tm)
        slot = cyc.ENC_L + side
        z[SENSOR_OFFSETS[slot]] = v[0] - ff[FF_ZERO + side]
        m = cyc.update(mc, tc, cc, x, P, tau, lin, F, Q, K, stats, last_t, fs, ist, pend,
                       seen, outs, z, 1 << slot, tm, out)
        return _applied(m, x, P, fs, ff, fc, C_POSITION, tm)
    if kind == EV_CURRENT:
        fc[C_CURRENTS] += 1
        ff[FF_CURRENT + side] = v[0]
        cyc.torque_measured(mc, tc, cc, x, P, tau, lin, F, Q, fs, ist, pend, ts, ti,
                            t - ff[FF_LAT_ENC + side], ff[FF_CURRENT], ff[FF_CURRENT + 1])
        return IGNORED
    if kind == EV_COMMAND:
        ff[FF_COMMANDED + side] = v[0]
        k = ts[cyc.TS_PER_AMP]
        fc[C_COMMANDS] += 1
        cyc.torque_commanded(mc, tc, cc, x, P, tau, lin, F, Q, fs, ist, pend, ts, ti, t,
                             ff[FF_COMMANDED] * k, ff[FF_COMMANDED + 1] * k)
        return IGNORED
    fc[C_OTHER] += 1
    return IGNORED


@njit(cache=True)
def ok_flag(e: tuple, ff: Vec) -> bool:
    """The filter's health flag (``KrangEkf.health``'s "ok"), evaluated once per
    OK_EVERY_S of the filter's time and held in between: it costs a pass over P, a state
    goes out every millisecond, and the flags it sums up change over tens of ms. A
    function of the frames alone, so the daemon and replay agree."""
    x, P, stats, last_t, fs = e[3], e[4], e[10], e[11], e[12]
    t = fs[cyc.FS_T]
    if math.isnan(t):
        return False
    bucket = math.floor(t / OK_EVERY_S)
    if bucket != ff[FF_OK_BUCKET]:
        ff[FF_OK_BUCKET] = bucket
        ok = cyc.health_bits(x, P, stats, last_t, t, ff[FF_STALE_S]) == 0
        ff[FF_OK] = 1.0 if ok else 0.0
    return ff[FF_OK] != 0.0


def warm_up(e: tuple, ts: Vec, ti: NDArray[np.int64], ff: Vec, fc: NDArray[np.int64]) -> None:
    """Call every compiled function the feed uses once, on copies of its arrays: numba loads
    (or, the first time on a machine, compiles) them here rather than in the first cycle."""
    e = tuple(a.copy() for a in e)
    ts, ti, ff, fc = ts.copy(), ti.copy(), ff.copy(), fc.copy()
    out = np.empty(e[-1].shape[1])
    feed_event(e, ts, ti, ff, fc, EV_OTHER, 0, 0.0, np.zeros(6), out)
    ok_flag(e, ff)
    mc, tc, cc, x, P, tau, lin, F, Q, _, stats, last_t, fs, ist, pend, _, _ = e
    cyc.torque_commanded(mc, tc, cc, x, P, tau, lin, F, Q, fs, ist, pend, ts, ti, 0.0, 0.0, 0.0)
    cyc.torque_measured(mc, tc, cc, x, P, tau, lin, F, Q, fs, ist, pend, ts, ti, 0.0, 0.0, 0.0)
    cyc.predict_to(mc, tc, cc, x, P, tau, lin, F, Q, fs, ist, pend, 0.0)
    cyc.health_bits(x, P, stats, last_t, 0.0, 1.0)
