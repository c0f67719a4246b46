"""Scenario library and the closed-loop runner: plant + sensors + controller (+ optionally an
estimator feeding the controller), all on one fixed time step.

Scenarios (reference robot): balance with pushes; forward acceleration and braking at
±2 m/s²; spin in place at 1.5 rad/s; drive a circle; recover from a 5° initial tilt.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from estimator.model import WipModel
from estimator.params import DriveTrain, ImuParams, RobotParams, TorqueDisturbance
from estimator.readings import EncoderReading, ImuReading
from krang_hw.sim.control import LqrController, Reference
from krang_hw.sim.plant import Plant, Push
from krang_hw.sim.sensors import EncoderModel, FrameTiming, ImuModel

__all__ = ["SCENARIOS", "Scenario", "SimLog", "StateSource", "run_closed_loop"]

Vec = NDArray[np.float64]


RAMP_S = 0.8  # s, cosine ramp of every set-point edge: a step in acceleration would need
# an instantaneous lean of the body, which no current limit allows.


def _smooth_pulses(t: float, pulses: tuple[tuple[float, float, float], ...],
                   order: int = 0) -> float:
    """Sum of pulses (t_start, length, level), or its ``order``-th time derivative (0-2):
    each rises over RAMP_S with a cosine, holds, and falls over RAMP_S; ``length`` is from
    the start of the rise to the end of the fall."""
    total = 0.0
    w = math.pi / RAMP_S
    for t0, length, level in pulses:
        u = t - t0
        if u <= 0.0 or u >= length:
            continue
        if u < RAMP_S:
            edge, sign = u, 1.0
        elif u > length - RAMP_S:
            edge, sign = length - u, -1.0
        else:
            total += level if order == 0 else 0.0
            continue
        if order == 0:
            total += level * 0.5 * (1.0 - math.cos(w * edge))
        elif order == 1:
            total += sign * level * 0.5 * w * math.sin(w * edge)
        else:
            total += level * 0.5 * w * w * math.cos(w * edge)
    return total


def _integral(pulses: tuple[tuple[float, float, float], ...], t: float) -> float:
    """∫₀ᵗ of ``_smooth_pulses``, closed form (each edge integrates to level·RAMP_S/2)."""
    total = 0.0
    for t0, length, level in pulses:
        u = min(max(t - t0, 0.0), length)
        rise = min(u, RAMP_S)
        area = 0.5 * (rise - RAMP_S / math.pi * math.sin(math.pi * rise / RAMP_S))
        if u > RAMP_S:
            area += min(u, length - RAMP_S) - RAMP_S
        if u > length - RAMP_S:
            fall = u - (length - RAMP_S)
            area += 0.5 * (fall + RAMP_S / math.pi * math.sin(math.pi * fall / RAMP_S))
        total += level * area
    return total


@dataclass(frozen=True)
class Profile:
    """Set points from smooth acceleration pulses: forward acceleration pulses (m/s²) and
    yaw-rate pulses (rad/s). Each pulse is (t_start s, length s, level)."""

    accel: tuple[tuple[float, float, float], ...] = ()
    yaw_rate: tuple[tuple[float, float, float], ...] = ()
    curvature: float = 0.0  # 1/m: adds curvature × v to the yaw rate (drive a circle)

    def __call__(self, t: float) -> tuple[float, float, float, float, float]:
        """(v m/s, yaw rate rad/s, forward acceleration m/s², jerk m/s³, snap m/s⁴) at t s."""
        v = _integral(self.accel, t)
        return (v, _smooth_pulses(t, self.yaw_rate) + self.curvature * v,
                _smooth_pulses(t, self.accel), _smooth_pulses(t, self.accel, 1),
                _smooth_pulses(t, self.accel, 2))


@dataclass(frozen=True)
class Scenario:
    """A closed-loop experiment: duration s, initial pitch rad, set-point profile
    (t → (v m/s, yaw rate rad/s, accel m/s²)) and pushes."""

    name: str
    duration: float
    description: str
    phi0: float = 0.0
    profile: Profile = Profile()
    pushes: tuple[Push, ...] = ()


SCENARIOS: dict[str, Scenario] = {s.name: s for s in (
    Scenario("balance_push", 8.0, "balance in place; 60 N pushes forward at 2 s and "
             "back at 5 s, 0.2 s each, 0.9 m up the base link",
             pushes=(Push(2.0, 0.2, (60.0, 0.0, 0.0)), Push(5.0, 0.2, (-60.0, 0.0, 0.0)))),
    # each acceleration pulse: 0.8 s cosine ramps around 0.2 s at ±2 m/s², Δv = 2 m/s
    Scenario("accel_brake", 8.0, "accelerate at 2 m/s² to 2 m/s, hold 1 s, brake at 2 m/s² "
             "to rest (0.8 s cosine ramps on the acceleration)",
             profile=Profile(accel=((1.0, 1.8, 2.0), (3.8, 1.8, -2.0)))),
    Scenario("spin", 6.0, "spin in place at 1.5 rad/s from 1 s to 5 s",
             profile=Profile(yaw_rate=((1.0, 4.0, 1.5),))),
    Scenario("circle", 12.0, "drive a circle of 2 m radius at 1 m/s (0.5 rad/s), starting "
             "and stopping smoothly",
             profile=Profile(accel=((0.5, 1.8, 1.0), (9.5, 1.8, -1.0)), curvature=0.5)),
    Scenario("recover_tilt", 5.0, "recover from a 5° initial tilt", phi0=math.radians(5.0)),
)}


@dataclass
class SimLog:
    """Arrays sampled every step: t (N,), truth (N,6) reduced state, est (N,6) the state the
    controller saw, currents (N,2) A, ref (N,6) the controller's reference state."""

    t: list[float] = field(default_factory=list)
    truth: list[Vec] = field(default_factory=list)
    est: list[Vec] = field(default_factory=list)
    currents: list[Vec] = field(default_factory=list)
    ref: list[Vec] = field(default_factory=list)

    def arrays(self) -> dict[str, Vec]:
        return {"t": np.array(self.t), "truth": np.array(self.truth),
                "est": np.array(self.est), "currents": np.array(self.currents),
                "ref": np.array(self.ref)}


