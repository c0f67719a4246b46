"""The 1 kHz frames decoded by compiled code, as ``KrangProtocol`` decodes them, straight
into the estimator feed: the daemon's ``FrameEstimator`` calls ``estimate_frame`` once per
frame and replay's batched loop (``replay.batch``) calls ``decode`` and the same feed from
its own compiled loop, so the daemon and a replay give the same bits from the same frames.

What is decoded here: the drives' feedback TPDOs, the DMU's halves and the host's current
commands (``routes``: a route per standard ID). Every other frame (SDO, NMT, foreign IDs,
a malformed or FD frame, a drive entering its fault state) goes to ``KrangProtocol`` in
Python, with the protocol's state (drive states, the DMU's pairing, counters) copied into
it before and back after (``ProtocolState``).

Units as ``KrangProtocol``'s events: rad, rad/s, A (robot signs), gyro rad/s and
accelerometer m/s² in sensor axes; times s (the frames' own timestamps).
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numba import types
from numba.experimental import structref
from numpy.typing import NDArray

from estimator import ekf_cycle as cyc
from estimator import ekf_kernel as kern
from estimator.kernel_cache import njit
from krang_hw.amc_codec import Pdo
from krang_hw.app import feed_kernel as fk
from krang_hw.dmu_codec import ACCEL_ID, RATE_ID, DmuHalf
from krang_hw.ds402 import _STATUS_TABLE, DriveState
from krang_hw.imu_stream import ImuSample, StreamState
from krang_hw.protocol import CurrentCommandSeen, Event, KrangProtocol, Side, WheelFeedback

__all__ = ["N_IDS", "R_PYTHON", "FrameArgs", "ProtocolState", "decode", "estimate_frame",
           "estimate_frame_held", "event_of", "frame_args", "state_row"]

I64 = NDArray[np.int64]
F64 = NDArray[np.float64]

N_IDS = 2048  # standard IDs; extended ones get slots past these (ProtocolState.id_slot)

# route codes per standard ID
R_PYTHON = -1
R_POSITION, R_VELOCITY, R_CURRENT, R_STATUSWORD, R_COMMAND = range(5)  # + 8 · side
R_DMU = 16  # + 0 rate, 1 acceleration
_PDO_ROUTE = {Pdo.POSITION: R_POSITION, Pdo.VELOCITY: R_VELOCITY, Pdo.CURRENT: R_CURRENT,
              Pdo.STATUSWORD: R_STATUSWORD}

# protocol state, integers
_pi = kern._Layout()
PI_FRAMES_TOTAL = _pi.field()
PI_DRIVE_FEEDBACK = _pi.field()
PI_IMU_FRAMES = _pi.field()
PI_OWN_TX = _pi.field()
PI_SAMPLES = _pi.field()
PI_GAPS = _pi.field()
PI_DUPLICATES = _pi.field()
PI_UNPAIRED = _pi.field()
PI_BAD_STATUS = _pi.field()
PI_LAST_SEQ = _pi.field()  # -1: none
PI_DMU_SEEN = _pi.field()  # a DMU frame was decoded since the last store
PI_PEND = _pi.field(2)  # a pending half of kind rate (0) / acceleration (1)
PI_PEND_X = _pi.field(2)
PI_PEND_Y = _pi.field(2)
PI_PEND_Z = _pi.field(2)
PI_PEND_STATUS = _pi.field(2)
PI_PEND_SEQ = _pi.field(2)
PI_STATE = _pi.field(2)  # per drive: index into _STATES, -1 None
PI_SW = _pi.field(2)  # per drive: statusword, -1 None
PI_FB_SEEN = _pi.field(2)  # per drive: feedback decoded since the last store
PI_SIZE = _pi.size
_pf = kern._Layout()
PF_LAST_FEEDBACK = _pf.field(2)  # s; NaN None
PF_POSITION = _pf.field(2)  # rad; NaN None
PF_VELOCITY = _pf.field(2)
PF_CURRENT = _pf.field(2)
PF_PEND_T = _pf.field(2)  # s, the pending halves' timestamps
PF_IMU_LAST_T = _pf.field()  # s; NaN None
PF_SIZE = _pf.size
# scalings: per side sign, position, velocity, current feedback, current command; then DMU
_SC_SIDE = 5
SC_GYRO, SC_ACCEL = 2 * _SC_SIDE, 2 * _SC_SIDE + 1

_STATES = [s for _, _, s in _STATUS_TABLE]
_ST_MASK = np.array([m for m, _, _ in _STATUS_TABLE], dtype=np.int64)
_ST_VALUE = np.array([v for _, v, _ in _STATUS_TABLE], dtype=np.int64)
FAULT = _STATES.index(DriveState.FAULT)
# the decoder's tables: statusword masks and values (checked in order), and FAULT's index
ST_MASK, ST_VALUE = _ST_MASK, _ST_VALUE

class ProtocolState:
    """A ``KrangProtocol``'s state in the arrays the compiled decoder works on, copied in
    (``load``) and back (``store``) around every frame Python decodes."""

    def __init__(self, proto: KrangProtocol) -> None:
        self.proto = proto
        self.routes = np.full(N_IDS, R_PYTHON, dtype=np.int64)
        self.scales = np.zeros(2 * _SC_SIDE + 2)
        self.pi = np.zeros(PI_SIZE, dtype=np.int64)
        self.pf = np.zeros(PF_SIZE)
        self.sides = (Side.LEFT, Side.RIGHT)
        for k, side in enumerate(self.sides):
            d = proto.drives[side]
            sc = d.scaling
            if sc is None:  # no constants: Python decodes (values are None)
                continue
            self.scales[k * _SC_SIDE:(k + 1) * _SC_SIDE] = (
                sc.sign, sc.position.factor, sc.velocity.factor, sc.current_feedback.factor,
                sc.current_command.factor)
            for cob, (drive, pdo) in proto._routes.items():
                if drive is d and pdo in _PDO_ROUTE and cob < N_IDS:
                    self.routes[cob] = _PDO_ROUTE[pdo] + 8 * k
            for cob, drive in proto._commands.items():
                if drive is d and cob < N_IDS:
                    self.routes[cob] = R_COMMAND + 8 * k
        self.routes[RATE_ID] = R_DMU
        self.routes[ACCEL_ID] = R_DMU + 1
        self.scales[SC_GYRO] = proto.imu._g
        self.scales[SC_ACCEL] = proto.imu._a
        self.load()

    def load(self) -> None:
        """The protocol object's state into the arrays."""
        p, pi, pf = self.proto, self.pi, self.pf
        pi[PI_FRAMES_TOTAL] = p.frames_total
        pi[PI_DRIVE_FEEDBACK] = p.frames["drive_feedback"]
        pi[PI_IMU_FRAMES] = p.frames["imu"]
        pi[PI_OWN_TX] = p.frames["own_tx"]
        imu = p.imu
        pi[PI_SAMPLES], pi[PI_GAPS], pi[PI_DUPLICATES] = imu.samples, imu.gaps, imu.duplicates
        pi[PI_UNPAIRED], pi[PI_BAD_STATUS] = imu.unpaired, imu.bad_status
        pi[PI_LAST_SEQ] = -1 if imu._last_seq is None else imu._last_seq
        pi[PI_DMU_SEEN] = 0
        pf[PF_IMU_LAST_T] = math.nan if imu.last_data_t is None else imu.last_data_t
        for k, kind in enumerate((RATE_ID, ACCEL_ID)):
            h = imu._pending.get(kind)
            pi[PI_PEND + k] = h is not None
            if h is not None:
                pi[PI_PEND_X + k], pi[PI_PEND_Y + k], pi[PI_PEND_Z + k] = h.x, h.y, h.z
                pi[PI_PEND_STATUS + k], pi[PI_PEND_SEQ + k] = h.status, h.seq
                pf[PF_PEND_T + k] = h.timestamp
        for k, side in enumerate(self.sides):
            d = p.drives[side]
            pi[PI_STATE + k] = -1 if d.state is None else _STATES.index(d.state)
            pi[PI_SW + k] = -1 if d.statusword is None else d.statusword
            pi[PI_FB_SEEN + k] = 0
            pf[PF_LAST_FEEDBACK + k] = _nan(d.last_feedback)
            pf[PF_POSITION + k] = _nan(d.position)
            pf[PF_VELOCITY + k] = _nan(d.velocity)
            pf[PF_CURRENT + k] = _nan(d.current)

    def store(self) -> None:
        """The arrays' state back into the protocol object."""
        p, pi, pf = self.proto, self.pi, self.pf
        p.frames_total = int(pi[PI_FRAMES_TOTAL])
        p.frames["drive_feedback"] = int(pi[PI_DRIVE_FEEDBACK])
        p.frames["imu"] = int(pi[PI_IMU_FRAMES])
        p.frames["own_tx"] = int(pi[PI_OWN_TX])
        imu = p.imu
        imu.samples, imu.gaps = int(pi[PI_SAMPLES]), int(pi[PI_GAPS])
        imu.duplicates, imu.unpaired = int(pi[PI_DUPLICATES]), int(pi[PI_UNPAIRED])
        imu.bad_status = int(pi[PI_BAD_STATUS])
        imu._last_seq = None if pi[PI_LAST_SEQ] < 0 else int(pi[PI_LAST_SEQ])
        imu.last_data_t = _none(pf[PF_IMU_LAST_T])
        if pi[PI_DMU_SEEN]:
            if imu.state != StreamState.IDLE:
                imu.state = StreamState.STREAMING
            p._imu_lost_reported = False
        imu._pending = {}
        for k, kind in enumerate((RATE_ID, ACCEL_ID)):
            if pi[PI_PEND + k]:
                imu._pending[kind] = DmuHalf(kind, int(pi[PI_PEND_X + k]),
                                             int(pi[PI_PEND_Y + k]), int(pi[PI_PEND_Z + k]),
                                             int(pi[PI_PEND_STATUS + k]),
                                             int(pi[PI_PEND_SEQ + k]), float(pf[PF_PEND_T + k]))
        for k, side in enumerate(self.sides):
            d = p.drives[side]
            d.state = None if pi[PI_STATE + k] < 0 else _STATES[int(pi[PI_STATE + k])]
            d.statusword = None if pi[PI_SW + k] < 0 else int(pi[PI_SW + k])
            if pi[PI_FB_SEEN + k]:
                d.lost = False
            d.last_feedback = _none(pf[PF_LAST_FEEDBACK + k])
            d.position = _none(pf[PF_POSITION + k])
            d.velocity = _none(pf[PF_VELOCITY + k])
            d.current = _none(pf[PF_CURRENT + k])


