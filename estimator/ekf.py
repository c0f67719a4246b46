"""Extended Kalman filter on the Kane model: fuses wheel encoders, gyro and accelerometer
into x, ψ, φ and their rates, with gyro and accelerometer biases.

State (21,), SI units::

    0 x     forward distance, m        3 ẋ   m/s      6-8   gyro bias, rad/s (sensor axes)
    1 ψ     heading, rad               4 ψ̇   rad/s    9-11  accel bias, m/s² (sensor axes)
    2 φ     pitch of the COM, rad      5 φ̇   rad/s    12 η drive-train efficiency (-)
                                                       13 b viscous friction, N·m·s/rad
                                                       14 F push force on the body, N
                                                       15 c encoders' zero, rad
                                                       16-17 d_L, d_R torque disturbance, N·m
                                                       18-19 δ_L, δ_R latency error, s
                                                       20 ζ encoders' zero difference, rad

Process model: the Kane dynamics (``WipModel``) driven by the wheel torques
τ_i = η τ_cmd,i - b (θ̇_i + φ̇) + d_i, with the efficiency η (torque constant × gearbox)
and the wheel-to-body friction b estimated as nearly constant parameters (the model itself
has η = 1 and no friction), and d_i what the model leaves out (current-loop noise, cogging,
gear ripple, floor), a first-order Gauss-Markov process of spread torque_abs_sigma +
torque_rel_sigma·|τ_cmd| per wheel, plus torque_common_sigma·τ_cmd,i of one factor common
to both wheels (the model's error), and correlation time torque_corr_s. As states rather than white
process noise they keep the rates from being over-noised at high frequency while the slow
part of the error still informs the pitch (``docs/estimator.md``, "Consistency").
Discretized per step with the acceleration held over the step; F_d is its exact Jacobian
given the analytic ∂qdd/∂state. Pushes are a state too: a horizontal force F along x0 at a
nominal point of the body (``push_point``), a first-order Gauss-Markov process; without it
the small model noise that makes the accelerometer bias observable through the dynamics
could not follow a push.

The drives' frames reach the host a latency after their sampling instant; the feed dates
each the configured latency before its timestamp, and δ_L, δ_R are how much longer each
drive's true latency is (a random constant, prior spread latency_sigma_s): the encoder
reads θ - (ω - ω₀) δ, ω its rate relative to the body and ω₀ the rate where its zero was
read (0 on the stand). Unmodelled, a latency off by δ moves x and ψ by r ω δ while the
filter, which trusts the encoders most, is sure of both (the real-bus Monte Carlo: ψ
errors 20-50 σ); as states they carry that uncertainty, and are learned while the wheels
accelerate.

The encoders measure θ + φ + c (and the heading as ψ + ζ), with c = -φ at their start-up
zero. ζ is 0 after a standing start; a flying start takes the zero from angles read while
the wheels turn, off by each one's noise and timing spread at its rate, and the difference
of the two is a heading offset no sensor can see: ζ carries it (prior from the zero's
spread, constant), so ψ's covariance does not shrink below it. c is a state because
that φ is itself only estimated: c starts perfectly anti-correlated with the initial pitch
error, so what the dynamics later learn about φ corrects x too.

Measurements, each usable alone and applied when its frame arrives (its own timestamp):
encoder angles (θ + φ relative to the start-up zero, both wheels), encoder rates, gyro
(3 axes through the mounting, plus bias) and accelerometer (the specific force at the IMU's
position predicted from the Kane accelerations, plus bias). Each update is gated by its
Mahalanobis distance against the χ² quantile for its dimension, and counted.

Built on filterpy's ExtendedKalmanFilter: the textbook symbols (x, P, F, Q, K) and shapes
are filterpy's (each sensor's y and S are in its ``UpdateResult``); predict and update are
re-implemented as compiled kernels (``estimator.ekf_kernel``, numba): Cholesky solves
instead of ``inv``, the Joseph form and a symmetrized P, no per-step allocations. This
class keeps time, late samples, counts and health. Deterministic: the same timestamps,
inputs and measurements give bit-identical results (no fast-math, fixed summation order).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter
from numpy.typing import NDArray
from scipy.special import gammaincinv

from estimator import ekf_cycle as cyc
from estimator import ekf_kernel as kern
from estimator.ekf_kernel import N_SENSOR_ROWS, SENSOR_DIMS, SENSOR_OFFSETS, SENSORS
from estimator.imu_kinematics import sensor_matrix
from estimator.model import WipModel
from estimator.params import ImuParams, RobotParams
from estimator.readings import G0

__all__ = [
    "N_STATE",
    "SENSORS",
    "EkfTuning",
    "FlyingInit",
    "KrangEkf",
    "StandingInit",
    "UpdateResult",
    "UpdateResults",
    "chi2_quantile",
    "mean_nis_band",
]

Vec = NDArray[np.float64]
N_STATE = 21
DEG = math.pi / 180.0
MAD_TO_SIGMA = 1.4826  # a normal sample's σ per median absolute deviation


@dataclass(frozen=True)
class EkfTuning:
    """Noise model and filter behaviour. Defaults fit the reference robot's sensors."""

    # torque disturbance states d_L, d_R (Gauss-Markov): spread and correlation time.
    # Identified on krang-drive-1 (the independent simulator's 40 s, the closest thing to a
    # robot log) by the likelihood of its innovations with every sensor's mean NIS in its
    # 95 % band (docs/results.md, "The process noise from krang-drive-1"): 0.01 N·m + 0.2 %
    # of the torque per wheel, 1.5 % common, 2 ms, 2,200 nats likelier than the 0.05 N·m +
    # 1 % + 2 % at 20 ms assumed before, which left the gyro's NIS at 2.956 (band
    # 2.976-3.024) and the filter following its noise. The short time is what the log says:
    # at 20 ms the gyro wants less noise and the accelerometer more (their NIS 2.98 / 3.03);
    # a fast disturbance feeds the accelerations the accelerometer sees more than the rates
    # the gyro integrates. The simulated plant's own is the same (reference_robot.toml)
    torque_abs_sigma: float = 0.01  # N·m per wheel
    # the drives' own, per wheel (current loop, torque constant)
    torque_rel_sigma: float = 0.002  # of the commanded torque
    # ... and the model's own error, common to both wheels: a heavier robot or a higher
    # centre of mass changes what each wheel's torque does by one factor, so d_L and d_R
    # share it (correlated as τ_L τ_R): it moves the pitch and x, not the yaw (a 6 %
    # heavier plant: φ RMSE at most 0.018°, docs/results.md)
    torque_common_sigma: float = 0.015  # of the commanded torque, both wheels alike
    friction_sigma: float = 0.002  # N·m·s/rad × |wheel rate relative to the body|
    torque_corr_s: float = 0.002  # s
    # no torque command or measured current for this long (the bus or the log silent):
    # the held torque's disturbance spread grows to torque_unknown_sigma. Longer than the
    # drives' current TPDO period (1 ms by default; or the controller's command period when
    # the TPDOs carry no current)
    torque_stale_s: float = 0.005  # s without a torque command or current: torque unknown
    torque_unknown_sigma: float = 2.0  # N·m per wheel, the unknown torque's spread
    efficiency_walk: float = 2e-4  # 1/√s (η, b: nearly constant; temperature, wear)
    friction_walk: float = 2e-3  # N·m·s/rad/√s
    # small: shoves raise it through the push alarm (below), so quiet driving is not
    # estimated with a shove's uncertainty; its average over a few seconds is what φ cannot
    # be told from (2 N at 0.9 m is 0.18° of tilt), so it bounds a flying start's φ: worst
    # of 10 runs at 200 Hz 0.114° at 5 N, 0.085° at 2 N, 0.043° at 1 N (with the alarm's
    # level kept). 0.2 N with the torque noise above (krang-drive-1's likelihood: 0.5 and
    # 1 N are 189 and 451 nats less likely and take the gyro's NIS out of its band). A centre
    # of mass 5 % higher than the model's is not followed at any of them (closed loop φ RMSE
    # up to 0.117°, 0.089° at 1 N; it wants a state of its own: docs/results.md, "The process
    # noise from krang-drive-1")
    push_sigma: float = 0.2  # N, stationary spread of the push force
    push_time_s: float = 0.3  # its correlation time
    push_point: tuple[float, float, float] = (0.0, 0.9, 0.0)  # m, x1y1z1
    # white noise on the accelerations beside the torque disturbances' (a force the model
    # leaves out); none: krang-drive-1's innovations are likelier without it (+125 nats
    # against (2, 2, 3)e-4, the default until 2026-12-25, every NIS in its band), and with
    # it the quiet closed loop was conservative (ANEES 4.5-4.9 below its band [5.08, 7.00]:
    # docs/results.md, "The plant's common torque error"). The model trusted is what makes
    # the accelerometer bias along the pitch observable through the dynamics
    accel_noise_density: tuple[float, float, float] = (0.0, 0.0, 0.0)  # ẍ, ψ̈, φ̈ per √s
    gyro_sigma: float = 0.1 * DEG  # rad/s per sample
    accel_sigma: float = 0.005 * G0  # m/s² per sample
    gyro_bias_walk: float = 0.001 * DEG  # rad/s/√s
    accel_bias_walk: float = 1e-4  # m/s²/√s
    encoder_sigma: float = 3.0e-5  # rad: the quantization, 2π/60000/√12
    encoder_rate_sigma: float = 0.01  # rad/s
    # frame timing on a real bus: a frame trails its sampling instant by a latency (the
    # feed dates each measurement frame time - latency) that varies by this spread from
    # frame to frame (queueing behind other IDs, timestamp jitter); for the encoders that
    # spread times the wheel rate adds to the quantization (σ² = σ_q² + (θ̇ σ_t)²)
    encoder_latency_s: tuple[float, float] = (4e-4, 4e-4)  # s, left and right drive
    imu_latency_s: float = 4e-4  # s
    # ... and how far off that may be: frames trail their sampling instant by 0.2-0.6 ms on
    # Krang's bus (its exact instant is not documented), 0.4 ms ± 0.2 uniform: 0.115 ms. The
    # drives' latencies are estimated against the IMU's (δ), so this error is the whole
    # estimate's time base: it goes into the reported σ (kern.reported_sigma_into), not P
    imu_latency_sigma_s: float = 1.15e-4  # s
    # s, left and right. Frames dated on their drive's fitted schedule (the feed's
    # frame_schedule, the default) are off it by the fit's error alone, about 1-2 µs once it
    # has a few hundred frames (krang-drive-1 learns 1.3 / 2.2 µs); a frame dated by its
    # stamp carries the host's jitter, 20 µs there (KrangConfig then takes 2e-5 with
    # frame_schedule false, unless the key is set: config._BY_DATING)
    encoder_time_sigma_s: tuple[float, float] = (3e-6, 3e-6)  # s, left and right
    # ... learned online from each encoder's innovations while its wheel turns (ekf_cycle.
    # _adapt_timing) over this many seconds, within the range (0: the spread stays as set)
    encoder_time_adapt_s: float = 5.0  # s
    # the floor is near 0: a drive first in the bus's priority order, stamped by its own
    # clock, can be 3 µs (krang-drive-1's left); the cap keeps a lost filter from unlearning
    encoder_time_sigma_range_s: tuple[float, float] = (1e-6, 5e-4)  # s, floor and cap
    # the encoders' times are on their devices' fitted schedules (KrangConfig sets it with
    # frame_schedule): their error is the fit's, which shrinks as it gathers frames, so the
    # learned spread only falls
    encoder_times_on_schedule: bool = False  # times on fitted schedules: the spread only falls
    # ... and the configured latency's own error δ (states 18-19): its prior spread and walk
    latency_sigma_s: float = 2e-4  # s
    # each device times its frames by its own crystal, so which frames a drive's queue
    # behind drifts and its latency with it: 30 µs/√s, 0.1 ms over 10 s. It was 0.1 ms/√s
    # while δ drifted on the noise of a steady wheel (held since: below); at 10 µs/√s
    # turning is over-confident in ψ (docs/estimator.md, "δ holds while the wheel is steady").
    # KrangConfig takes 10 µs/√s for frames on their fitted schedules (krang-drive-1's
    # encoder NIS 0.95 → 0.99; the ψ of bench_real_bus's turns then shows the IMU's own
    # latency error, docs/results.md)
    latency_walk: float = 3e-5  # s/√s: how fast a drive's latency may drift
    # ... and δ holds while its wheel's rate (to the body) is within this of its average over
    # latency_hold_avg_s: x absorbs (ω − ω₀) δ while ω stays, so only a change of ω tells δ,
    # and with none the EKF moves δ by its own noise in ω
    latency_hold_below_rad_s: float = 0.5  # rad/s: δ not learned while |ω − ω̄| < this (0: always)
    latency_hold_avg_s: float = 1.0  # s: the averaging time of that ω̄
    # a sensor gated for this long without a break means the filter is wrong, not the
    # sensor: the covariance of the states it sees is inflated until it is accepted again
    recover_after_s: float = 0.03  # s
    # shoves: while the IMU's NIS (the larger of accelerometer and gyro, smoothed over
    # push_alarm_s) is above the threshold a consistent filter exceeds with
    # push_alarm_probability per IMU sample, the push force's process noise is
    # push_alarm_gain times its own and the torque disturbance's spread push_alarm_torque_gain.
    # The threshold follows the IMU rate (ekf_cycle.push_alarm_threshold): 6.9 at 1 kHz,
    # 12.4 at 200 Hz, where fewer samples in the 10 ms smooth it less
    push_alarm_probability: float = 1e-4
    push_alarm_s: float = 0.01  # s, smoothing
    # 10⁶ × (0.2 N)²: the alarm's level, (200 N)² over the correlation time, as before
    # (0.5 N at 10,000, (50 N)², gated shoves more: worst 0.63 → 0.88 %)
    push_alarm_gain: float = 1.0e6  # × the push force's process noise during the alarm
    # 1,500 × 0.01 N·m = 15 N·m a wheel, a yaw moment of 15 × L / R ≈ 42 N·m between the two:
    # a 100-N side shove at the push point 0.2-0.4 m ahead of or behind the axle (the body
    # leaning). At 1 N·m a side shove locked the gyro out for the 30 ms until its recovery;
    # at 3 N·m the gyro was still gated in 1.13 % of one flying_shove@200 run's updates as
    # the yaw rate left the model (bench_real_bus, 10 runs: worst 1.13 -> 0.75 %; 6 N·m:
    # 1.00 %, 10 N·m: 0.88 %, 25 N·m: 0.63 % with φ and ẋ a little worse; quiet driving
    # unchanged, the alarm being down; at 5 N·m with the 2-ms disturbance 0.80 % against
    # 0.38 % at 15)
    push_alarm_torque_gain: float = 1500.0  # on torque_abs_sigma, during the alarm
    # ... and no update moves the biases, η and b while it is raised (a Schmidt update):
    # 1 s after a flying start, a shove otherwise went into η (0.94 -> 1.71) and φ stayed
    # 0.18-0.27° off for seconds (krang-drive-1 from 23 s, docs/estimator.md "Shoves")
    push_alarm_holds_parameters: bool = True  # biases, η and b not updated during a shove
    # s: ... and that long after it was last raised (it flickers off within a 0.2-s shove
    # once the raised noise lets the push state follow, and the rest of the shove went
    # into η and the biases); the push's noise stays raised through that hold too, at
    # push_hold_gain (below) rather than the alarm's level
    push_alarm_hold_s: float = 0.1  # s, they stay held after the alarm fell
    # when the alarm rises, the shove has already moved the states since the IMU sample
    # before: P gets the covariance of a push of this spread held over that interval
    # (ekf_cycle._push_onset); 0: off
    push_onset_sigma: float = 50.0  # N
    push_onset_torque_sigma: float = 5.0  # N·m per wheel, the same for a side shove's yaw
    push_hold_gain: float = 1.0e4  # × the push's own noise after the alarm fell, while held
    gate_probability: float = 0.99999  # χ² gate: updates with a NIS beyond it are gated
    max_late_s: float = 0.005  # older samples are dropped
    min_predict_s: float = 2e-4  # closer samples are applied without a predict
    max_step_s: float = 2e-3  # longer gaps are integrated in steps of this
    stale_s: float = 0.05  # a sensor silent for longer is reported stale
    # each sensor's running NIS in health (KrangEkf.nis_running): an exponential average of
    # this time constant, about 2 × 10 s of updates, whose 95 % band is a few % wide at 1 kHz
    nis_average_s: float = 10.0  # s, time constant of each sensor's running NIS (health)
    # a drive train noisier than torque_*_sigma say (another robot, worn gears): the
    # gyro's and the encoders' NIS above their dimension raise a factor on the torque
    # disturbances' process noise, log k += (NIS / dof - 1.1) Δt / torque_noise_adapt_s, k in
    # torque_noise_scale_range (ekf_cycle._adapt_torque_noise); 0: off
    torque_noise_adapt_s: float = 0.25  # s
    torque_noise_scale_range: tuple[float, float] = (1.0, 100.0)  # on the variance
    # no measurement at all for longer (bus or log silent, the controller's torques unseen):
    # the feed starts the filter again in flight rather than keep an open-loop prediction
    # of a balancing robot (a 30-ms gap is followed; 0.5 s left φ 6° off, σ 0.04°)
    restart_after_gap_s: float = 0.1  # s without any measurement: restart in flight
    # initial spreads; φ and the biases are replaced by StandingInit.covariance when given
    init_sigma: tuple[float, ...] = (1e-4,  # SI, per state (docs/estimator.md)
                                      1e-4, 3e-3, 0.02, 0.02, 0.02,
                                     0.02 * DEG, 0.02 * DEG, 0.02 * DEG,
                                     0.004 * G0, 0.004 * G0, 0.004 * G0, 0.1, 0.5, 5.0, 0.0,
                                     0.05, 0.05)  # states 0-17; 18-19: latency_sigma_s


