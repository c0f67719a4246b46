"""Extended Kalman filter on the Kane model: fuses wheel encoders, gyro and accelerometer
into x, ψ, φ and their rates, with gyro and accelerometer biases.

State (14,), SI units::

    0 x     forward distance, m        3 ẋ   m/s      6-8   gyro bias, rad/s (sensor axes)
    1 ψ     heading, rad               4 ψ̇   rad/s    9-11  accel bias, m/s² (sensor axes)
    2 φ     pitch of the COM, rad      5 φ̇   rad/s    12 η drive-train efficiency (-)
                                                       13 b viscous friction, N·m·s/rad
                                                       14 F push force on the body, N
                                                       15 c encoders' zero, rad

Process model: the Kane dynamics (``WipModel``) driven by the wheel torques
τ_i = η τ_cmd,i - b (θ̇_i + φ̇), with the efficiency η (torque constant × gearbox) and the
wheel-to-body friction b estimated as nearly constant parameters (the model itself has
η = 1 and no friction), discretized per step (semi-implicit Euler mean, F_d = I + F dt with
the analytic Jacobian). What remains of the torque error is white noise that enters the
process noise and, through the accelerations, the accelerometer's measurement noise.
Pushes are a state too: a horizontal force F along x0 at a nominal point of the body
(``push_point``), a first-order Gauss-Markov process; without it the small model noise that
makes the accelerometer bias observable through the dynamics could not follow a push.

The encoders measure θ + φ + c, with c = -φ at their start-up zero. c is a state because
that φ is itself only estimated: c starts perfectly anti-correlated with the initial pitch
error, so what the dynamics later learn about φ corrects x too.

Measurements, each usable alone and applied when its frame arrives (its own timestamp):
encoder angles (θ + φ relative to the start-up zero, both wheels), encoder rates, gyro
(3 axes through the mounting, plus bias) and accelerometer (the specific force at the IMU's
position predicted from the Kane accelerations, plus bias). Each update is gated by its
Mahalanobis distance against the χ² quantile for its dimension, and counted.

Built on filterpy's ExtendedKalmanFilter: the textbook symbols (x, P, F, Q, R, H, K, y, S)
and shapes are filterpy's; predict and update are re-implemented with ``solve`` instead of
``inv``, the Joseph form and a symmetrized P, without per-step copies of filterpy's.
Deterministic: the same timestamps, inputs and measurements give bit-identical results.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter
from numpy.typing import NDArray
from scipy.stats import chi2

from estimator.imu_kinematics import body_rate, sensor_matrix, specific_force_and_partials
from estimator.model import WipModel
from estimator.params import ImuParams, RobotParams
from estimator.plant import wheel_rates_rel_body
from estimator.sensors import G0

__all__ = ["N_STATE", "EkfTuning", "KrangEkf", "StandingInit", "UpdateResult"]

Vec = NDArray[np.float64]
N_STATE = 16
DEG = math.pi / 180.0


@dataclass(frozen=True)
class EkfTuning:
    """Noise model and filter behaviour. Defaults fit the reference robot's sensors."""

    torque_rel_sigma: float = 0.01  # relative torque error left after η and b
    torque_abs_sigma: float = 0.05  # N·m per wheel
    friction_sigma: float = 0.02  # N·m·s/rad × |wheel rate relative to the body|
    torque_corr_s: float = 0.02  # correlation time of the torque error, s
    efficiency_walk: float = 1e-3  # 1/√s
    friction_walk: float = 1e-2  # N·m·s/rad/√s
    push_sigma: float = 12.0  # N, stationary spread of the push force
    push_time_s: float = 0.3  # its correlation time
    push_point: tuple[float, float, float] = (0.0, 0.9, 0.0)  # m, x1y1z1
    # small: the model is trusted, which is what makes the accelerometer bias along the
    # pitch observable through the dynamics (a wrong φ would make the model fall over)
    accel_noise_density: tuple[float, float, float] = (0.002, 0.002, 0.003)  # ẍ, ψ̈, φ̈ per √s
    gyro_sigma: float = 0.1 * DEG  # rad/s per sample
    accel_sigma: float = 0.005 * G0  # m/s² per sample
    gyro_bias_walk: float = 0.0015 * DEG  # rad/s/√s
    accel_bias_walk: float = 1e-4  # m/s²/√s
    encoder_sigma: float = 3.5e-5  # rad (quantization 2π/60000/√12 = 3.0e-5)
    encoder_rate_sigma: float = 0.01  # rad/s
    gate_probability: float = 0.99999
    max_late_s: float = 0.005  # older samples are dropped
    min_predict_s: float = 2e-4  # closer samples are applied without a predict
    max_step_s: float = 2e-3  # longer gaps are integrated in steps of this
    stale_s: float = 0.05  # a sensor silent for longer is reported stale
    init_sigma: tuple[float, ...] = (1e-4, 1e-4, 3e-3, 0.02, 0.02, 0.02,
                                     0.02 * DEG, 0.02 * DEG, 0.02 * DEG,
                                     0.004 * G0, 0.004 * G0, 0.004 * G0, 0.1, 0.5, 5.0, 0.0)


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
    force (gravity), gyro bias from the mean rate."""

    imu: ImuParams
    robot: RobotParams
    duration_s: float = 1.0
    _gyro: list[tuple[float, float, float]] = field(default_factory=list)
    _accel: list[tuple[float, float, float]] = field(default_factory=list)
    _t0: float | None = None
    _t1: float | None = None

    def add(self, t: float, gyro: tuple[float, float, float],
            accel: tuple[float, float, float]) -> None:
        self._t0 = t if self._t0 is None else self._t0
        self._t1 = t
        self._gyro.append(gyro)
        self._accel.append(accel)

    @property
    def ready(self) -> bool:
        return (self._t0 is not None and self._t1 is not None
                and self._t1 - self._t0 >= self.duration_s)

    def mean_accel(self) -> Vec:
        """Mean specific force of the standing data, sensor axes, m/s²."""
        return np.mean(np.array(self._accel), axis=0)

    def result(self) -> tuple[float, Vec]:
        """(φ rad, gyro bias (3,) rad/s)."""
        if not self.ready:
            raise ValueError(f"standing initialization needs {self.duration_s} s of IMU "
                             f"data; have {len(self._gyro)} samples")
        p = self.imu
        S = sensor_matrix(np.array(p.x_axis), np.array(p.y_axis), np.array(p.z_axis))
        f1 = S.T @ self.mean_accel()
        q = math.atan2(f1[2], f1[1])
        return self.robot.phi_from_q_imu(q), np.mean(np.array(self._gyro), axis=0)


def _solve_small(S: Vec, y: Vec) -> Vec:
    """S⁻¹ y for a small symmetric positive definite S (1-3: closed form; else LAPACK)."""
    n = len(y)
    if n == 2:
        a, b, d = S[0, 0], S[0, 1], S[1, 1]
        det = a * d - b * b
        return np.array([d * y[0] - b * y[1], a * y[1] - b * y[0]]) / det
    if n == 3:
        (a, b, c), (_, d, e), (_, _, f) = S
        c11, c12, c13 = d * f - e * e, c * e - b * f, b * e - c * d
        c22, c23, c33 = a * f - c * c, b * c - a * e, a * d - b * b
        det = a * c11 + b * c12 + c * c13
        y0, y1, y2 = y
        return np.array([c11 * y0 + c12 * y1 + c13 * y2, c12 * y0 + c22 * y1 + c23 * y2,
                         c13 * y0 + c23 * y1 + c33 * y2]) / det
    if n == 1:
        return y / S[0, 0]
    return np.linalg.solve(S, y)


def _block_diag(blocks: list[Vec]) -> Vec:
    n = sum(len(b) for b in blocks)
    out = np.zeros((n, n))
    i = 0
    for b in blocks:
        k = len(b)
        out[i:i + k, i:i + k] = b
        i += k
    return out


class KrangEkf(ExtendedKalmanFilter):  # type: ignore[misc]
    """The estimator. Typical use::

        ekf = KrangEkf(robot, imu_params, torque_per_amp)
        ekf.initialize(t0, phi0, gyro_bias)            # from StandingInit
        ekf.set_torque(t, (tau_l, tau_r))              # whenever a command is sent
        ekf.update_encoders(t, (angle_l, angle_r))     # rad, relative to the body
        ekf.update_imu(t, gyro, accel)                 # rad/s, m/s², sensor axes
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
        self.P = np.diag(np.square(tn.init_sigma))
        self.t: float | None = None
        self.tau = np.zeros(2)
        self._I = np.eye(N_STATE)
        self._F = np.eye(N_STATE)
        self._Q = np.zeros((N_STATE, N_STATE))
        self._qdd = np.zeros(3)
        self._dqdd_dtau = np.zeros((3, 2))
        self._J = np.zeros((3, N_STATE))  # ∂qdd/∂state
        self._lin_x = np.zeros(N_STATE)
        self._lin_tau = np.zeros(2)
        q_rate = np.zeros(N_STATE)  # process noise per second of the slow states
        q_rate[3:6] = np.square(tn.accel_noise_density)
        q_rate[6:9] = tn.gyro_bias_walk**2
        q_rate[9:12] = tn.accel_bias_walk**2
        q_rate[12] = tn.efficiency_walk**2
        q_rate[13] = tn.friction_walk**2
        q_rate[14] = 2.0 * tn.push_sigma**2 / tn.push_time_s
        self._Q_rate = np.diag(q_rate)
        self._tcov = np.zeros((2, 2))
        self._push_point = np.array(tn.push_point, dtype=float)
        self._unit_x = np.array([1.0, 0.0, 0.0])
        self._gates = {k: float(chi2.ppf(tn.gate_probability, k)) for k in range(1, 9)}
        self.counts = {"predicts": 0, "late_dropped": 0, "late_applied": 0}
        self.sensor_counts: dict[str, dict[str, int]] = {}
        self.last_update: dict[str, float] = {}
        self.last_results: dict[str, UpdateResult] = {}
        self._recent_gated: dict[str, list[bool]] = {}
        enc = np.zeros((2, N_STATE))
        R, Lw = robot.R, robot.L
        enc[0, 0], enc[0, 1], enc[0, 2] = 1 / R, -Lw / (2 * R), 1.0
        enc[1, 0], enc[1, 1], enc[1, 2] = 1 / R, Lw / (2 * R), 1.0
        enc[:, 15] = 1.0
        self._H_enc = enc
        rate = np.zeros((2, N_STATE))
        rate[:, 3:6] = enc[:, 0:3]
        self._H_rate = rate
        tn = self.tuning
        self._H_gyro = np.zeros((3, N_STATE))
        self._H_gyro[:, 5] = self.S_imu[:, 0]
        self._H_gyro[:, 6:9] = np.eye(3)
        self._H_acc = np.zeros((3, N_STATE))
        self._H_acc[:, 9:12] = np.eye(3)
        self._R_enc = np.eye(2) * tn.encoder_sigma**2
        self._R_rate = np.eye(2) * tn.encoder_rate_sigma**2
        self._R_gyro = np.eye(3) * tn.gyro_sigma**2
        self._R_acc0 = np.eye(3) * tn.accel_sigma**2
        self._models = {"encoders": self._model_encoders,
                        "encoder_rates": self._model_encoder_rates,
                        "gyro": self._model_gyro, "accel": self._model_accel}

    # --- set-up ---
    def initialize(self, t: float, phi: float, gyro_bias: Vec,
                   accel_bias: Vec | None = None) -> None:
        """Start at rest at time ``t`` (s) with pitch ``phi`` (rad) and biases; the encoders'
        zero is taken to be this pose."""
        self.t = t
        self.x = np.zeros(N_STATE)
        self.x[2] = phi
        self.x[12] = 1.0  # efficiency: the model's
        self.x[6:9] = gyro_bias
        if accel_bias is not None:
            self.x[9:12] = accel_bias
        self.x[15] = -phi  # the encoders' zero is this pose
        self.P = np.diag(np.square(self.tuning.init_sigma))
        self.P[15, 15] = self.P[2, 2]
        self.P[2, 15] = self.P[15, 2] = -self.P[2, 2]
        self._F = np.eye(N_STATE)
        self._linearize()

    @property
    def state(self) -> Vec:
        """(x, ψ, φ, ẋ, ψ̇, φ̇) m, rad, rad, m/s, rad/s, rad/s."""
        return self.x[:6].copy()

    @property
    def covariance(self) -> Vec:
        return self.P.copy()

    # --- process model ---
    def _linearize(self) -> None:
        """Accelerations and their Jacobians at the current state (the one model evaluation
        of a step): used by the next predict and by the accelerometer's model."""
        s = self.x
        q = self.robot.kappa - s[2]
        rel = self._H_rate[:, 3:6] @ s[3:6]  # wheel rates relative to the body
        tau_eff = s[12] * self.tau - s[13] * rel
        e_push = self.model.external_force(q, self._push_point, self._unit_x)
        qdd, dq, dqd, dtau = self.model.qdd_jacobians(q, s[3:6], tau_eff, e_push * s[14])
        J = self._J
        J[:, 2] = -dq
        # friction makes the torque depend on the speeds too
        J[:, 3:6] = dqd - s[13] * (dtau @ self._H_rate[:, 3:6])
        J[:, 12] = dtau @ self.tau
        J[:, 13] = -(dtau @ rel)
        J[:, 14] = self.model.solve_mass(q, e_push)
        # the push's generalized force turns with the body: ∂e/∂q = (0, 0, s r_y - c r_z)
        if s[14] != 0.0:
            r = self._push_point
            de = np.array([0.0, 0.0, math.sin(q) * r[1] - math.cos(q) * r[2]])
            J[:, 2] -= s[14] * self.model.solve_mass(q, de)
        self._dqdd_dtau = dtau
        self._qdd = qdd
        self._lin_x[:] = s
        self._lin_tau[:] = self.tau

    def _qdd_now(self) -> Vec:
        """qdd at the current state, from the last linearization (first order)."""
        if not np.array_equal(self._lin_tau, self.tau):
            self._linearize()
            return self._qdd
        return self._qdd + self._J @ (self.x - self._lin_x)

    def _torque_cov(self) -> Vec:
        """Covariance (2,2) of the white wheel-torque error, N·m²."""
        tn, s = self.tuning, self.x
        rel_l, rel_r = wheel_rates_rel_body(self.robot, s[3], s[4], s[5])
        sl = tn.torque_abs_sigma + tn.torque_rel_sigma * abs(self.tau[0]) \
            + tn.friction_sigma * abs(rel_l)
        sr = tn.torque_abs_sigma + tn.torque_rel_sigma * abs(self.tau[1]) \
            + tn.friction_sigma * abs(rel_r)
        c = self._tcov
        c[0, 0], c[1, 1] = sl * sl, sr * sr
        return c

    def _predict_step(self, dt: float) -> None:
        tn = self.tuning
        s = self.x
        qdd = self._qdd_now()
        J = self._J
        F = self._F
        F[0, 3] = F[1, 4] = F[2, 5] = dt
        F[3:6, 2:6] = J[:, 2:6] * dt
        F[3, 3] += 1.0
        F[4, 4] += 1.0
        F[5, 5] += 1.0
        F[3:6, 12:15] = J[:, 12:15] * dt
        decay = 1.0 - dt / tn.push_time_s
        F[14, 14] = decay
        # mean: semi-implicit Euler (rates first, then angles), consistent with F to O(dt²)
        s[3:6] += qdd * dt
        s[14] *= decay
        s[0:3] += s[3:6] * dt
        Q = self._Q
        Q[:] = self._Q_rate * dt
        Gt = self._dqdd_dtau
        Q[3:6, 3:6] += Gt @ self._torque_cov() @ Gt.T * (dt * tn.torque_corr_s)
        self.P = F @ self.P @ F.T + Q
        self.F, self.Q = F, Q
        self.counts["predicts"] += 1
        self._linearize()  # at the predicted state: for the updates and the next step

    def predict_to(self, t: float) -> bool:
        """Propagate to time ``t`` (s). Returns False for a sample too old to use."""
        if self.t is None:
            raise RuntimeError("KrangEkf.initialize must come first")
        dt = t - self.t
        tn = self.tuning
        if dt < -tn.max_late_s:
            self.counts["late_dropped"] += 1
            return False
        if dt < 0:
            self.counts["late_applied"] += 1
            return True
        if dt < tn.min_predict_s:
            return True
        n = max(1, math.ceil(dt / tn.max_step_s - 1e-9))
        for _ in range(n):
            self._predict_step(dt / n)
        self.t = t
        return True

    def set_torque(self, t: float, tau: tuple[float, float] | Vec) -> None:
        """Wheel torques (N·m) applied from time ``t`` on (zero-order hold)."""
        if self.t is not None and t > self.t:
            self.predict_to(t)
        self.tau = np.asarray(tau, dtype=float).copy()

    # --- measurement models: (h, H, R) at the current state ---
    def _model_encoders(self) -> tuple[Vec, Vec, Vec]:
        H = self._H_enc
        return H @ self.x, H, self._R_enc

    def _model_encoder_rates(self) -> tuple[Vec, Vec, Vec]:
        H = self._H_rate
        return H @ self.x, H, self._R_rate

    def _model_gyro(self) -> tuple[Vec, Vec, Vec]:
        s = self.x
        q = self.robot.kappa - s[2]
        sq, cq = math.sin(q), math.cos(q)
        S = self.S_imu
        h = S @ body_rate(q, s[3:6]) + s[6:9]
        H = self._H_gyro
        H[:, 2] = S[:, 1] * (s[4] * sq) - S[:, 2] * (s[4] * cq)
        H[:, 4] = S[:, 1] * cq + S[:, 2] * sq
        return h, H, self._R_gyro

    def _model_accel(self) -> tuple[Vec, Vec, Vec]:
        s = self.x
        q = self.robot.kappa - s[2]
        qd = s[3:6]
        qdd = self._qdd_now()
        S = self.S_imu
        f, d_q, d_qd, d_qdd = specific_force_and_partials(q, qd, qdd, self.r_imu,
                                                          self.robot.g)
        h = S @ f + s[9:12]
        SD = S @ d_qdd
        H = self._H_acc
        H[:, 0:6] = SD @ self._J[:, 0:6]  # through the dynamics
        H[:, 2] -= S @ d_q
        H[:, 3:6] += S @ d_qd
        H[:, 12:15] = SD @ self._J[:, 12:15]
        Jt = SD @ self._dqdd_dtau  # the white torque error, seen by the accelerometer
        R = self._R_acc0 + Jt @ self._torque_cov() @ Jt.T
        return h, H, R

    # --- measurement updates ---
    def update(self, t: float, **z: tuple[float, ...] | Vec) -> dict[str, UpdateResult] | None:
        """Apply the measurements given, all taken at time ``t`` (s), in one update:
        ``encoders`` (rad), ``encoder_rates`` (rad/s), ``gyro`` (rad/s), ``accel`` (m/s²).
        Each sensor is gated on its own NIS (its block of S); the accepted ones update
        together (Joseph form). Returns the per-sensor results, or None when ``t`` is
        older than ``max_late_s``."""
        if not self.predict_to(t):
            return None
        blocks = []
        for name, value in z.items():
            model = self._models.get(name)
            if model is None:
                raise ValueError(f"unknown measurement '{name}'; known: {sorted(self._models)}")
            h, H, R = model()
            blocks.append((name, np.asarray(value, dtype=float) - h, H, R))
        results: dict[str, UpdateResult] = {}
        P = self.P
        keep = []
        for name, y, H, R in blocks:
            PHt = P @ H.T
            Sb = H @ PHt + R
            nis = float(y @ _solve_small(Sb, y))
            m = len(y)
            accepted = nis <= self._gates[m]
            c = self.sensor_counts.setdefault(name, {"updates": 0, "gated": 0})
            c["updates" if accepted else "gated"] += 1
            recent = self._recent_gated.setdefault(name, [])
            recent.append(not accepted)
            if len(recent) > 200:
                del recent[0]
            self.last_update[name] = t
            res = UpdateResult(name, t, y, Sb, nis, accepted)
            results[name] = self.last_results[name] = res
            if accepted:
                keep.append((y, H, R, PHt))
        if keep:
            self._joseph(keep)
        return results

    def _joseph(self, keep: list[tuple[Vec, Vec, Vec, Vec]]) -> None:
        if len(keep) == 1:
            y, H, R, PHt = keep[0]
        else:
            y = np.concatenate([k[0] for k in keep])
            H = np.vstack([k[1] for k in keep])
            R = _block_diag([k[2] for k in keep])
            PHt = np.hstack([k[3] for k in keep])
        HPHt = H @ PHt
        S = HPHt + R
        K = np.linalg.solve(S, PHt.T).T  # P Hᵀ S⁻¹ without an inverse
        self.x = self.x + K @ y
        # Joseph form (I - KH) P (I - KH)ᵀ + K R Kᵀ, expanded so that every product has
        # the measurement dimension inside: P - K PHtᵀ - (PHt - K HPHt) Kᵀ + K R Kᵀ
        X = PHt - K @ HPHt
        P = self.P - K @ PHt.T - X @ K.T + K @ R @ K.T
        self.P = 0.5 * (P + P.T)
        self.K, self.y, self.S = K, y, S

    def update_encoders(self, t: float, angles: tuple[float, float] | Vec
                        ) -> UpdateResult | None:
        """Wheel angles relative to the body (θ + φ, from the start-up zero), rad."""
        r = self.update(t, encoders=angles)
        return None if r is None else r["encoders"]

    def update_encoder_rates(self, t: float,
                             rates: tuple[float, float] | Vec) -> UpdateResult | None:
        """Wheel rates relative to the body (θ̇ + φ̇), rad/s."""
        r = self.update(t, encoder_rates=rates)
        return None if r is None else r["encoder_rates"]

    def update_gyro(self, t: float, gyro: tuple[float, float, float] | Vec
                    ) -> UpdateResult | None:
        """Angular rate in sensor axes, rad/s."""
        r = self.update(t, gyro=gyro)
        return None if r is None else r["gyro"]

    def update_accel(self, t: float, accel: tuple[float, float, float] | Vec
                     ) -> UpdateResult | None:
        """Specific force in sensor axes, m/s², predicted from the Kane accelerations."""
        r = self.update(t, accel=accel)
        return None if r is None else r["accel"]

    def update_imu(self, t: float, gyro: tuple[float, float, float] | Vec,
                   accel: tuple[float, float, float] | Vec) -> dict[str, UpdateResult] | None:
        """One DMU sample: gyro and accelerometer, each gated on its own."""
        return self.update(t, gyro=gyro, accel=accel)

    # --- health ---
    def health(self, now: float) -> dict[str, object]:
        """Flags: ``stale`` sensors (silent for stale_s), sensors ``gated_often`` (> 20% of
        the last 200 updates), ``diverging`` (covariance of φ above (2°)² or not finite)."""
        stale = sorted(k for k, t in self.last_update.items()
                       if now - t > self.tuning.stale_s)
        often = sorted(k for k, r in self._recent_gated.items()
                       if len(r) >= 50 and sum(r) > 0.2 * len(r))
        diverging = (not np.all(np.isfinite(self.x)) or not np.all(np.isfinite(self.P))
                     or self.P[2, 2] > (2 * DEG) ** 2)
        return {"stale": stale, "gated_often": often, "diverging": bool(diverging),
                "ok": not (stale or often or diverging)}
