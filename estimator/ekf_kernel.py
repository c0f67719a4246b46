"""The EKF's numerical cycle as compiled kernels (numba): linearization of the Kane
dynamics, the prediction step, the four measurement models and the gated Joseph update.

``estimator.ekf.KrangEkf`` owns the state and the bookkeeping (time, late samples, counts,
health) and calls these with its arrays; the math of each kernel is documented in that
module's docstring. All arrays are float64 and C-contiguous; kernels write into the arrays
given and allocate only small temporaries. No fast-math: results are IEEE-exact, so the
same inputs give bit-identical outputs online and in replay.

Why compiled: one 1 kHz cycle is ~150 operations on 3..16-element arrays; as numpy calls
they cost 1-4 µs each (532 µs a cycle), compiled the whole cycle is a few µs of arithmetic.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from estimator.imu_kinematics import specific_force_into
from estimator.kane_kernel import BL, BR, GRAV, KAPPA, qdd_jacobians_into, wheel_rates
from estimator.kernel_cache import njit

__all__ = ["LIN_SIZE", "N_SENSOR_ROWS", "OUT_SIZE", "SENSORS", "SENSOR_DIMS",
           "SENSOR_OFFSETS", "STATS_SIZE", "TC_SIZE", "linearize", "measure", "predict",
           "sensor_model"]

Vec = NDArray[np.float64]
N = 21  # state dimension (estimator.ekf.N_STATE)
PARAM_COLS = (12, 13, 14, 16, 17)  # η, b, push, torque disturbances: enter through qdd

# measurement slots: both wheels' angles, both wheels' rates, gyro, accelerometer, and each
# wheel's angle alone (the drives send their positions in separate frames, each timestamped)
SENSORS = ("encoders", "encoder_rates", "gyro", "accel", "encoder_left", "encoder_right")
SENSOR_DIMS = (2, 2, 3, 3, 1, 1)
SENSOR_OFFSETS = (0, 2, 4, 7, 10, 11)
N_SENSOR_ROWS = 12
N_SLOTS = 6


class _Layout:
    """Offsets into one packed float64 vector, declared a field per line in order: adding
    a field is one line and cannot shift another's slot."""

    def __init__(self) -> None:
        self.size = 0

    def field(self, n: int = 1) -> int:
        off = self.size
        self.size += n
        return off


# the kernels' constants vector ``tc`` (built by KrangEkf._kernel_constants)
_tc = _Layout()
TORQUE_ABS = _tc.field()  # N·m
TORQUE_REL = _tc.field()  # of |τ_cmd|
TORQUE_COMMON = _tc.field()  # of τ_cmd, one factor for both wheels
FRICTION = _tc.field()  # N·m·s/rad
TORQUE_CORR = _tc.field()  # s
# the factor on the torque disturbances' process noise (variance) that the innovations ask
# for, within torque_noise_scale_range (ekf_cycle._adapt_torque_noise; 1 while
# torque_noise_adapt_s is 0)
TORQUE_SCALE = _tc.field()
# s, the time the torque disturbances' means and covariances decay with: TORQUE_CORR, and
# PUSH_TIME while the push alarm is raised (ekf_cycle._push_detector; their process noise
# stays that of TORQUE_CORR): a shove's yaw moment lasts as long as the shove
TORQUE_DECAY = _tc.field()
PUSH_TIME = _tc.field()  # s
PUSH_POINT = _tc.field(3)  # m, x1y1z1
R_IMU = _tc.field(3)  # m, x1y1z1
S_IMU = _tc.field(9)  # row-major: rows are the sensor axes in x1y1z1
VAR_ENC = _tc.field()  # rad², encoder angle (quantization)
VAR_RATE = _tc.field()  # (rad/s)², encoder rate
VAR_GYRO = _tc.field()  # (rad/s)²
VAR_ACC = _tc.field()  # (m/s²)²
Q_RATE = _tc.field(N)  # process noise per second of each state (diagonal)
GATES = _tc.field(13)  # χ² gate by measurement dimension 0..12
VAR_ENC_TIME = _tc.field(2)  # s², left/right timestamp spread of the drives' frames
# s², the spread of the IMU's latency error: the estimate's time base, which no state holds
# (reported_sigma_into)
VAR_TIME_BASE = _tc.field()
# m/s, rad/s: ẋ and ψ̇ when the pose's zero was taken (the first start's: a restart goes on
# in its frame). x and ψ count from that pose, which the same shift dated ε off, so theirs
# is off by (rate - this) ε
TIME_BASE_RATE0 = _tc.field(2)
ZERO_RATE = _tc.field(2)  # rad/s, left/right wheel rate (to the body) where the zero was taken
# s, how far the sample being applied lies after the filter's time (set by ekf_cycle.update
# around the update, 0 otherwise): a sample closer than min_predict_s, or late, is applied
# without a predict to its own time, and the encoder model reads its angle that far ahead
SAMPLE_AHEAD = _tc.field()
# per state, the conditions (bits) under which an update must not move it, and HOLD_ON the
# conditions in force (set by ekf_cycle.update around each update, 0 otherwise): a state
# with a bit of HOLD_ON set has its gain row zeroed, a Schmidt ("consider") update, exact in
# Joseph form for any gain
HOLD = _tc.field(N)
HOLD_ON = _tc.field()
HOLD_SHOVE = 1  # during a push alarm: the biases, η and b
HOLD_SLOW_L = 2  # the left wheel's rate near its 1-s average: δ_L (EkfTuning.latency_hold_*)
HOLD_SLOW_R = 4  # the same for the right wheel: δ_R
TC_SIZE = _tc.size