@dataclass(frozen=True)
class UpdateResult:
    """One measurement update: innovation y, its covariance S, NIS = yᵀ S⁻¹ y, gated."""

    sensor: str
    t: float
    y: Vec
    S: Vec
    nis: float
    accepted: bool


@dataclass
class StandingInit:
    """Initialization from ≥ ``duration_s`` of standing data: pitch from the mean specific
    force (gravity), gyro bias from the mean rate, and the covariance of both.

    The robot must stand still: the window slides until the spread of every axis is within
    ``still_factor`` times the IMU's specified noise (a robot rocking on its stand, or being
    carried, would bias the pitch and the gyro bias)."""

    imu: ImuParams
    robot: RobotParams
    duration_s: float = 1.0
    still_factor: float = 3.0
    _t: deque[float] = field(default_factory=deque)
    _gyro: deque[tuple[float, float, float]] = field(default_factory=deque)
    _accel: deque[tuple[float, float, float]] = field(default_factory=deque)
    restarts: int = 0  # windows given up because the robot was moving

    def add(self, t: float, gyro: tuple[float, float, float],
            accel: tuple[float, float, float]) -> None:
        """One IMU sample: time s, rate rad/s and specific force m/s² in sensor axes."""
        self._t.append(t)
        self._gyro.append(gyro)
        self._accel.append(accel)
        # drop the oldest while the rest still spans duration_s: the window is the shortest
        # tail at least duration_s long (sample times need not fall on a grid)
        while len(self._t) > 1 and t - self._t[1] >= self.duration_s:
            self._t.popleft()
            self._gyro.popleft()
            self._accel.popleft()

    def span_s(self) -> float:
        """Time covered by the window, s."""
        return self._t[-1] - self._t[0] if self._t else 0.0

    def last_t(self) -> float:
        """Time of the newest sample, s."""
        if not self._t:
            raise ValueError("StandingInit: no samples yet")
        return self._t[-1]

    def _span_ok(self) -> bool:
        return len(self._t) > 1 and self.span_s() >= self.duration_s - 1e-9

    def motion(self) -> tuple[float, float]:
        """The largest per-axis standard deviation of the window, as multiples of the
        specified noise: (gyro, accelerometer)."""
        p = self.imu
        g = float(np.max(np.std(np.array(self._gyro), axis=0))) / (p.gyro_noise_dps * DEG)
        a = float(np.max(np.std(np.array(self._accel), axis=0))) / (p.accel_noise_g * G0)
        return g, a

    @property
    def ready(self) -> bool:
        """A full window, and the robot still during it (else the window starts over)."""
        if not self._span_ok():
            return False
        g, a = self.motion()
        if g <= self.still_factor and a <= self.still_factor:
            return True
        self.restarts += 1
        self._t.clear()
        self._gyro.clear()
        self._accel.clear()
        return False

    def mean_accel(self) -> Vec:
        """Mean specific force of the standing data, sensor axes, m/s²."""
        return np.mean(np.array(self._accel), axis=0)

    def result(self) -> tuple[float, Vec]:
        """(φ rad, gyro bias (3,) rad/s)."""
        if not self._span_ok():
            raise ValueError(f"standing initialization needs {self.duration_s} s of IMU "
                             f"data; have {len(self._gyro)} samples")
        q, _ = self._q_and_gradient()
        return self.robot.phi_from_q_imu(q), np.mean(np.array(self._gyro), axis=0)

    def _q_and_gradient(self) -> tuple[float, Vec]:
        """q_imu from the mean specific force, and ∂q_imu/∂f (3,) in sensor axes."""
        p = self.imu
        S = sensor_matrix(np.array(p.x_axis), np.array(p.y_axis), np.array(p.z_axis))
        f1 = S.T @ self.mean_accel()
        q = math.atan2(f1[2], f1[1])
        n2 = f1[1] ** 2 + f1[2] ** 2
        return q, np.array([0.0, -f1[2] / n2, f1[1] / n2]) @ S.T

    def covariance(self) -> Vec:
        """Covariance (7,7) of the errors of (φ, gyro bias (3), accel bias (3)) after this
        initialization, from the IMU's specifications: the gyro bias is a mean of N noisy
        samples (and drifted over the window); the accelerometer bias is unknown (its turn-on
        spread) and tilts the measured gravity, so φ's error is correlated with it."""
        p, n = self.imu, len(self._gyro)
        T = self.span_s()
        var_g = ((p.gyro_noise_dps * DEG) ** 2 / n
                 + (p.gyro_bias_walk_dps_rt_s * DEG) ** 2 * T / 3.0)
        var_b = (p.accel_bias_g * G0) ** 2
        var_n = (p.accel_noise_g * G0) ** 2 / n
        _, dq = self._q_and_gradient()
        j = -dq  # e_φ = j (b + mean noise), e_b = -b
        C = np.zeros((7, 7))
        C[0, 0] = var_b * float(j @ j) + var_n * float(j @ j)
        C[1:4, 1:4] = np.eye(3) * var_g
        C[4:7, 4:7] = np.eye(3) * var_b
        C[0, 4:7] = C[4:7, 0] = -j * var_b
        return C