# A state source gets each sensor sample and the last currents, and returns the state
# estimate (x, ψ, φ, ẋ, ψ̇, φ̇) the controller uses. ``None`` means: feed back the truth.
StateSource = Callable[[float, EncoderReading, ImuReading, Vec], Vec]


def run_closed_loop(scenario: Scenario, *, robot: RobotParams | None = None,
                    plant_robot: RobotParams | None = None,
                    drivetrain: DriveTrain | None = None, imu: ImuParams | None = None,
                    seed: int = 0, dt: float = 1e-3, estimator: StateSource | None = None,
                    duration: float | None = None, init_s: float = 0.0,
                    progress: Callable[[Iterable[int]], Iterable[int]] | None = None,
                    disturbance: TorqueDisturbance | Literal["reference"] | None = "reference",
                    encoder_timing: FrameTiming | None = None) -> SimLog:
    """Simulate ``scenario`` under the reference LQR.

    ``robot`` is what the controller (and estimator) assume; ``plant_robot`` the simulated
    robot (default: the same; pass a perturbed one for mismatch studies). With an
    ``estimator``, ``init_s`` seconds of standing data come first: the robot is held still
    at its initial pose (on its stand) while the sensors stream, times t < 0.
    ``encoder_timing``: the drives' frames' latency error and jitter (none: exact).
    """
    robot = robot or RobotParams.reference()
    plant_robot = plant_robot or robot
    drivetrain = drivetrain or DriveTrain.reference()
    imu = imu or ImuParams.reference()
    rng = np.random.default_rng(seed)
    if isinstance(disturbance, str):
        disturbance = TorqueDisturbance.reference()
    plant = Plant(plant_robot, drivetrain, dt=dt, pushes=scenario.pushes,
                  disturbance=disturbance, rng=np.random.default_rng([seed, 1]))
    plant.set_pitch(scenario.phi0)
    ctrl = LqrController(WipModel(robot), drivetrain)
    enc = EncoderModel(drivetrain, timing=encoder_timing, rng=np.random.default_rng([seed, 2]))
    imu_model = ImuModel(imu, plant_robot, rng)
    log = SimLog()
    steps = round((duration or scenario.duration) / dt)
    x_ref = psi_ref = 0.0
    currents = np.zeros(2)
    if estimator is not None and init_s > 0:
        n_hold = round(init_s / dt)
        for k in range(n_hold):
            t_hold = (k - n_hold) * dt
            enc_r = replace(enc.read(plant), t=t_hold)
            imu_r = replace(imu_model.read(plant), t=t_hold)
            estimator(t_hold, enc_r, imu_r, currents)
    it: Iterable[int] = range(steps)
    if progress is not None:
        it = progress(it)
    for _ in it:
        t = plant.t
        v, r, a, j, sn = scenario.profile(t)
        ref = Reference(v=v, yaw_rate=r, accel=a, jerk=j, snap=sn, x=x_ref, psi=psi_ref)
        truth = plant.reduced_state()
        if estimator is None:
            seen = truth
        else:
            seen = estimator(t, enc.read(plant), imu_model.read(plant), currents)
        currents = ctrl.currents(seen, ref)
        log.t.append(t)
        log.truth.append(truth)
        log.est.append(np.asarray(seen, dtype=float))
        log.currents.append(currents)
        log.ref.append(ctrl.feedforward(ref)[0])
        plant.step(currents)
        x_ref += v * dt
        psi_ref += r * dt
    return log