# the linearization buffer ``lin`` (LIN_SIZE,): J = ∂qdd/∂state (3,21), qdd (3,),
# dtau = ∂qdd/∂τ (3,2), A⁻¹ (3,3), and the point (x, τ) it was taken at
_lin = _Layout()
LIN_J = _lin.field(3 * N)
LIN_QDD = _lin.field(3)
LIN_DTAU = _lin.field(6)
LIN_AINV = _lin.field(9)
LIN_X = _lin.field(N)
LIN_TAU = _lin.field(2)
LIN_SIZE = _lin.size

# one update's outputs ``out`` (OUT_SIZE,): innovations y at SENSOR_OFFSETS, the innovation
# covariance (12,12) whose diagonal blocks are each sensor's S, then per sensor slot its
# NIS, accepted flag (1/0) and present flag (1/0)
_out = _Layout()
OUT_Y = _out.field(N_SENSOR_ROWS)
OUT_S = _out.field(N_SENSOR_ROWS * N_SENSOR_ROWS)
OUT_NIS = _out.field(N_SLOTS)
OUT_ACCEPTED = _out.field(N_SLOTS)
OUT_PRESENT = _out.field(N_SLOTS)
OUT_W = _out.field(2)  # rad/s, the wheels' predicted rates relative to the body (prior)
OUT_SIZE = _out.size

# per-sensor statistics ``stats`` (STATS_SIZE,) int64: (updates, gated) per slot, then a ring
# of the last RING gating outcomes per slot with its position, fill and sum
RING = 200
_st = _Layout()
ST_COUNTS = _st.field(2 * N_SLOTS)
ST_POS = _st.field(N_SLOTS)
ST_FILL = _st.field(N_SLOTS)
ST_SUM = _st.field(N_SLOTS)
ST_RING = _st.field(N_SLOTS * RING)
STATS_SIZE = _st.size