@dataclass
class FlyingInit:
    """Initialization in motion (a log or a daemon that starts while the robot balances or
    drives): the newest ``window_s`` of IMU samples and of both wheels' angles relative to
    the body; ``KrangEkf.initialize_flying`` starts the filter from what these sensors say
    now. Times s, rates rad/s, specific force
    m/s² in sensor axes, wheel angles rad."""

    window_s: float = 0.02
    _imu: deque[tuple[float, tuple[float, float, float], tuple[float, float, float]]] = field(
        default_factory=deque)
    _wheels: tuple[deque[tuple[float, float]], deque[tuple[float, float]]] = field(
        default_factory=lambda: (deque(), deque()))

    def add_imu(self, t: float, gyro: tuple[float, float, float],
                accel: tuple[float, float, float]) -> None:
        self._imu.append((t, gyro, accel))
        _trim(self._imu, t, self.window_s)

    def add_wheel(self, side: int, t: float, angle: float) -> None:
        """``side`` 0 left, 1 right."""
        w = self._wheels[side]
        w.append((t, angle))
        _trim(w, t, self.window_s)

    @property
    def ready(self) -> bool:
        """Two IMU samples and two angles of each wheel, each wheel's spanning window_s/2."""
        return (len(self._imu) >= 2
                and all(len(w) >= 2 and w[-1][0] - w[0][0] >= 0.5 * self.window_s
                        for w in self._wheels))

    def last_t(self) -> float:
        return max(self._imu[-1][0], self._wheels[0][-1][0], self._wheels[1][-1][0])

    def imu_mean(self) -> tuple[Vec, Vec]:
        """Mean (gyro, accel) of the window."""
        g = np.mean(np.array([s[1] for s in self._imu]), axis=0)
        a = np.mean(np.array([s[2] for s in self._imu]), axis=0)
        return g, a

    def wheel_rates(self) -> Vec:
        """Least-squares slope of each wheel's angle over the window, rad/s relative to the
        body (the mean of the window: dated at its centre)."""
        out = np.zeros(2)
        for i, w in enumerate(self._wheels):
            t = np.array([p[0] for p in w])
            a = np.array([p[1] for p in w])
            tc = t - t.mean()
            out[i] = float(tc @ (a - a.mean()) / (tc @ tc))
        return out

    def timing_spreads(self, robust: bool = False) -> list[float | None]:
        """s, each wheel's frame-timing spread σ_t from its samples' stamps alone: the
        drives sample on a regular clock, so a stamp's deviation from that grid is the
        timing error the encoder model needs, and an interval between two stamps carries
        two of them (σ_t = the intervals' scale / √2). Intervals over 1.5 times the median
        (a lost frame) are left out. The scale is their std, the one farthest from the mean
        left out: a step of the drive's latency once in the window (the DMU starting to
        stream, whose frames then go first every period: 0.27 ms) is one such interval, a
        change of latency that δ carries, not a spread (it made the prior 45 µs where the
        stamps spread by 12); a frame queued behind the DMU's pair moves two, and on stamps
        it is a spread (every fifth at 200 Hz: about 0.1 ms). ``robust``, for frames dated
        on their schedules, where a queued frame is at its slot: 1.4826 × the intervals'
        median absolute deviation, which a queued frame does not move (at 200 Hz the std
        said 57 µs where the stamps spread by 20), the least of it over intervals of one, two
        and three frames: with the DMU at 500 Hz every other drive frame queues, half the
        one-frame intervals move and the median deviation with them (277 µs where the
        schedules hold within 3, an encoder NIS of 0.12 for the whole run), while the
        two-frame ones do not. None with fewer than 8 intervals."""
        out: list[float | None] = []
        for w in self._wheels:
            t = np.array([p[0] for p in w])
            d = np.diff(t)
            if d.size:
                d = d[d <= 1.5 * float(np.median(d))]
            if d.size < 8:
                out.append(None)
                continue
            if robust:
                out.append(_robust_spread(t, float(np.median(d))))
                continue
            d = np.delete(d, int(np.argmax(np.abs(d - d.mean()))))
            out.append(float(np.std(d) / math.sqrt(2.0)))
        return out

    def angle_variances(self, t: float, sample_var: Vec) -> Vec:
        """Variances (rad²) of ``angles_at(t)``: a newest sample of variance
        ``sample_var`` (2,) plus the window's rate (its least-squares slope) over the
        extrapolation."""
        out = np.zeros(2)
        for i, w in enumerate(self._wheels):
            ts = np.array([p[0] for p in w])
            tc = ts - ts.mean()
            out[i] = sample_var[i] * (1.0 + (t - ts[-1]) ** 2 / float(tc @ tc))
        return out

    def angles_at(self, t: float) -> Vec:
        """Both wheels' angles extrapolated from their newest samples to ``t`` s at the
        window's rates, rad."""
        rates = self.wheel_rates()
        return np.array([w[-1][1] + rates[i] * (t - w[-1][0])
                         for i, w in enumerate(self._wheels)])


