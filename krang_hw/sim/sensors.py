"""Sensor models of the reference robot: wheel encoders and the DMU's gyro and accelerometer.

Each model reads the plant's truth and returns what the device would report, in SI units and
the device's own frame and signs before the bus codec (the right drive's mirror sign is the
codec's business, docs/conventions.md). Randomness comes only from the ``numpy`` Generator
given, so a seed reproduces a run exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from estimator.ekf import EkfTuning
from estimator.imu_kinematics import body_rate, sensor_matrix, specific_force
from estimator.params import DriveTrain, ImuParams, RobotParams
from estimator.readings import G0, EncoderReading, ImuReading
from krang_hw.sim.plant import IX, Plant

__all__ = ["G0", "SIM_JITTER_S", "EncoderModel", "EncoderReading", "FrameTiming", "ImuModel",
           "ImuReading"]

Vec = NDArray[np.float64]
DEG = math.pi / 180.0


# s: the simulated frames' timestamp jitter: the host's, as docs/krang-hardware.md gives it
# ("tens of µs") and krang-drive-1 shows it (its 1 kHz IDs' intervals spread by 28 µs,
# √2 × 20 µs, and its drives' angles fit a regular sampling grid within 1 µs). Until
# 2026-12-18 it was 120 µs, the 0.2-0.6 ms of frame latency taken as spread from frame to
# frame; that latency is constant per drive (FrameTiming.latency_error_s)
SIM_JITTER_S = 2.0e-5


@dataclass(frozen=True)
class FrameTiming:
    """When a drive's position frame says its angle was sampled, against when it was: the
    host dates each frame its configured latency before its timestamp, so what is left is
    each drive's error of that latency (s: drawn once, then drifting as a random walk of
    ``latency_walk_s`` s/√s) and the frame's timestamp jitter (white, σ s). A reading dated
    t is the wheel's angle at t - error - jitter.

    The drift is what a real bus does: each device times its frames by its own crystal, so
    which frames a drive's queue behind, and its latency with it, drifts (the bus model of
    ``krang_hw.bus_timing``; ``EkfTuning.latency_walk``). Held constant, the closed-loop
    runs told the filter's heading from a latency it assumes walking: circle's ψ e²/σ² 0.45
    (docs/results.md, "The closed loop's latency drifts")."""

    latency_error_s: tuple[float, float] = (0.0, 0.0)  # left, right
    jitter_s: float = 0.0
    latency_walk_s: float = 0.0  # s/√s, each drive's error alike

    @classmethod
    def drawn(cls, rng: np.random.Generator, latency_sigma_s: float | None = None,
              jitter_s: float | None = None,
              latency_walk_s: float | None = None) -> FrameTiming:
        """Each drive's latency error drawn N(0, latency_sigma_s²), drifting by
        latency_walk_s s/√s; by default the spread and the walk the estimator's tuning
        assumes (``EkfTuning.latency_sigma_s``, ``latency_walk``) and a timestamp jitter of
        SIM_JITTER_S."""
        tn = EkfTuning()
        sigma = tn.latency_sigma_s if latency_sigma_s is None else latency_sigma_s
        jit = SIM_JITTER_S if jitter_s is None else jitter_s
        walk = tn.latency_walk if latency_walk_s is None else latency_walk_s
        e = rng.normal(0.0, sigma, 2)
        return cls((float(e[0]), float(e[1])), jit, walk)


@dataclass
class EncoderModel:
    """Body-mounted incremental encoders: quantized to counts, zero at start-up; with a
    ``timing`` (and the ``rng`` its jitter draws from), each angle is the one of its frame's
    true sampling instant (to first order in the timing error: θ - ω e)."""

    drivetrain: DriveTrain
    zero: tuple[float, float] | None = None
    timing: FrameTiming | None = None
    rng: np.random.Generator | None = None

    def __post_init__(self) -> None:
        tm = self.timing
        if tm is not None and (tm.jitter_s > 0.0 or tm.latency_walk_s > 0.0) \
                and self.rng is None:
            raise ValueError("EncoderModel: a timing with jitter or a latency walk needs an "
                             "rng to draw it from")
        self._drift = np.zeros(2)  # s: each drive's latency error's walk so far
        self._t_drift: float | None = None

    @property
    def rad_per_count(self) -> float:
        d = self.drivetrain
        return 2.0 * math.pi / (d.encoder_counts_per_rev * d.gear_ratio)

    def read(self, plant: Plant) -> EncoderReading:
        rel = plant.wheel_angles_rel_body()
        xd, psid, phid = (float(v) for v in plant.state[IX.XD:])
        rate = plant.model.wheel_rates(xd, psid, phid)
        tm = self.timing
        if tm is not None:
            jit = (self.rng.normal(0.0, tm.jitter_s, 2) if self.rng is not None
                   else np.zeros(2))
            if tm.latency_walk_s > 0.0:
                assert self.rng is not None
                if self._t_drift is not None and plant.t > self._t_drift:
                    self._drift += self.rng.normal(
                        0.0, tm.latency_walk_s * math.sqrt(plant.t - self._t_drift), 2)
                self._t_drift = plant.t
            err = np.add(tm.latency_error_s, self._drift) + jit
            rel = tuple(a - w * e for a, w, e in zip(rel, rate, err, strict=True))
        if self.zero is None:
            self.zero = (rel[0], rel[1])
        k = self.rad_per_count
        ang = tuple(round((a - z) / k) * k for a, z in zip(rel, self.zero, strict=True))
        return EncoderReading(plant.t, (ang[0], ang[1]), rate)


@dataclass
class ImuModel:
    """Gyro and accelerometer at the IMU's point and mounting, with white noise, turn-on
    bias, gyro bias random walk and the protocol's quantization (reference-robot.md)."""

    params: ImuParams
    robot: RobotParams
    rng: np.random.Generator
    noise: bool = True
    gyro_bias: Vec = field(init=False)
    accel_bias: Vec = field(init=False)

    def __post_init__(self) -> None:
        p = self.params
        self.S = sensor_matrix(np.array(p.x_axis), np.array(p.y_axis), np.array(p.z_axis))
        self.r = np.array(p.position)
        if self.noise:
            self.gyro_bias = self.rng.normal(0.0, p.gyro_bias_dps * DEG, 3)
            self.accel_bias = self.rng.normal(0.0, p.accel_bias_g * G0, 3)
        else:
            self.gyro_bias = np.zeros(3)
            self.accel_bias = np.zeros(3)
        self._dt = 1.0 / p.rate_hz
        self.ideal(0.0, np.zeros(3), np.zeros(3))  # load the compiled kinematics now

    def ideal(self, q_imu: float, qd: Vec, qdd: Vec) -> tuple[Vec, Vec]:
        """Noise-free (gyro rad/s, accel m/s²) in sensor axes."""
        w = self.S @ body_rate(q_imu, qd)
        f = self.S @ specific_force(q_imu, qd, qdd, self.r, self.robot.g)
        return w, f

    def read(self, plant: Plant) -> ImuReading:
        s = plant.state
        w, f = self.ideal(float(s[IX.Q_IMU]), s[IX.XD:], plant.last_qdd)
        p = self.params
        if self.noise:
            self.gyro_bias = self.gyro_bias + self.rng.normal(
                0.0, p.gyro_bias_walk_dps_rt_s * DEG * math.sqrt(self._dt), 3)
            w = w + self.gyro_bias + self.rng.normal(0.0, p.gyro_noise_dps * DEG, 3)
            f = f + self.accel_bias + self.rng.normal(0.0, p.accel_noise_g * G0, 3)
        gl, al = p.gyro_lsb_dps * DEG, p.accel_lsb_g * G0
        wq = np.round(w / gl) * gl
        fq = np.round(f / al) * al
        return ImuReading(plant.t, (float(wq[0]), float(wq[1]), float(wq[2])),
                          (float(fq[0]), float(fq[1]), float(fq[2])))