@njit(cache=True)
def linearize(mc: Vec, tc: Vec, x: Vec, tau: Vec, lin: Vec) -> None:
    """qdd and J = ∂qdd/∂state (3,21) at the state x with the commanded torques tau, into
    ``lin`` (layout above), with the point they were taken at.

    Wheel torques τ_i = η τ_cmd,i - b (θ̇_i + φ̇) + d_i and a push F along x0 at the push
    point."""
    J = lin[LIN_J:LIN_QDD].reshape((3, N))
    qdd = lin[LIN_QDD:LIN_DTAU]
    dtau = lin[LIN_DTAU:LIN_AINV].reshape((3, 2))
    ainv = lin[LIN_AINV:LIN_X].reshape((3, 3))
    q = mc[KAPPA] - x[2]
    s, c = math.sin(q), math.cos(q)
    eta, fric, push = x[12], x[13], x[14]
    rel_l, rel_r = wheel_rates(mc, x[3], x[4], x[5])
    tl = eta * tau[0] - fric * rel_l + x[16]
    tr = eta * tau[1] - fric * rel_r + x[17]
    px, py, pz = tc[PUSH_POINT], tc[PUSH_POINT + 1], tc[PUSH_POINT + 2]
    # generalized force of a unit force along x0 at the push point (seed §5.3)
    e1, e2, e3 = 1.0, px, -(c * py + s * pz)
    dq = np.empty(3)
    dqd = np.empty((3, 3))
    qdd_jacobians_into(mc, s, c, x[3], x[4], x[5], tl, tr, push * e1, push * e2, push * e3,
                       qdd, dq, dqd, dtau, ainv)
    de3 = s * py - c * pz  # the push's generalized force turns with the body: ∂e3/∂q
    for i in range(N):
        J[0, i] = J[1, i] = J[2, i] = 0.0
    for i in range(3):
        d0, d1 = dtau[i, 0], dtau[i, 1]
        a1, a2, a3 = ainv[i, 0], ainv[i, 1], ainv[i, 2]
        J[i, 2] = -(dq[i] + push * a3 * de3)  # ∂/∂φ = -∂/∂q_imu
        # friction makes the torque depend on the speeds too: ∂rel/∂(ẋ, ψ̇, φ̇)
        J[i, 3] = dqd[i, 0] - fric * (d0 + d1) * mc[BR]
        J[i, 4] = dqd[i, 1] - fric * (d1 - d0) * mc[BL]
        J[i, 5] = dqd[i, 2] - fric * (d0 + d1)
        J[i, 12] = d0 * tau[0] + d1 * tau[1]
        J[i, 13] = -(d0 * rel_l + d1 * rel_r)
        J[i, 14] = a1 * e1 + a2 * e2 + a3 * e3
        J[i, 16] = d0
        J[i, 17] = d1
    for i in range(N):
        lin[LIN_X + i] = x[i]
    lin[LIN_TAU], lin[LIN_TAU + 1] = tau[0], tau[1]


@njit(cache=True)
def _qdd_now(mc: Vec, tc: Vec, x: Vec, tau: Vec, lin: Vec, out: Vec) -> None:
    """qdd at the current state: the last linearization to first order, or a new one when
    the torque changed since."""
    if lin[LIN_TAU] != tau[0] or lin[LIN_TAU + 1] != tau[1]:
        linearize(mc, tc, x, tau, lin)
        for i in range(3):
            out[i] = lin[LIN_QDD + i]
        return
    qdd_first_order(x, lin, out)


@njit(cache=True)
def qdd_first_order(x: Vec, lin: Vec, out: Vec) -> None:
    """qdd at ``x`` from the last linearization, to first order (lin untouched)."""
    for i in range(3):
        acc = lin[LIN_QDD + i]
        for k in range(N):
            acc += lin[LIN_J + N * i + k] * (x[k] - lin[LIN_X + k])
        out[i] = acc


@njit(cache=True)
def reported_sigma_into(tc: Vec, x: Vec, P: Vec, lin: Vec, out: Vec) -> None:
    """The reported σ of (x, ψ, φ, ẋ, ψ̇, φ̇) (m, rad, rad, m/s, rad/s, rad/s) into out[:6]:
    √ of P's diagonal plus (rate × σ_t)², with σ_t² = tc[VAR_TIME_BASE]. Every sensor is
    dated by its latency against the IMU's, so an error ε of the IMU's latency shifts the
    whole estimate in time, consistently with every measurement: no update can see it, and
    the state at the reported time is off by its rate times ε (ψ at 1.5 rad/s: 0.15 mrad
    a 0.1 ms). The positions' rates are the state's (x's and ψ's less those at the pose's
    zero, TIME_BASE_RATE0), the rates' the model's qdd."""
    v = tc[VAR_TIME_BASE]
    time_base_rates(tc, x, lin, out)  # the rates first, then σ in their place
    for i in range(6):
        out[i] = math.sqrt(P[i, i] + v * out[i] * out[i])


@njit(cache=True)
def time_base_rates(tc: Vec, x: Vec, lin: Vec, out: Vec) -> None:
    """How fast each of (x, ψ, φ, ẋ, ψ̇, φ̇) moves off with a shift of the time base, into
    out[:6]: ẋ and ψ̇ less their values at the pose's zero, φ̇, and the model's qdd."""
    out[0] = x[3] - tc[TIME_BASE_RATE0]
    out[1] = x[4] - tc[TIME_BASE_RATE0 + 1]
    out[2] = x[5]
    qdd_first_order(x, lin, out[3:6])