def _robust_spread(t: Vec, period: float) -> float:
    """s, the timing spread of stamps ``t`` on a regular clock of ``period`` s: the least
    over k = 1, 2, 3 of 1.4826 × the median absolute deviation of the k-frame intervals
    (those spanning a lost frame left out) / √2 (an interval carries two stamps' errors).
    Queueing that moves every k-th frame moves no k-frame interval."""
    best = math.inf
    for k in (1, 2, 3):
        d = t[k:] - t[:-k]
        d = d[d <= (k + 0.5) * period]
        if d.size >= 8:
            mad = float(np.median(np.abs(d - np.median(d))))
            best = min(best, MAD_TO_SIGMA * mad / math.sqrt(2.0))
    return best


def chi2_quantile(q: float, dof: float) -> float:
    """The ``q`` quantile of χ² with ``dof`` degrees of freedom: scipy.stats.chi2.ppf's own
    formula (the same bits), without importing scipy.stats (0.5 s at every start)."""
    return float(2.0 * gammaincinv(0.5 * dof, q))


def mean_nis_band(n: float, dof: int, level: float = 0.95) -> tuple[float, float]:
    """The band the mean NIS of ``n`` independent updates of a ``dof``-row sensor falls in
    with probability ``level`` when the filter is consistent (χ²(n·dof)/n)."""
    lo = chi2_quantile((1 - level) / 2, n * dof)
    hi = chi2_quantile((1 + level) / 2, n * dof)
    return lo / n, hi / n


def _initial_P(tn: EkfTuning) -> Vec:
    """The initial covariance: init_sigma² on the diagonal, latency_sigma_s² for δ_L, δ_R,
    0 for ζ (a standing start's zero is exact)."""
    if len(tn.init_sigma) != N_STATE - 3:
        raise ValueError(f"init_sigma needs {N_STATE - 3} values (states 0-17), "
                         f"got {len(tn.init_sigma)}")
    return np.diag(np.square([*tn.init_sigma, tn.latency_sigma_s, tn.latency_sigma_s, 0.0]))


def _tie_encoder_zero(P: Vec) -> Vec:
    """c = -φ at the start: the encoders' zero's row and column are φ's, negated."""
    P[15, :] = -P[2, :]
    P[:, 15] = -P[:, 2]
    P[15, 15] = P[2, 2]
    return P


def _trim(q: deque[Any], t: float, span: float) -> None:
    while len(q) > 2 and t - q[1][0] >= span:
        q.popleft()


class UpdateResults(Mapping[str, UpdateResult]):
    """The per-sensor results of one update, name → UpdateResult, built when looked at
    (most callers never do, and the 1 kHz cycle should not pay for them)."""

    __slots__ = ("_out", "_t")

    def __init__(self, t: float, out: Vec) -> None:
        self._t, self._out = t, out

    def __getitem__(self, name: str) -> UpdateResult:
        slot = SENSORS.index(name) if name in SENSORS else -1
        out = self._out
        if slot < 0 or not out[kern.OUT_PRESENT + slot]:
            raise KeyError(name)
        off, m = SENSOR_OFFSETS[slot], SENSOR_DIMS[slot]
        S = out[kern.OUT_S:kern.OUT_NIS].reshape(N_SENSOR_ROWS, N_SENSOR_ROWS)
        return UpdateResult(name, self._t, out[off:off + m].copy(),
                            S[off:off + m, off:off + m].copy(),
                            float(out[kern.OUT_NIS + slot]),
                            bool(out[kern.OUT_ACCEPTED + slot]))

    def outcomes(self) -> list[tuple[int, float, bool]]:
        """(sensor slot, NIS, accepted) of each sensor in this update, without building the
        per-sensor results (what a replay's statistics need at 1 kHz)."""
        out = self._out
        return [(i, float(out[kern.OUT_NIS + i]), bool(out[kern.OUT_ACCEPTED + i]))
                for i in range(kern.N_SLOTS) if out[kern.OUT_PRESENT + i]]

    def log_likelihood(self, slot: int) -> float:
        """Sensor ``slot``'s innovation's Gaussian log-likelihood in this update, nats:
        -(NIS + log det 2πS) / 2 with S its block of the innovation covariance (the
        sensors' cross terms left out, so summed over sensors it is a composite
        likelihood)."""
        out = self._out
        off, m = SENSOR_OFFSETS[slot], SENSOR_DIMS[slot]
        S = out[kern.OUT_S:kern.OUT_NIS].reshape(N_SENSOR_ROWS, N_SENSOR_ROWS)
        _sign, logdet = np.linalg.slogdet(2.0 * math.pi * S[off:off + m, off:off + m])
        return -0.5 * (float(out[kern.OUT_NIS + slot]) + float(logdet))

    def innovation(self, slot: int) -> tuple[Vec, Vec]:
        """(y, diagonal of S) of sensor ``slot`` in this update."""
        out = self._out
        off, m = SENSOR_OFFSETS[slot], SENSOR_DIMS[slot]
        S = out[kern.OUT_S:kern.OUT_NIS].reshape(N_SENSOR_ROWS, N_SENSOR_ROWS)
        return out[off:off + m].copy(), np.diag(S)[off:off + m].copy()

    def __iter__(self) -> Iterator[str]:
        out = self._out
        return (n for i, n in enumerate(SENSORS) if out[kern.OUT_PRESENT + i])

    def __len__(self) -> int:
        return int(self._out[kern.OUT_PRESENT:kern.OUT_PRESENT + kern.N_SLOTS].sum())


