"""Robot parameters in the seed's general parameterization (SI units).

``RobotParams.reference()`` is the reference robot of ../shared/docs/reference-robot.md,
loaded from ``reference_robot.toml`` beside this module, the one copy of those numbers.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import asdict, dataclass, fields, replace
from importlib import resources
from typing import Any

__all__ = ["DriveTrain", "ImuParams", "RobotParams", "TorqueDisturbance",
           "load_reference_toml"]


def load_reference_toml() -> dict[str, Any]:
    """The reference robot's TOML tables: ``mechanics``, ``drivetrain``, ``imu``."""
    text = resources.files("estimator").joinpath("reference_robot.toml").read_text()
    return tomllib.loads(text)


@dataclass(frozen=True)
class RobotParams:
    """Mechanical parameters of the wheeled inverted pendulum (seed §1, eq. 27).

    Masses in kg, lengths in m, first moments ``M*_B`` (mass × centre of mass, in x1y1z1)
    in kg·m, inertias in kg·m². Body inertia is about the body's centre of mass in x1y1z1;
    the wheel is axisymmetric (XX_w = ZZ_w about a diameter, YY_w about the axle).
    """

    m_B: float
    m_w: float
    L: float
    R: float
    g: float
    YY_w: float
    ZZ_w: float
    MX_B: float
    MY_B: float
    MZ_B: float
    XX_B: float
    YY_B: float
    ZZ_B: float
    XY_B: float
    XZ_B: float
    YZ_B: float
    XX_w: float | None = None  # equal to ZZ_w by symmetry; given only to be checked

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if v is not None and not math.isfinite(v):
                raise ValueError(f"RobotParams.{f.name} = {v!r} is not a finite number")
        for name in ("m_B", "m_w", "L", "R", "g", "YY_w", "ZZ_w", "XX_B", "YY_B", "ZZ_B"):
            if getattr(self, name) <= 0:
                raise ValueError(f"RobotParams.{name} must be > 0, got {getattr(self, name)}")
        if self.XX_w is not None and self.XX_w != self.ZZ_w:
            raise ValueError(
                f"the model assumes an axisymmetric wheel: XX_w ({self.XX_w}) must equal "
                f"ZZ_w ({self.ZZ_w}) (seed §5.2.1)")

    @classmethod
    def reference(cls) -> RobotParams:
        """The reference robot (../shared/docs/reference-robot.md)."""
        return cls.from_mapping(load_reference_toml()["mechanics"])

    @classmethod
    def from_mapping(cls, table: dict[str, Any]) -> RobotParams:
        """From a TOML table; unknown keys are an error that names them."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(table) - known)
        if unknown:
            raise ValueError(f"unknown robot parameter(s) {unknown}; known: {sorted(known)}")
        missing = sorted(known - set(table) - {"XX_w"})
        if missing:
            raise ValueError(f"missing robot parameter(s) {missing}")
        return cls(**{k: float(v) for k, v in table.items()})

    def to_mapping(self) -> dict[str, float]:
        return {k: v for k, v in asdict(self).items() if v is not None}

    def replace(self, **changes: float) -> RobotParams:
        return replace(self, **changes)

    @property
    def kappa(self) -> float:
        """Angle from y1 to the line O→G in the y1z1 plane, rad: the upright q_imu."""
        return math.atan2(self.MZ_B, self.MY_B)

    @property
    def com_distance(self) -> float:
        """Distance of the centre of mass from the wheel axis, m (the seed's d)."""
        return math.hypot(self.MY_B, self.MZ_B) / self.m_B

    def phi_from_q_imu(self, q_imu: float) -> float:
        """Pitch of the centre of mass from vertical φ = κ - q_imu, rad (seed fig. 2A)."""
        return self.kappa - q_imu

    def q_imu_from_phi(self, phi: float) -> float:
        """Base-link angle from vertical q_imu = κ - φ, rad."""
        return self.kappa - phi

    def scaled(self, mass: float = 1.0, com: float = 1.0) -> RobotParams:
        """Body mass scaled by ``mass`` and centre-of-mass distance by ``com`` (for
        robustness studies); first moments scale by ``mass * com``, inertias by ``mass``."""
        k = mass * com
        return replace(self, m_B=self.m_B * mass, MX_B=self.MX_B * k, MY_B=self.MY_B * k,
                       MZ_B=self.MZ_B * k, XX_B=self.XX_B * mass, YY_B=self.YY_B * mass,
                       ZZ_B=self.ZZ_B * mass, XY_B=self.XY_B * mass, XZ_B=self.XZ_B * mass,
                       YZ_B=self.YZ_B * mass)


@dataclass(frozen=True)
class DriveTrain:
    """Motor, gearbox and drive constants. Currents in A, torques in N·m."""

    torque_constant: float  # N·m/A at the motor shaft
    gear_ratio: float
    efficiency_model: float
    efficiency_plant: float
    viscous_friction: float  # N·m·s/rad, wheel relative to the body
    k_p: int  # drive peak current, units of 0.1 A
    k_i: int
    switching_frequency_hz: float
    current_limit: float  # A
    encoder_counts_per_rev: int  # per motor revolution

    @classmethod
    def reference(cls) -> DriveTrain:
        t = load_reference_toml()["drivetrain"]
        return cls(**t)

    def wheel_torque_per_amp(self, efficiency: float | None = None) -> float:
        """N·m at the wheel per A of motor current."""
        eff = self.efficiency_model if efficiency is None else efficiency
        return self.torque_constant * self.gear_ratio * eff


@dataclass(frozen=True)
class TorqueDisturbance:
    """Random wheel-torque disturbance of the simulated plant, per wheel
    (torque_abs_sigma + torque_rel_sigma·|motor torque|)·u_i(t) + torque_common_sigma·(motor
    torque)·u_c(t) N·m, with u_L, u_R, u_c unit first-order Gauss-Markov processes of
    correlation time ``corr_s`` s, u_c one for both wheels. It stands for what the model
    leaves out on a real robot (current-loop noise, cogging and gear ripple, uneven floor;
    the common part, an error of the torque both wheels get alike); the EKF's process noise
    models the same (EkfTuning.torque_*)."""

    torque_abs_sigma: float  # N·m
    torque_rel_sigma: float  # fraction of the motor torque
    corr_s: float  # s
    torque_common_sigma: float = 0.0  # fraction of the motor torque, one factor for both

    @classmethod
    def reference(cls) -> TorqueDisturbance:
        return cls(**load_reference_toml()["disturbance"])


@dataclass(frozen=True)
class ImuParams:
    """Silicon Sensing DMU mounting and noise (reference-robot.md §IMU)."""

    position: tuple[float, float, float]  # m, in x1y1z1
    x_axis: tuple[float, float, float]  # sensor axes written in x1y1z1
    y_axis: tuple[float, float, float]
    z_axis: tuple[float, float, float]
    rate_hz: float
    gyro_noise_dps: float
    gyro_bias_dps: float
    gyro_bias_walk_dps_rt_s: float
    accel_noise_g: float
    accel_bias_g: float
    gyro_lsb_dps: float
    accel_lsb_g: float

    @classmethod
    def reference(cls) -> ImuParams:
        t = dict(load_reference_toml()["imu"])
        for k in ("position", "x_axis", "y_axis", "z_axis"):
            t[k] = tuple(float(v) for v in t[k])
        return cls(**t)