@njit(cache=True)
def _torque_var(mc: Vec, tc: Vec, x: Vec, tau: Vec) -> tuple[float, float]:
    """Stationary variances (N·m²) of the wheel-torque disturbances d_L, d_R."""
    rel_l, rel_r = wheel_rates(mc, x[3], x[4], x[5])
    sl = tc[TORQUE_ABS] + tc[TORQUE_REL] * abs(tau[0]) + tc[FRICTION] * abs(rel_l)
    sr = tc[TORQUE_ABS] + tc[TORQUE_REL] * abs(tau[1]) + tc[FRICTION] * abs(rel_r)
    return sl * sl, sr * sr


@njit(cache=True)
def _transition(J: Vec, dt: float, decay: float, a_d: float, F: Vec) -> None:
    """F_d = I + F dt + the dt²/2 terms of the positions, from J = ∂qdd/∂state (3,21); F
    must be the identity outside the entries written here."""
    half = 0.5 * dt * dt
    for i in range(3):
        for k in range(2, 6):
            F[i, k] = J[i, k] * half
            F[3 + i, k] = J[i, k] * dt
        F[i, 3 + i] += dt
        F[3 + i, 3 + i] += 1.0
        for k in PARAM_COLS:
            F[i, k] = J[i, k] * half
            F[3 + i, k] = J[i, k] * dt
    F[2, 2] += 1.0  # the one diagonal entry the loop above overwrote
    F[14, 14] = decay
    F[16, 16] = F[17, 17] = a_d


@njit(cache=True)
def _advance_mean(x: Vec, acc: Vec, dt: float, decay: float, a_d: float) -> None:
    """Constant acceleration over the step: q += qd dt + qdd dt²/2, qd += qdd dt. (Euler's
    q += qd_new dt would leave the rates behind by qdd dt/2: 1.4 mm/s at 2.7 m/s².) The push
    decays over its time constant, the torque disturbances by their correlation."""
    half = 0.5 * dt * dt
    for i in range(3):
        x[i] += x[3 + i] * dt + acc[i] * half
        x[3 + i] += acc[i] * dt
    x[14] *= decay
    x[16] *= a_d
    x[17] *= a_d


@njit(cache=True)
def _process_noise(mc: Vec, tc: Vec, x: Vec, tau: Vec, dt: float, a_d: float, Q: Vec) -> None:
    """q_rate dt on the diagonal; the torque disturbances' σ²(1 - a²) on top."""
    for i in range(N):
        for j in range(N):
            Q[i, j] = 0.0
        Q[i, i] = tc[Q_RATE + i] * dt
    vl, vr = _torque_var(mc, tc, x, tau)
    g = (1.0 - a_d * a_d) * tc[TORQUE_SCALE]
    # the common factor ε (d_i = ε τ_i): rank one, [τ_L, τ_R]ᵀ [τ_L, τ_R] σ_c²
    cl, cr = tc[TORQUE_COMMON] * tau[0], tc[TORQUE_COMMON] * tau[1]
    Q[16, 16] += (vl + cl * cl) * g
    Q[17, 17] += (vr + cr * cr) * g
    Q[16, 17] += cl * cr * g
    Q[17, 16] += cl * cr * g


@njit(cache=True)
def _propagate_covariance(F: Vec, P: Vec, Q: Vec, A: Vec) -> None:
    """P = F P Fᵀ + Q, symmetrized, skipping F's zeros (F is the identity plus 6x9 + 3
    entries); A (20,20) is scratch."""
    for i in range(N):
        for j in range(N):
            A[i, j] = 0.0
        for k in range(N):
            f = F[i, k]
            if f != 0.0:
                for j in range(N):
                    A[i, j] += f * P[k, j]
    for i in range(N):
        for j in range(N):
            P[i, j] = Q[i, j]
    for j in range(N):
        for k in range(N):
            f = F[j, k]
            if f != 0.0:
                for i in range(N):
                    P[i, j] += A[i, k] * f
    for i in range(N):
        for j in range(i + 1, N):
            m = 0.5 * (P[i, j] + P[j, i])
            P[i, j] = m
            P[j, i] = m