_EMPTY = np.empty(0)
_INIT_IX = [2, 6, 7, 8, 9, 10, 11]  # φ, gyro bias, accel bias: StandingInit.covariance
# the states whose covariance a lockout recovery inflates, per sensor slot: what the sensor
# sees, except the pitch for the encoders (the IMU holds φ; a slipping wheel must not move it)
_ENC_STATES = np.array([0, 1, 3, 4, 15, 16, 17])
# what no update moves while the push alarm is raised (push_alarm_holds_parameters): the
# gyro and accelerometer biases, η and b
_HELD_IN_SHOVE = (6, 7, 8, 9, 10, 11, 12, 13)
_RECOVER_STATES = (_ENC_STATES, _ENC_STATES, np.array([4, 5, 6, 7, 8]),
                   np.array([2, 5, 9, 10, 11, 14]), _ENC_STATES, _ENC_STATES)
# the largest spread a recovery may inflate each state to (SI units, the state order
# above): repeated recoveries must not grow P without bound (a sensor that disagrees for
# seconds would otherwise overflow it to inf and NaN)
_RECOVER_MAX_SIGMA = np.array([100.0, 2 * math.pi, 0.5, 5.0, 5.0, 5.0, 0.2, 0.2, 0.2,
                               2.0, 2.0, 2.0, 1.0, 2.0, 1000.0, 1.0, 50.0, 50.0, 1e-3, 1e-3,
                               0.1])
_SINGLE_ENC = (SENSORS.index("encoder_left"), SENSORS.index("encoder_right"))
_SLOT = {n: i for i, n in enumerate(SENSORS)}
_BIT = {n: 1 << i for i, n in enumerate(SENSORS)}