def _nan(v: float | None) -> float:
    return math.nan if v is None else float(v)


def _none(v: float) -> float | None:
    return None if math.isnan(v) else float(v)



# --- compiled ---
@njit(cache=True)
def _state_of(sw: int, mask: I64, value: I64) -> int:
    for k in range(mask.size):
        if sw & mask[k] == value[k]:
            return k
    return -1


@njit(cache=True)
def _u16(d: NDArray[np.uint8], k: int) -> int:
    return int(d[k]) | (int(d[k + 1]) << 8)


@njit(cache=True)
def _i16(d: NDArray[np.uint8], k: int) -> int:
    v = _u16(d, k)
    return v - 65536 if v >= 32768 else v


@njit(cache=True)
def _i32(d: NDArray[np.uint8], k: int) -> int:
    v = _u16(d, k) | (_u16(d, k + 2) << 16)
    return v - 4294967296 if v >= 2147483648 else v


@njit(cache=True)
def decode(route: int, t: float, dlc: int, data: NDArray[np.uint8], sc: F64, pi: I64,
           pf: F64, st_mask: I64, st_value: I64, fault: int, v: F64) -> int:
    """One frame of a routed ID (``data``: its bytes, at least ``dlc``), as KrangProtocol
    decodes it: updates the protocol state
    and returns the event's kind (fk.EV_*, with side · 8 added, the values in ``v``), -2
    for none (half a DMU sample, a duplicate), or -1 when Python must decode it (nothing
    changed)."""
    if route >= R_DMU:
        if dlc != 8:
            return -1
        k = route - R_DMU
        pi[PI_FRAMES_TOTAL] += 1
        pi[PI_IMU_FRAMES] += 1
        pi[PI_DMU_SEEN] = 1
        pf[PF_IMU_LAST_T] = t
        hx, hy, hz = _i16(data, 0), _i16(data, 2), _i16(data, 4)
        status, seq = int(data[6]), int(data[7])
        if pi[PI_LAST_SEQ] >= 0 and seq == pi[PI_LAST_SEQ]:
            pi[PI_DUPLICATES] += 1
            return -2
        if pi[PI_PEND + k]:  # a second half of the same kind before its partner
            pi[PI_PEND + k] = 0
            pi[PI_UNPAIRED] += 1
        o = 1 - k
        if not pi[PI_PEND + o] or pi[PI_PEND_SEQ + o] != seq:
            if pi[PI_PEND + o]:  # the partner belongs to another sample
                pi[PI_PEND + o] = 0
                pi[PI_UNPAIRED] += 1
            pi[PI_PEND + k] = 1
            pi[PI_PEND_X + k], pi[PI_PEND_Y + k], pi[PI_PEND_Z + k] = hx, hy, hz
            pi[PI_PEND_STATUS + k], pi[PI_PEND_SEQ + k] = status, seq
            pf[PF_PEND_T + k] = t
            return -2
        pi[PI_PEND + o] = 0
        if k == 0:
            rx, ry, rz, rst = hx, hy, hz, status
            ax, ay, az, ast = pi[PI_PEND_X + o], pi[PI_PEND_Y + o], pi[PI_PEND_Z + o], pi[
                PI_PEND_STATUS + o]
        else:
            ax, ay, az, ast = hx, hy, hz, status
            rx, ry, rz, rst = pi[PI_PEND_X + o], pi[PI_PEND_Y + o], pi[PI_PEND_Z + o], pi[
                PI_PEND_STATUS + o]
        if pi[PI_LAST_SEQ] >= 0:
            pi[PI_GAPS] += (seq - pi[PI_LAST_SEQ]) % 256 - 1
        pi[PI_LAST_SEQ] = seq
        pi[PI_SAMPLES] += 1
        if rst or ast:
            pi[PI_BAD_STATUS] += 1
        g, a = sc[SC_GYRO], sc[SC_ACCEL]
        v[0], v[1], v[2] = rx * g, ry * g, rz * g
        v[3], v[4], v[5] = ax * a, ay * a, az * a
        v[6], v[7], v[8] = seq, rst, ast
        return fk.EV_IMU
    side = route // 8
    kind = route % 8
    base = side * _SC_SIDE
    if kind == R_COMMAND:
        if dlc != 4:
            return -1
        pi[PI_FRAMES_TOTAL] += 1
        pi[PI_OWN_TX] += 1
        v[0] = sc[base] * (_i16(data, 2) * sc[base + 4])
        v[1] = _u16(data, 0)
        return fk.EV_COMMAND + 8 * side
    need = 2 if kind == R_STATUSWORD else 4 if kind == R_CURRENT else 6
    if dlc < need:
        return -1
    sw = _u16(data, 0)
    state = _state_of(sw, st_mask, st_value)
    if state == fault and pi[PI_STATE + side] != fault:
        return -1  # the fault event and its counts: Python
    pi[PI_FRAMES_TOTAL] += 1
    pi[PI_DRIVE_FEEDBACK] += 1
    pf[PF_LAST_FEEDBACK + side] = t
    pi[PI_FB_SEEN + side] = 1
    pi[PI_SW + side] = sw
    pi[PI_STATE + side] = state
    v[1] = sw
    if kind == R_POSITION:
        v[0] = sc[base] * (_i32(data, 2) * sc[base + 1])
        pf[PF_POSITION + side] = v[0]
        return fk.EV_POSITION + 8 * side
    if kind == R_VELOCITY:
        v[0] = sc[base] * (_i32(data, 2) * sc[base + 2])
        pf[PF_VELOCITY + side] = v[0]
        return fk.EV_OTHER + 8 * side
    if kind == R_CURRENT:
        v[0] = sc[base] * (_i16(data, 2) * sc[base + 3])
        pf[PF_CURRENT + side] = v[0]
        return fk.EV_CURRENT + 8 * side
    return fk.EV_OTHER + 8 * side  # the statusword TPDO