@njit(cache=True)
def predict(mc: Vec, tc: Vec, x: Vec, P: Vec, tau: Vec, dt: float, n: int, F: Vec, Q: Vec,
            lin: Vec) -> None:
    """``n`` prediction steps of ``dt`` s each: the mean with the step's acceleration held
    constant, F_d its Jacobian (I + F dt + the dt²/2 terms of the positions),
    P = F_d P F_dᵀ + Q, then a new linearization.

    F (20,20) must be the identity outside the entries written here; Q (20,20) receives the
    last step's process noise: q_rate dt on the diagonal, and for the torque disturbances,
    first-order Gauss-Markov processes of correlation time τ_c, σ²(1 - a²) with
    a = exp(-dt/τ_c) and σ² from ``_torque_var``."""
    J = lin[LIN_J:LIN_QDD].reshape((3, N))
    acc = np.empty(3)
    A = np.empty((N, N))
    decay = 1.0 - dt / tc[PUSH_TIME]
    a_d = math.exp(-dt / tc[TORQUE_DECAY])
    a_q = math.exp(-dt / tc[TORQUE_CORR])
    for _ in range(n):
        _qdd_now(mc, tc, x, tau, lin, acc)
        _transition(J, dt, decay, a_d, F)
        _advance_mean(x, acc, dt, decay, a_d)
        _process_noise(mc, tc, x, tau, dt, a_q, Q)
        _propagate_covariance(F, P, Q, A)
        linearize(mc, tc, x, tau, lin)


@njit(cache=True)
def _wheel_row(mc: Vec, tc: Vec, x: Vec, row: int, base: int, sign: float, h: Vec, H: Vec,
               R: Vec) -> None:
    """One wheel's row of the encoder models: with ``base`` 0 its angle θ + φ + c (the
    encoders' zero c is state 15), with ``base`` 3 its rate θ̇ + φ̇; ``sign`` -1 left, +1
    right (the rows of B applied to (x, ψ, φ) or (ẋ, ψ̇, φ̇))."""
    H[row, base] = mc[BR]
    H[row, base + 1] = sign * mc[BL]
    H[row, base + 2] = 1.0
    h[row] = H[row, base] * x[base] + H[row, base + 1] * x[base + 1] + x[base + 2]
    if base == 0:
        H[row, 15] = 1.0
        h[row] += x[15]
        # the zero's difference between the wheels (state 20, as a heading): the encoders
        # see ψ + ζ
        H[row, 20] = sign * mc[BL]
        h[row] += H[row, 20] * x[20]
        side = 0 if sign < 0.0 else 1
        rate = wheel_rates(mc, x[3], x[4], x[5])[side]
        # the drive's latency is δ (state 18 + side) longer than the configured one the
        # feed dated the frame with: the angle read is the one of δ earlier, θ - ω δ; the
        # zero, read the same way at the wheel rate ω₀ (a flying start), carries -ω₀ δ
        dl = x[18 + side]
        dw = rate - tc[ZERO_RATE + side]
        # and the sample lies SAMPLE_AHEAD after the filter's time: θ + ω·ahead
        ahead = tc[SAMPLE_AHEAD]
        h[row] += rate * ahead - dw * dl
        H[row, 18 + side] = -dw
        H[row, 3] = (ahead - dl) * mc[BR]
        H[row, 4] = (ahead - dl) * sign * mc[BL]
        H[row, 5] = ahead - dl
        # a frame stamped σ_t off its sampling instant is off by (wheel rate) σ_t
        R[row, row] = tc[VAR_ENC] + rate * rate * tc[VAR_ENC_TIME + side]
    else:
        R[row, row] = tc[VAR_RATE]