class KrangEkf(ExtendedKalmanFilter):  # type: ignore[misc]
    """The estimator. Typical use::

        ekf = KrangEkf(robot, imu_params)
        ekf.initialize(t0, phi0, gyro_bias)            # from StandingInit
        ekf.set_torque(t, (tau_l, tau_r))              # whenever a command is sent, N·m
        ekf.update(t, encoders=(angle_l, angle_r),     # rad, relative to the body
                   gyro=gyro, accel=accel)             # rad/s, m/s², sensor axes
        ekf.state, ekf.covariance
    """

    def __init__(self, robot: RobotParams, imu: ImuParams,
                 tuning: EkfTuning | None = None) -> None:
        super().__init__(dim_x=N_STATE, dim_z=3, dim_u=2)
        self.robot = robot
        self.model = WipModel(robot)
        self.tuning = tn = tuning or EkfTuning()
        self.S_imu = sensor_matrix(np.array(imu.x_axis), np.array(imu.y_axis),
                                   np.array(imu.z_axis))
        self.r_imu = np.array(imu.position, dtype=float)
        self.x = np.zeros(N_STATE)
        self.x[12] = 1.0
        self.P = _initial_P(tn)
        self.tau = np.zeros(2)
        # constants and work buffers of the compiled kernels (estimator.ekf_kernel), and the
        # bookkeeping's state (estimator.ekf_cycle: time, held torques, recovery, push alarm,
        # slips), all in arrays the compiled update works on
        self._mc = self.model.consts
        self._tc = self._kernel_constants(tn)
        self._cc = cyc.constants(tn, _RECOVER_STATES, _RECOVER_MAX_SIGMA)
        self._lin = np.zeros(kern.LIN_SIZE)
        self.F = self._F = np.eye(N_STATE)
        self.Q = self._Q = np.zeros((N_STATE, N_STATE))
        self._K = np.zeros((N_STATE, N_SENSOR_ROWS))
        self._stats = np.zeros(kern.STATS_SIZE, dtype=np.int64)
        self._last_t = np.full(kern.N_SLOTS, np.nan)
        self._fs, self._is, self._pend, self._seen, self._outs = cyc.new_state()
        self._fs[cyc.FS_PUSH_Q] = self._tc[kern.Q_RATE + cyc.PUSH]
        self._z = np.zeros(N_SENSOR_ROWS)
        self._kernel_arrays: tuple[Any, ...] | None = None
        self._warm_up()

    def _warm_up(self) -> None:
        """Run every kernel once on scratch copies: numba loads (or, the first time on a
        machine, compiles) them here rather than in the first 1 kHz cycle."""
        x, P, tau = self.x.copy(), self.P.copy(), np.zeros(2)
        lin, F, Q = np.zeros(kern.LIN_SIZE), np.eye(N_STATE), np.zeros((N_STATE, N_STATE))
        kern.linearize(self._mc, self._tc, x, tau, lin)
        kern.predict(self._mc, self._tc, x, P, tau, 1e-3, 1, F, Q, lin)
        h, H, R = np.zeros(3), np.zeros((3, N_STATE)), np.zeros((3, 3))
        kern.sensor_model(self._mc, self._tc, 0, x, tau, lin, h, H, R)
        z2, z3 = np.zeros(2), np.zeros(3)
        z1 = np.zeros(1)
        kern.measure(self._mc, self._tc, x, P, tau, lin, z2, z2, z3, z3, z1, z1, 0.0,
                     np.empty(kern.OUT_SIZE), np.zeros_like(self._K),
                     np.zeros_like(self._stats), np.full(kern.N_SLOTS, np.nan))
        kern.measure(self._mc, self._tc, x, P, tau, lin, _EMPTY, _EMPTY, _EMPTY, _EMPTY,
                     _EMPTY, _EMPTY, 0.0,
                     np.empty(kern.OUT_SIZE), np.zeros_like(self._K),
                     np.zeros_like(self._stats), np.full(kern.N_SLOTS, np.nan))
        fs, ist, pend, seen, outs = cyc.new_state()
        cyc.reset(fs, ist, 0.0)
        fs[cyc.FS_PUSH_Q] = self._tc[kern.Q_RATE + cyc.PUSH]
        tc = self._tc.copy()
        cyc.set_torque(self._mc, tc, self._cc, x, P, tau, lin, F, Q, fs, ist, pend, 1e-3,
                       0.0, 0.0)
        cyc.update(self._mc, tc, self._cc, x, P, tau, lin, F, Q, np.zeros_like(self._K),
                   np.zeros_like(self._stats), np.full(kern.N_SLOTS, np.nan), fs, ist, pend,
                   seen, outs, np.zeros(N_SENSOR_ROWS), 0, 2e-3, np.empty(kern.OUT_SIZE))

    def _kernel_constants(self, tn: EkfTuning) -> Vec:
        tc = np.zeros(kern.TC_SIZE)
        tc[kern.TORQUE_ABS] = tn.torque_abs_sigma
        tc[kern.TORQUE_REL] = tn.torque_rel_sigma
        tc[kern.TORQUE_COMMON] = tn.torque_common_sigma
        tc[kern.FRICTION] = tn.friction_sigma
        tc[kern.TORQUE_CORR] = tn.torque_corr_s
        tc[kern.TORQUE_SCALE] = 1.0
        tc[kern.TORQUE_DECAY] = tn.torque_corr_s
        tc[kern.PUSH_TIME] = tn.push_time_s
        tc[kern.PUSH_POINT:kern.PUSH_POINT + 3] = tn.push_point
        tc[kern.R_IMU:kern.R_IMU + 3] = self.r_imu
        tc[kern.S_IMU:kern.S_IMU + 9] = self.S_imu.ravel()
        tc[kern.VAR_ENC] = tn.encoder_sigma**2
        tc[kern.VAR_RATE] = tn.encoder_rate_sigma**2
        tc[kern.VAR_GYRO] = tn.gyro_sigma**2
        tc[kern.VAR_ACC] = tn.accel_sigma**2
        tc[kern.VAR_ENC_TIME:kern.VAR_ENC_TIME + 2] = np.square(tn.encoder_time_sigma_s)
        tc[kern.VAR_TIME_BASE] = tn.imu_latency_sigma_s**2
        q = tc[kern.Q_RATE:kern.Q_RATE + N_STATE]  # process noise per second, slow states
        q[3:6] = np.square(tn.accel_noise_density)
        q[6:9] = tn.gyro_bias_walk**2
        q[9:12] = tn.accel_bias_walk**2
        q[12] = tn.efficiency_walk**2
        q[13] = tn.friction_walk**2
        q[14] = 2.0 * tn.push_sigma**2 / tn.push_time_s
        q[18:20] = tn.latency_walk**2
        tc[kern.HOLD + np.array(_HELD_IN_SHOVE, dtype=np.int64)] = (
            float(kern.HOLD_SHOVE) if tn.push_alarm_holds_parameters else 0.0)
        tc[kern.HOLD + 18] = float(kern.HOLD_SLOW_L)
        tc[kern.HOLD + 19] = float(kern.HOLD_SLOW_R)
        tc[kern.GATES] = math.inf
        for k in range(1, N_SENSOR_ROWS + 1):
            tc[kern.GATES + k] = chi2_quantile(tn.gate_probability, k)
        return tc

    # --- set-up ---
    def initialize(self, t: float, phi: float, gyro_bias: Vec,
                   accel_bias: Vec | None = None, cov: Vec | None = None) -> None:
        """Start at rest at time ``t`` (s) with pitch ``phi`` (rad) and biases; the encoders'
        zero is taken to be this pose. ``cov`` (7,7) is the covariance of (φ, gyro bias,
        accel bias), as ``StandingInit.covariance`` gives it; without it the tuning's
        ``init_sigma`` is used."""
        cyc.reset(self._fs, self._is, t)
        self.x = np.zeros(N_STATE)
        self.x[2] = phi
        self.x[12] = 1.0  # efficiency: the model's
        self.x[6:9] = gyro_bias
        if accel_bias is not None:
            self.x[9:12] = accel_bias
        self.x[15] = -phi  # the encoders' zero is this pose
        P = _initial_P(self.tuning)
        if cov is not None:
            P[np.ix_(_INIT_IX, _INIT_IX)] = cov
        self.P = _tie_encoder_zero(P)
        self._tc[kern.ZERO_RATE:kern.ZERO_RATE + 2] = 0.0  # the zero taken at rest
        self._tc[kern.TIME_BASE_RATE0:kern.TIME_BASE_RATE0 + 2] = 0.0  # the pose's, too
        self.F = self._F = np.eye(N_STATE)
        self._linearize()

    def forget(self) -> None:
        """Not initialized again (``t`` None), for a new start after divergence: the state
        of this start (detectors, torques held ahead, gating ring, the adapted encoder
        timing) is dropped, the run's counters are kept."""
        cyc.forget(self._fs, self._is, self._stats, self._last_t)
        self._tc[:] = self._kernel_constants(self.tuning)
        self._fs[cyc.FS_PUSH_Q] = self._tc[kern.Q_RATE + cyc.PUSH]

    def initialize_standing(self, t: float, init: StandingInit) -> None:
        """``initialize`` at ``t`` s from complete standing data: their pitch, gyro bias and
        covariance."""
        phi, bias = init.result()
        self.initialize(t, phi, bias, cov=init.covariance())

    def initialize_flying(self, t: float, init: FlyingInit, imu: ImuParams,
                          phi_sigma: float = 1.0 * DEG) -> None:
        """Start in motion at ``t`` s from what the sensors say now (``init``): ẋ and ψ̇
        from the wheels' rates, φ̇ from the gyro, φ by Gauss-Newton on the accelerometer's
        own model (the specific force predicted from the Kane accelerations at the current
        torque ``self.tau``, so a robot accelerating or turning is not read as tilted),
        biases unknown (their turn-on spread). The covariance says how little that is:
        φ ± ``phi_sigma`` rad, the rates from the gyro's turn-on bias and the wheels' rate
        spread. x and ψ start at 0 and the encoders' zero is this pose, as in ``initialize``.
        """
        gyro, accel = init.imu_mean()
        rl, rr = init.wheel_rates()
        mc = self._mc
        tn = self.tuning
        # body rates from the gyro, bias 0: S ω_B with ω_B = (φ̇, ψ̇ cos q, ψ̇ sin q)
        w_b = self.S_imu.T @ gyro
        phid = float(w_b[0])
        xd = (0.5 * (rl + rr) - phid) / mc[kern.BR]
        psid = (rr - rl) / (2.0 * mc[kern.BL])
        f1 = self.S_imu.T @ accel  # first guess: gravity alone
        phi = self.robot.phi_from_q_imu(math.atan2(f1[2], f1[1]))
        self.initialize(t, phi, np.zeros(3))
        self.x[3], self.x[4], self.x[5] = xd, psid, phid
        self.pose_zero_rates = (xd, psid)
        if tn.encoder_time_adapt_s > 0.0:
            # the timing spread's prior from the window's times rather than the configured
            # one: they spread as the frames do, by about 110 µs on stamps queued behind the
            # DMU at 200 Hz, by the stamps' jitter while the feed's schedules gather their
            # first frames (a replay from a log's first frame; on schedules the queued ones
            # left out: they go to their slots), by the fits' few µs once they hold;
            # learning it from the innovations takes seconds (and a wheel that turns)
            lo, hi = tn.encoder_time_sigma_range_s
            spreads = init.timing_spreads(tn.encoder_times_on_schedule)
            for i, s in enumerate(spreads):
                if s is not None:
                    self._tc[kern.VAR_ENC_TIME + i] = min(hi, max(lo, s)) ** 2
        # the encoders' zero (below) is read at the window stamps' own spread: its frames
        # are dated before the feed's schedules hold, so one queued behind the DMU is off by
        # its queueing (every other one at 500 Hz: ψ's e²/σ² 2.5 in flying_shove@500 with
        # the schedules' spread)
        zero_var_t = self._tc[kern.VAR_ENC_TIME:kern.VAR_ENC_TIME + 2].copy()
        if tn.encoder_time_adapt_s > 0.0:
            stamps = init.timing_spreads() if tn.encoder_times_on_schedule else spreads
            for i, s in enumerate(stamps):
                if s is not None:
                    zero_var_t[i] = max(zero_var_t[i], min(hi, max(lo, s)) ** 2)
        # the feed extrapolates the encoders' zero to t at these rates, with the configured
        # latency: a drive's latency error δ leaves the zero off by -ω₀ δ (the model's term)
        self._tc[kern.ZERO_RATE], self._tc[kern.ZERO_RATE + 1] = rl, rr
        for _ in range(4):  # Gauss-Newton on φ, the other states held
            self.x[15] = -self.x[2]
            self._linearize()
            h, H, _ = self.measurement_model("accel")
            g = H[:, 2]
            step = float(g @ (accel - h) / (g @ g))
            self.x[2] += step
            if abs(step) < 1e-7:
                break
        self.x[15] = -self.x[2]
        gb = math.radians(imu.gyro_bias_dps)
        sig = np.sqrt(np.diag(_initial_P(self.tuning)))
        sig[2] = phi_sigma
        sig[3] = math.hypot(0.02, gb / mc[kern.BR])  # ẋ: wheels' rate window and φ̇'s bias
        sig[4] = 0.02
        sig[5] = 1.5 * gb + math.radians(imu.gyro_noise_dps)  # the gyro's unknown bias
        sig[6:9] = gb
        sig[9:12] = imu.accel_bias_g * G0
        P = np.diag(np.square(sig))
        # x and ψ: 0 by definition, but the encoders' zero (their angles extrapolated to t)
        # is off by each newest angle's noise and timing spread (σ_t at the wheel's rate):
        # an offset of both readings from now on (unobservable)
        var_z = init.angle_variances(t, self._tc[kern.VAR_ENC] + np.array(
            (rl * rl * zero_var_t[0], rr * rr * zero_var_t[1])))
        # the common part is x's; the difference ζ's (ψ's own prior stays: ψ is 0 here)
        P[0, 0] += 0.25 * (var_z[0] + var_z[1]) / mc[kern.BR] ** 2
        P[20, 20] = 0.25 * (var_z[0] + var_z[1]) / mc[kern.BL] ** 2
        P[0, 20] = P[20, 0] = 0.25 * (var_z[1] - var_z[0]) / (mc[kern.BR] * mc[kern.BL])
        self.P = _tie_encoder_zero(P)
        self._linearize()

    def wheel_geometry(self) -> tuple[float, float]:
        """(1/R, L/(2R)): a wheel's angle relative to the body per metre of x (rad/m) and
        per radian of ψ (rad/rad, + right wheel, - left), as the encoder model uses them."""
        return float(self._mc[kern.BR]), float(self._mc[kern.BL])

    @property
    def state(self) -> Vec:
        """(x, ψ, φ, ẋ, ψ̇, φ̇) m, rad, rad, m/s, rad/s, rad/s."""
        return self.x[:6].copy()

    @property
    def covariance(self) -> Vec:
        return self.P.copy()

    def reported_sigma(self) -> Vec:
        """σ of (x, ψ, φ, ẋ, ψ̇, φ̇) in m, rad, rad, m/s, rad/s, rad/s as published: P's,
        with the time base's error (``imu_latency_sigma_s``) times each one's rate."""
        x, P, _ = self._arrays()
        out = np.empty(6)
        kern.reported_sigma_into(self._tc, x, P, self._lin, out)
        return out

    def reported_covariance(self) -> Vec:
        """The (6, 6) covariance of (x, ψ, φ, ẋ, ψ̇, φ̇) whose diagonal ``reported_sigma``
        squares: P's, plus σ_t² r rᵀ with r the six states' rates (m/s, rad/s, rad/s, m/s²,
        rad/s², rad/s²; x's and ψ's less their rates at the pose's zero)."""
        x, P, _ = self._arrays()
        r = np.empty(6)
        kern.time_base_rates(self._tc, x, self._lin, r)
        return P[:6, :6] + self._tc[kern.VAR_TIME_BASE] * np.outer(r, r)

    @property
    def pose_zero_rates(self) -> tuple[float, float]:
        """(ẋ m/s, ψ̇ rad/s) when the pose's zero was taken: the published σ of x and ψ
        grows with the rates' change since (``reported_sigma``). A restart that goes on in
        the first start's frame sets them back."""
        tc = self._tc
        return float(tc[kern.TIME_BASE_RATE0]), float(tc[kern.TIME_BASE_RATE0 + 1])

    @pose_zero_rates.setter
    def pose_zero_rates(self, rates: tuple[float, float]) -> None:
        self._tc[kern.TIME_BASE_RATE0], self._tc[kern.TIME_BASE_RATE0 + 1] = rates

    def _arrays(self) -> tuple[Vec, Vec, Vec]:
        """x, P and tau as the kernels take them (float64, C order), mending assignments
        of other shapes or types made from outside."""
        x, P, tau = self.x, self.P, self.tau
        if x.dtype != np.float64 or x.shape != (N_STATE,) or not x.flags.c_contiguous:
            self.x = x = np.ascontiguousarray(x, dtype=np.float64).reshape(N_STATE)
        if P.dtype != np.float64 or not P.flags.c_contiguous:
            self.P = P = np.ascontiguousarray(P, dtype=np.float64)
        if tau.dtype != np.float64 or tau.shape != (2,):
            self.tau = tau = np.ascontiguousarray(tau, dtype=np.float64).reshape(2)
        return x, P, tau

    def kernel_arrays(self) -> tuple[Any, ...]:
        """Every array the compiled cycle works on, in ``ekf_cycle``'s argument order
        (mc, tc, cc, x, P, tau, lin, F, Q, K, stats, last_t, fs, ist, pend, seen, outs):
        what a compiled caller (replay's batched loop) passes on."""
        e = self._kernel_arrays
        if e is not None and e[3] is self.x and e[4] is self.P and e[5] is self.tau:
            return e  # the same arrays as last time (they are mended when replaced)
        x, P, tau = self._arrays()
        self._kernel_arrays = e = (
            self._mc, self._tc, self._cc, x, P, tau, self._lin, self._F, self._Q, self._K,
            self._stats, self._last_t, self._fs, self._is, self._pend, self._seen, self._outs)
        return e

    # --- process model ---
    def _linearize(self) -> None:
        """Accelerations and their Jacobians at the current state (the one model evaluation
        of a step): used by the next predict and by the accelerometer's model."""
        x, _, tau = self._arrays()
        kern.linearize(self._mc, self._tc, x, tau, self._lin)

    def _predict_step(self, dt: float, n: int = 1) -> None:
        """``n`` steps of ``dt`` s (the kernel's ``predict``); the filter's time stays."""
        x, P, tau = self._arrays()
        kern.predict(self._mc, self._tc, x, P, tau, dt, n, self._F, self._Q, self._lin)
        self.F, self.Q = self._F, self._Q
        self._is[cyc.IS_PREDICTS] += n

    def predict_to(self, t: float) -> bool:
        """Propagate to time ``t`` (s), applying the torques held ahead whose time has come
        on the way. Returns False for a sample too old to use (older than max_late_s)."""
        if self.t is None:
            raise RuntimeError("KrangEkf.initialize must come first")
        x, P, tau = self._arrays()
        return bool(cyc.predict_to(self._mc, self._tc, self._cc, x, P, tau, self._lin,
                                   self._F, self._Q, self._fs, self._is, self._pend, t))

    @property
    def t(self) -> float | None:
        """The filter's time, s; None before initialization."""
        t = float(self._fs[cyc.FS_T])
        return None if math.isnan(t) else t

    @t.setter
    def t(self, t: float | None) -> None:
        self._fs[cyc.FS_T] = math.nan if t is None else t

    @property
    def tau_latest(self) -> Vec:
        """The newest torque given (N·m per wheel), whether acting or still held ahead."""
        n = int(self._is[cyc.IS_PEND_LEN])
        if not n:
            return self.tau
        k = (int(self._is[cyc.IS_PEND_HEAD]) + n - 1) % cyc.PEND_CAP
        return self._pend[k, 1:3].copy()

    def set_torque(self, t: float, tau: tuple[float, float] | Vec) -> None:
        """Wheel torques (N·m) applied from time ``t`` on (zero-order hold). A command
        newer than the filter is held until the filter's time reaches it: measurements
        taken before it (still on their way, as on a bus where the host's own command is
        stamped when sent and the drives' older feedback is read after it) are then
        predicted with the torque that was acting when they were taken. At most
        ``ekf_cycle.MAX_PENDING_TORQUES`` are held: beyond, the oldest is applied."""
        x, P, tau_a = self._arrays()
        cyc.set_torque(self._mc, self._tc, self._cc, x, P, tau_a, self._lin, self._F,
                       self._Q, self._fs, self._is, self._pend, float(t), float(tau[0]),
                       float(tau[1]))

    # --- measurement models ---
    def measurement_model(self, sensor: str) -> tuple[Vec, Vec, Vec]:
        """(h, H, R) of ``sensor`` at the current state: prediction (m,), Jacobian (m, 21)
        and noise covariance (m, m); ``sensor`` is one of SENSORS."""
        if sensor not in SENSORS:
            raise ValueError(f"unknown measurement '{sensor}'; known: {list(SENSORS)}")
        h, H, R = np.zeros(3), np.zeros((3, N_STATE)), np.zeros((3, 3))
        x, _, tau = self._arrays()
        m = kern.sensor_model(self._mc, self._tc, SENSORS.index(sensor), x, tau, self._lin,
                              h, H, R)
        return h[:m].copy(), H[:m].copy(), R[:m, :m].copy()

    # --- measurement updates ---
    def update(self, t: float, encoders: Sequence[float] | Vec | None = None,
               encoder_rates: Sequence[float] | Vec | None = None,
               gyro: Sequence[float] | Vec | None = None,
               accel: Sequence[float] | Vec | None = None,
               encoder_left: float | None = None,
               encoder_right: float | None = None) -> UpdateResults | None:
        """Apply the measurements given, all taken at time ``t`` (s), in one update:
        ``encoders`` (2,) rad and ``encoder_rates`` (2,) rad/s of the wheels relative to the
        body, ``gyro`` (3,) rad/s and ``accel`` (3,) m/s² in sensor axes, or one wheel's
        angle alone, ``encoder_left`` / ``encoder_right`` rad (each drive's position comes
        in its own frame). Each sensor is gated on its own NIS (its block of S); the
        accepted ones update together (Joseph form). Returns the per-sensor results, or None
        when ``t`` is older than ``max_late_s``."""
        z, present = self._z, 0
        for name, value, m in (("encoders", encoders, 2), ("encoder_rates", encoder_rates, 2),
                               ("gyro", gyro, 3), ("accel", accel, 3),
                               ("encoder_left", encoder_left, 1),
                               ("encoder_right", encoder_right, 1)):
            if value is not None:
                off = SENSOR_OFFSETS[_SLOT[name]]
                z[off:off + m] = _as_measurement(name, value, m)
                present |= _BIT[name]
        if self.t is None:
            raise RuntimeError("KrangEkf.initialize must come first")
        x, P, tau = self._arrays()
        out = np.empty(kern.OUT_SIZE)
        m = cyc.update(self._mc, self._tc, self._cc, x, P, tau, self._lin, self._F, self._Q,
                       self._K, self._stats, self._last_t, self._fs, self._is, self._pend,
                       self._seen, self._outs, z, present, float(t), out)
        if m == cyc.LATE:
            return None
        if m:
            self.K = self._K[:, :m]
        return UpdateResults(t, out)

    # --- the bookkeeping's state (estimator.ekf_cycle), as Python values ---
    @property
    def counts(self) -> dict[str, int]:
        """predicts (steps), late_dropped, late_applied samples, push_alarms raised."""
        st = self._is
        return {"predicts": int(st[cyc.IS_PREDICTS]),
                "late_dropped": int(st[cyc.IS_LATE_DROPPED]),
                "late_applied": int(st[cyc.IS_LATE_APPLIED]),
                "push_alarms": int(st[cyc.IS_PUSH_ALARMS])}

    @property
    def recoveries(self) -> dict[str, int]:
        """Lockout recoveries per sensor (``ekf_cycle._recover``)."""
        return {n: int(self._is[cyc.IS_RECOVERIES + i]) for i, n in enumerate(SENSORS)}

    @property
    def slips(self) -> dict[str, int]:
        """Wheel slips detected per single encoder (``ekf_cycle._slip_detector``)."""
        return {SENSORS[s]: int(self._is[cyc.IS_SLIPS + i]) for i, s in enumerate(_SINGLE_ENC)}

    @property
    def push_alarm(self) -> bool:
        """The push alarm is raised (``ekf_cycle._push_detector``)."""
        return bool(self._is[cyc.IS_PUSH_ALARM])

    @property
    def zero_rates(self) -> tuple[float, float]:
        """rad/s, each wheel's rate to the body where the encoders' zero was taken (0 after
        a standing start)."""
        return float(self._tc[kern.ZERO_RATE]), float(self._tc[kern.ZERO_RATE + 1])

    @property
    def encoder_offset(self) -> list[float]:
        """rad, each encoder's offset gained in slips (left, right)."""
        return [float(v) for v in self._fs[cyc.FS_ENC_OFFSET:cyc.FS_ENC_OFFSET + 2]]

    @property
    def slipping(self) -> list[str]:
        """The encoders left out now because their wheel slips."""
        since = self._fs[cyc.FS_SLIP_SINCE:cyc.FS_SLIP_SINCE + 2]
        return [SENSORS[_SINGLE_ENC[i]] for i in range(2) if not math.isnan(since[i])]

    def update_encoders(self, t: float, angles: Sequence[float] | Vec) -> UpdateResult | None:
        """Wheel angles relative to the body (θ + φ, from the start-up zero), rad."""
        r = self.update(t, encoders=angles)
        return None if r is None else r["encoders"]

    def update_encoder_rates(self, t: float, rates: Sequence[float] | Vec
                             ) -> UpdateResult | None:
        """Wheel rates relative to the body (θ̇ + φ̇), rad/s."""
        r = self.update(t, encoder_rates=rates)
        return None if r is None else r["encoder_rates"]

    def update_gyro(self, t: float, gyro: Sequence[float] | Vec) -> UpdateResult | None:
        """Angular rate in sensor axes, rad/s."""
        r = self.update(t, gyro=gyro)
        return None if r is None else r["gyro"]

    def update_accel(self, t: float, accel: Sequence[float] | Vec) -> UpdateResult | None:
        """Specific force in sensor axes, m/s², predicted from the Kane accelerations."""
        r = self.update(t, accel=accel)
        return None if r is None else r["accel"]

    def update_imu(self, t: float, gyro: Sequence[float] | Vec,
                   accel: Sequence[float] | Vec) -> UpdateResults | None:
        """One DMU sample: gyro and accelerometer, each gated on its own."""
        return self.update(t, gyro=gyro, accel=accel)

    # --- statistics and health ---
    @property
    def sensor_counts(self) -> dict[str, dict[str, int]]:
        """Per sensor seen so far: accepted ``updates`` and ``gated`` ones."""
        st = self._stats
        return {n: {"updates": int(st[kern.ST_COUNTS + 2 * i]),
                    "gated": int(st[kern.ST_COUNTS + 2 * i + 1])}
                for i, n in enumerate(SENSORS) if not math.isnan(self._last_t[i])}

    @property
    def last_update(self) -> dict[str, float]:
        """Per sensor seen so far: the time (s) of its last measurement."""
        return {n: float(self._last_t[i]) for i, n in enumerate(SENSORS)
                if not math.isnan(self._last_t[i])}

    @property
    def last_results(self) -> dict[str, UpdateResult]:
        """Per sensor seen so far: the result of its last update."""
        t_out = self._fs[cyc.FS_LAST_OUT_T:cyc.FS_LAST_OUT_T + kern.N_SLOTS]
        return {n: UpdateResults(float(t_out[i]), self._outs[i].copy())[n]
                for i, n in enumerate(SENSORS) if not math.isnan(t_out[i])}

    def encoder_time_sigma(self) -> tuple[float | None, float | None]:
        """Each drive's frame-timing spread σ_t (s, left and right) as learned so far from
        its innovations (``EkfTuning.encoder_time_adapt_s``), or from the other drive's
        while its own wheel has turned too slowly to learn from (``ekf_cycle._adapt_timing``);
        None while neither has, or when learning is off."""
        fs, v = self._fs, self._tc[kern.VAR_ENC_TIME:kern.VAR_ENC_TIME + 2]
        if (self.tuning.encoder_time_adapt_s <= 0.0
                or np.all(np.isnan(fs[cyc.FS_ADAPT_T:cyc.FS_ADAPT_T + 2]))):
            return None, None
        return math.sqrt(v[0]), math.sqrt(v[1])

    def nis_running(self) -> dict[str, dict[str, float]]:
        """Per sensor updated so far: its NIS averaged over about the last
        ``nis_average_s`` (``mean``, each update counting at most ekf_cycle.NIS_CAP), the
        independent updates that average is worth (``updates``), and the 95 % band a
        consistent filter's average falls in (``band_low``, ``band_high``): the online
        counterpart of a replay's mean NIS per sensor."""
        fs = self._fs
        out: dict[str, dict[str, float]] = {}
        for i, n in enumerate(SENSORS):
            m = float(fs[cyc.FS_NIS_MEAN + i])
            if math.isnan(m):
                continue
            neff = float(fs[cyc.FS_NIS_NEFF + i])
            lo, hi = mean_nis_band(neff, SENSOR_DIMS[i])
            out[n] = {"mean": m, "updates": neff, "band_low": lo, "band_high": hi}
        return out

    def health_bits(self, now: float) -> int:
        """The health flags at ``now`` s as ``ekf_cycle.health_bits`` packs them (0: ok)."""
        x, P, _ = self._arrays()
        return int(cyc.health_bits(x, P, self._stats, self._last_t, float(now),
                                   self.tuning.stale_s))

    @property
    def torque_noise_scale(self) -> float:
        """The factor on the torque disturbances' process noise (variance) the innovations
        asked for so far (1: the tuning's; ``ekf_cycle._adapt_torque_noise``)."""
        return float(self._tc[kern.TORQUE_SCALE])

    def health(self, now: float) -> dict[str, object]:
        """Flags: ``stale`` sensors (silent for stale_s), sensors ``gated_often`` (> 20% of
        the last 200 updates), ``diverging`` (covariance of φ above (2°)², a negative
        variance, or anything not finite)."""
        bits = self.health_bits(now)
        stale = sorted(n for i, n in enumerate(SENSORS) if bits >> (cyc.HEALTH_STALE + i) & 1)
        often = sorted(n for i, n in enumerate(SENSORS) if bits >> (cyc.HEALTH_OFTEN + i) & 1)
        diverging = bool(bits >> cyc.HEALTH_DIVERGING & 1)
        return {"stale": stale, "gated_often": often, "diverging": bool(diverging),
                "recovering": bool(now - self._fs[cyc.FS_LAST_RECOVERY_T] < 1.0),
                "push_alarm": self.push_alarm, "slipping": self.slipping,
                "torque_noise_scale": self.torque_noise_scale,
                "ok": not (stale or often or diverging)}


def _as_measurement(name: str, value: float | Sequence[float] | Vec | None, m: int) -> Vec:
    """A measurement as the kernel takes it: (m,) float64, or empty when absent."""
    if value is None:
        return _EMPTY
    v = np.asarray(value, dtype=np.float64)
    if m == 1 and v.ndim == 0:
        v = v.reshape(1)
    if v.shape != (m,):
        raise ValueError(f"measurement '{name}' needs {m} values, got shape {v.shape}")
    if not v.flags.c_contiguous:
        v = np.ascontiguousarray(v)
    return v