@njit(cache=True)
def estimate_frame(route: int, t: float, dlc: int, data: NDArray[np.uint8], sc: F64,
                   pi: I64, pf: F64, st_mask: I64, st_value: I64, fault: int, e: tuple,
                   ts: F64, ti: I64, ff: F64, fc: I64, v: F64, out: F64) -> int:
    """One frame of a routed ID: ``decode``, then its event into the feed
    (``feed_kernel.feed_event``). Returns -1 (Python must decode it: nothing changed), -2
    (no event: half a DMU sample, a duplicate), else ``4 · code + r``: code the event's
    (kind + 8 · side, the values in ``v``), r the feed's result (IGNORED, UPDATED, or
    PRE_INIT: the filter does not run yet, the event goes to Python's initialization)."""
    code = decode(route, t, dlc, data, sc, pi, pf, st_mask, st_value, fault, v)
    if code < 0:
        return code
    r = fk.feed_event(e, ts, ti, ff, fc, code % 8, code // 8, t, v, out)
    return 4 * code + r


# --- the per-frame call with its arrays held in one object ---
@structref.register
class _FrameArgsType(types.StructRef):
    def preprocess_fields(self, fields):  # type: ignore[no-untyped-def]
        return tuple((name, types.unliteral(typ)) for name, typ in fields)


class FrameArgs(structref.StructRefProxy):
    """What ``estimate_frame`` takes besides the frame, in one object (``frame_args``):
    numba unboxes it as one argument, where the 29 arrays it holds (12 and the EKF's tuple
    of 17) were unboxed one by one on every call (1.45 against 0.25 µs in a test of 30
    arrays), and the frame's bytes go as they are, not through ``np.frombuffer`` (0.4 µs).
    The daemon's per-frame estimator call on krang-drive-1: 6.72 → 4.96 µs a frame, the
    estimates identical (bench/bench_dispatch.py)."""


_ARG_FIELDS = ("sc", "pi", "pf", "st_mask", "st_value", "fault", "e", "ts", "ti", "ff", "fc",
               "v", "out")
structref.define_proxy(FrameArgs, _FrameArgsType, list(_ARG_FIELDS))


def frame_args(sc: F64, pi: I64, pf: F64, st_mask: I64, st_value: I64, fault: int, e: tuple,
               ts: F64, ti: I64, ff: F64, fc: I64, v: F64, out: F64) -> FrameArgs | tuple:
    """``estimate_frame``'s arguments after the frame's, held (the arrays themselves, not
    copies: the kernel works on them in place). A tuple where numba's JIT is disabled."""
    args = (sc, pi, pf, st_mask, st_value, fault, e, ts, ti, ff, fc, v, out)
    if numba.config.DISABLE_JIT:
        return args
    return FrameArgs(*args)


@njit(cache=True)
def estimate_frame_held(route: int, t: float, dlc: int, data: bytes, a: FrameArgs) -> int:
    """``estimate_frame`` with the arguments ``frame_args`` holds; ``data`` the frame's
    bytes. Same code, same results, bit for bit."""
    return estimate_frame(route, t, dlc, data, a.sc, a.pi, a.pf, a.st_mask, a.st_value,  # type: ignore[arg-type]
                          a.fault, a.e, a.ts, a.ti, a.ff, a.fc, a.v, a.out)


# state_row's layout: the filter's time, the six states, their σ, the health flag, the
# torque source (``ekf_cycle.SOURCES`` index)
ROW_T, ROW_X, ROW_SIGMA, ROW_OK, ROW_SOURCE = 0, 1, 7, 13, 14
ROW_SIZE = 15


@njit(cache=True)
def state_row(a: FrameArgs, row: F64) -> bool:
    """The numbers of a state message into ``row`` (ROW_*): ``EstimatorFeed.estimate``'s
    time, state and σ (``ekf_kernel.reported_sigma_into``), ``feed_kernel.ok_flag`` and the
    torque source, in one call for the 1,000 states a second (10.0 µs in Python objects,
    an ``Estimate`` and its arrays). False, ``row`` untouched, before the filter runs."""
    e = a.e
    x, P, fs = e[3], e[4], e[12]
    t = fs[cyc.FS_T]
    if math.isnan(t):
        return False
    row[ROW_T] = t
    for i in range(6):
        row[ROW_X + i] = x[i]
    kern.reported_sigma_into(e[1], x, P, e[6], row[ROW_SIGMA:ROW_SIGMA + 6])
    row[ROW_OK] = 1.0 if fk.ok_flag(e, a.ff) else 0.0
    row[ROW_SOURCE] = a.ti[cyc.TI_SOURCE]
    return True


_SIDES = (Side.LEFT, Side.RIGHT)
_PDO_OF = {R_POSITION: Pdo.POSITION, R_VELOCITY: Pdo.VELOCITY, R_CURRENT: Pdo.CURRENT,
           R_STATUSWORD: Pdo.STATUSWORD}


def event_of(route: int, t: float, v: F64) -> Event:
    """The event ``decode`` returned as numbers, as the object ``KrangProtocol`` gives."""
    if route >= R_DMU:
        return ImuSample(t, int(v[6]), (float(v[0]), float(v[1]), float(v[2])),
                         (float(v[3]), float(v[4]), float(v[5])), int(v[7]), int(v[8]))
    side, kind = _SIDES[route // 8], route % 8
    if kind == R_COMMAND:
        return CurrentCommandSeen(side, t, float(v[0]), int(v[1]))
    return WheelFeedback(side, _PDO_OF[kind], t,
                         None if kind == R_STATUSWORD else float(v[0]), int(v[1]))