@njit(cache=True)
def sensor_model(mc: Vec, tc: Vec, slot: int, x: Vec, tau: Vec, lin: Vec, h: Vec, H: Vec,
                 R: Vec) -> int:
    """Prediction h, Jacobian H (rows, 21) and noise R of sensor ``slot`` (index into
    SENSORS) at the state x; returns its dimension. Rows of h, H and R beyond it are left."""
    m = SENSOR_DIMS[slot]
    for i in range(m):
        for k in range(N):
            H[i, k] = 0.0
        for k in range(m):
            R[i, k] = 0.0
    if slot == 0 or slot == 1:  # wheel angles θ + φ + c, or rates θ̇ + φ̇, relative to the body
        for i in range(2):
            _wheel_row(mc, tc, x, i, 0 if slot == 0 else 3, -1.0 if i == 0 else 1.0, h, H, R)
        return m
    if slot == 4 or slot == 5:  # one wheel's angle θ + φ + c relative to the body
        _wheel_row(mc, tc, x, 0, 0, -1.0 if slot == 4 else 1.0, h, H, R)
        return m
    q = mc[KAPPA] - x[2]
    sq, cq = math.sin(q), math.cos(q)
    S = tc[S_IMU:S_IMU + 9]
    if slot == 2:  # gyro: S ω_B + bias, ω_B = (φ̇, ψ̇ c, ψ̇ s) in x1y1z1
        psid, phid = x[4], x[5]
        for i in range(3):
            s0, s1, s2 = S[3 * i], S[3 * i + 1], S[3 * i + 2]
            h[i] = s0 * phid + s1 * psid * cq + s2 * psid * sq + x[6 + i]
            H[i, 2] = s1 * (psid * sq) - s2 * (psid * cq)
            H[i, 4] = s1 * cq + s2 * sq
            H[i, 5] = s0
            H[i, 6 + i] = 1.0
            R[i, i] = tc[VAR_GYRO]
        return m
    # accelerometer: S f(q, qd, qdd) + bias with qdd from the Kane dynamics
    acc = np.empty(3)
    _qdd_now(mc, tc, x, tau, lin, acc)  # may relinearize: J after it
    J = lin[LIN_J:LIN_QDD].reshape((3, N))
    f = np.empty(3)
    d_q = np.empty(3)
    d_qd = np.empty((3, 3))
    d_qdd = np.empty((3, 3))
    ri = R_IMU
    specific_force_into(sq, cq, x[3], x[4], x[5], acc[0], acc[1], acc[2], tc[ri],
                        tc[ri + 1], tc[ri + 2], mc[GRAV], f, d_q, d_qd, d_qdd)
    SD = np.empty((3, 3))  # S ∂f/∂qdd
    for i in range(3):
        s0, s1, s2 = S[3 * i], S[3 * i + 1], S[3 * i + 2]
        h[i] = s0 * f[0] + s1 * f[1] + s2 * f[2] + x[9 + i]
        for k in range(3):
            SD[i, k] = s0 * d_qdd[0, k] + s1 * d_qdd[1, k] + s2 * d_qdd[2, k]
        for k in range(N):
            H[i, k] = SD[i, 0] * J[0, k] + SD[i, 1] * J[1, k] + SD[i, 2] * J[2, k]
        H[i, 2] -= s0 * d_q[0] + s1 * d_q[1] + s2 * d_q[2]
        for k in range(3):
            H[i, 3 + k] += s0 * d_qd[0, k] + s1 * d_qd[1, k] + s2 * d_qd[2, k]
        H[i, 9 + i] = 1.0
        R[i, i] = tc[VAR_ACC]
    return m


@njit(cache=True)
def _cholesky(A: Vec, n: int) -> bool:
    """In-place lower Cholesky factor of the leading n x n block; False if not SPD."""
    for j in range(n):
        d = A[j, j]
        for k in range(j):
            d -= A[j, k] * A[j, k]
        if not d > 0.0:  # also catches NaN
            return False
        d = math.sqrt(d)
        A[j, j] = d
        for i in range(j + 1, n):
            v = A[i, j]
            for k in range(j):
                v -= A[i, k] * A[j, k]
            A[i, j] = v / d
    return True


@njit(cache=True)
def _chol_solve(L: Vec, n: int, b: Vec) -> None:
    """b := (L Lᵀ)⁻¹ b in place, for the leading n entries."""
    for i in range(n):
        v = b[i]
        for k in range(i):
            v -= L[i, k] * b[k]
        b[i] = v / L[i, i]
    for i in range(n - 1, -1, -1):
        v = b[i]
        for k in range(i + 1, n):
            v -= L[k, i] * b[k]
        b[i] = v / L[i, i]


@njit(cache=True)
def _innovate(mc: Vec, tc: Vec, slot: int, x: Vec, P: Vec, tau: Vec, lin: Vec, z: Vec,
              y_out: Vec, S_out: Vec, Hs: Vec, Rs: Vec, PHt: Vec) -> float:
    """One sensor's rows: innovation y, H and R into the stacked arrays, P Hᵀ, its own
    block of S; returns its NIS (inf when that block is not positive definite)."""
    h = np.empty(3)
    Hb = np.empty((3, N))
    Rb = np.empty((3, 3))
    off = SENSOR_OFFSETS[slot]
    m = sensor_model(mc, tc, slot, x, tau, lin, h, Hb, Rb)
    for i in range(m):
        y_out[off + i] = z[off + i] - h[i]
        for k in range(N):
            Hs[off + i, k] = Hb[i, k]
        for k in range(m):
            Rs[off + i, off + k] = Rb[i, k]
    # P Hᵀ for these rows, and the sensor's own block of S
    for r in range(off, off + m):
        for i in range(N):
            v = 0.0
            for k in range(N):
                v += P[i, k] * Hs[r, k]
            PHt[i, r] = v
    Sb = np.empty((3, 3))
    for a in range(m):
        for b in range(m):
            v = Rs[off + a, off + b]
            for k in range(N):
                v += Hs[off + a, k] * PHt[k, off + b]
            Sb[a, b] = v
            S_out[off + a, off + b] = v
    yb = np.empty(3)
    for a in range(m):
        yb[a] = y_out[off + a]
    nis = math.inf
    if _cholesky(Sb, m):
        _chol_solve(Sb, m, yb)
        nis = 0.0
        for a in range(m):
            nis += y_out[off + a] * yb[a]
        if not math.isfinite(nis):
            nis = math.inf
    return nis


@njit(cache=True)
def _count(stats: Vec, slot: int, ok: bool) -> None:
    """The outcome into the counts and the ring of the last RING outcomes (1 = gated)."""
    stats[ST_COUNTS + 2 * slot + (0 if ok else 1)] += 1
    pos = stats[ST_POS + slot]
    cell = ST_RING + RING * slot + pos
    stats[ST_SUM + slot] += (0 if ok else 1) - stats[cell]
    stats[cell] = 0 if ok else 1
    stats[ST_POS + slot] = (pos + 1) % RING
    if stats[ST_FILL + slot] < RING:
        stats[ST_FILL + slot] += 1


@njit(cache=True)
def _recount_as_gated(stats: Vec, slot: int) -> None:
    """The last outcome ``_count`` recorded as accepted becomes gated."""
    stats[ST_COUNTS + 2 * slot] -= 1
    stats[ST_COUNTS + 2 * slot + 1] += 1
    cell = ST_RING + RING * slot + (stats[ST_POS + slot] - 1) % RING
    stats[cell] = 1
    stats[ST_SUM + slot] += 1


@njit(cache=True)
def _joint_update(tc: Vec, x: Vec, P: Vec, Hs: Vec, Rs: Vec, PHt: Vec, y_out: Vec, rows: Vec,
                  m: int, K: Vec) -> bool:
    """The accepted rows ``rows[:m]`` together: K = P Hᵀ S⁻¹ (with HOLD_ON, zero on the
    HOLD states), x += K y, P in Joseph form, symmetrized. False (nothing applied) when their
    joint S is not positive definite."""
    S = np.empty((m, m))
    HPHt = np.empty((m, m))
    for a in range(m):
        for b in range(m):
            v = 0.0
            for k in range(N):
                v += Hs[rows[a], k] * PHt[k, rows[b]]
            HPHt[a, b] = v
            S[a, b] = v + Rs[rows[a], rows[b]]
    if not _cholesky(S, m):
        return False
    # K = P Hᵀ S⁻¹, row by row: S K[i]ᵀ = (P Hᵀ)[i]ᵀ
    col = np.empty(m)
    for i in range(N):
        for a in range(m):
            col[a] = PHt[i, rows[a]]
        _chol_solve(S, m, col)
        held = (int(tc[HOLD_ON]) & int(tc[HOLD + i])) != 0
        for a in range(m):
            K[i, a] = 0.0 if held else col[a]
    for i in range(N):
        v = 0.0
        for a in range(m):
            v += K[i, a] * y_out[rows[a]]
        x[i] += v
    # Joseph form (I - KH) P (I - KH)ᵀ + K R Kᵀ, expanded so that every product has the
    # measurement dimension inside: P - K PHtᵀ - (PHt - K HPHt) Kᵀ + K R Kᵀ
    X = np.empty((N, m))  # PHt - K HPHt
    KR = np.empty((N, m))
    for i in range(N):
        for b in range(m):
            v = PHt[i, rows[b]]
            w = 0.0
            for a in range(m):
                v -= K[i, a] * HPHt[a, b]
                w += K[i, a] * Rs[rows[a], rows[b]]
            X[i, b] = v
            KR[i, b] = w
    for i in range(N):
        for j in range(i, N):
            v = P[i, j]
            for a in range(m):
                v += -K[i, a] * PHt[j, rows[a]] - X[i, a] * K[j, a] + KR[i, a] * K[j, a]
            w = P[j, i]
            for a in range(m):
                w += -K[j, a] * PHt[i, rows[a]] - X[j, a] * K[i, a] + KR[j, a] * K[i, a]
            P[i, j] = P[j, i] = 0.5 * (v + w)
    return True


@njit(cache=True)
def measure(mc: Vec, tc: Vec, x: Vec, P: Vec, tau: Vec, lin: Vec, enc: Vec, rate: Vec,
            gyro: Vec, accel: Vec, enc_l: Vec, enc_r: Vec, t: float, out: Vec, K: Vec,
            stats: Vec, last_t: Vec) -> int:
    """One batched update with the sensors whose arrays are not empty: ``enc`` (2,) rad,
    ``rate`` (2,) rad/s, ``gyro`` (3,) rad/s, ``accel`` (3,) m/s², ``enc_l`` and ``enc_r``
    (1,) rad, all taken at ``t`` s.
    Each is gated on its own NIS against the gate for its dimension; the accepted ones
    update x and P together (Joseph form, P symmetrized).

    Writes ``out`` (layout above), the gain into K[:, :m], the per-sensor counts and gating
    ring into ``stats`` and ``t`` into last_t[slot]. Returns m, the number of rows applied.
    A non-positive-definite S is gated (NIS = inf)."""
    z = np.empty(N_SENSOR_ROWS)
    present = np.zeros(N_SLOTS, dtype=np.bool_)
    w = wheel_rates(mc, x[3], x[4], x[5])
    out[OUT_W] = w[0]
    out[OUT_W + 1] = w[1]
    for slot in range(N_SLOTS):
        out[OUT_NIS + slot] = math.nan
        out[OUT_ACCEPTED + slot] = 0.0
        out[OUT_PRESENT + slot] = 0.0
    for slot, v in enumerate((enc, rate, gyro, accel, enc_l, enc_r)):
        if v.size == 0:
            continue
        present[slot] = True
        for i in range(SENSOR_DIMS[slot]):
            z[SENSOR_OFFSETS[slot] + i] = v[i]
    y_out = out[OUT_Y:OUT_S]
    S_out = out[OUT_S:OUT_NIS].reshape((N_SENSOR_ROWS, N_SENSOR_ROWS))
    accepted = np.zeros(N_SLOTS, dtype=np.bool_)
    Hs = np.empty((N_SENSOR_ROWS, N))
    Rs = np.zeros((N_SENSOR_ROWS, N_SENSOR_ROWS))
    PHt = np.empty((N, N_SENSOR_ROWS))
    for slot in range(N_SLOTS):
        if not present[slot]:
            continue
        nis = _innovate(mc, tc, slot, x, P, tau, lin, z, y_out, S_out, Hs, Rs, PHt)
        ok = nis <= tc[GATES + SENSOR_DIMS[slot]]
        accepted[slot] = ok
        out[OUT_NIS + slot] = nis
        out[OUT_ACCEPTED + slot] = 1.0 if ok else 0.0
        out[OUT_PRESENT + slot] = 1.0
        last_t[slot] = t
        _count(stats, slot, ok)
    # the accepted rows, stacked
    rows = np.empty(N_SENSOR_ROWS, dtype=np.int64)
    m = 0
    for slot in range(N_SLOTS):
        if accepted[slot]:
            for i in range(SENSOR_DIMS[slot]):
                rows[m] = SENSOR_OFFSETS[slot] + i
                m += 1
    if m == 0:
        return 0
    if not _joint_update(tc, x, P, Hs, Rs, PHt, y_out, rows, m, K):
        # the blocks were SPD, the whole is not: nothing applied, all counted as gated
        for slot in range(N_SLOTS):
            if accepted[slot]:
                out[OUT_ACCEPTED + slot] = 0.0
                _recount_as_gated(stats, slot)
        return 0
    return m
