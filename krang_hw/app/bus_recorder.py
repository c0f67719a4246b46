"""A candump log of the virtual Krang driving in closed loop, with the truth beside it: what
`krang replay`'s tests and the real-bus Monte Carlo (``bench/bench_real_bus.py``) run on.

Frames are stamped as on a real bus (``krang_hw.bus_timing.arbitrate``): each is ready a
device-specific moment after its sampling instant (plus a random part), then waits for the
bus, where the lowest identifier wins, and is stamped when received plus the host's jitter.
The host's own current commands are in the log too, queued the same way, and the drives
take each when its transmission ends (the plant's step split there,
``VirtualKrang.step(arrivals)``), so a command never acts before its stamp. The controller is
the reference LQR on the plant's true state, so the log's estimates can be judged alone.
The start-up SDO exchange is logged only when asked (``with_startup``): by default the log
starts mid-stream, like krang-drive-1.
"""

from __future__ import annotations

import gzip
import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Literal, NamedTuple

import can
import numpy as np
from numpy.typing import NDArray

from estimator.model import WipModel
from estimator.params import DriveTrain, RobotParams, TorqueDisturbance
from krang_hw.amc_codec import Pdo, pdo_id
from krang_hw.app.virtual_krang import VirtualKrang
from krang_hw.bus_timing import BusTiming, arbitrate, host_stamps
from krang_hw.canopen_codec import sdo_tx_id
from krang_hw.frames import Frame
from krang_hw.protocol import KrangProtocol, ProtocolConfig
from krang_hw.sim.control import LqrController, Reference
from krang_hw.sim.plant import Push
from krang_hw.sim.scenarios import Profile

__all__ = ["T0", "BusTiming", "Recording", "Slip", "record", "truth_at", "write_log"]

T0 = 1_700_000_000.0  # s, the log's clock at its first step: epoch seconds, as candump's
LEFT_NODE, RIGHT_NODE = 0x20, 0x21
# what a start-up log holds besides the host's requests: the drives' SDO answers
_STARTUP_IDS = frozenset(sdo_tx_id(n) for n in (LEFT_NODE, RIGHT_NODE))


@dataclass(frozen=True)
class Slip:
    """One wheel loses traction: its encoder gains ``gain`` of its own motion during
    [t_start, t_start + duration) s of the log, and keeps what it gained."""

    t_start: float
    duration: float
    gain: float = 0.3
    side: str = "left"


class Recording(NamedTuple):
    """candump ``-l`` lines in reception order, and the truth: rows (t s on the log's clock,
    x m, ψ rad, φ rad, ẋ m/s, ψ̇ rad/s, φ̇ rad/s) at every plant step."""

    lines: list[str]
    truth: NDArray[np.float64]


def record(seconds: float, profile: Profile, pushes: tuple[Push, ...] = (), seed: int = 1,
           imu_rate_hz: float = 1000.0, timing: BusTiming | None = None,
           slip: Slip | None = None, plant_robot: RobotParams | None = None,
           initial_pitch: float = 0.0, drives: DriveTrain | None = None,
           with_startup: bool = False,
           disturbance: TorqueDisturbance | Literal["reference"] | None = "reference"
           ) -> Recording:
    """``seconds`` of driving ``profile`` with ``pushes`` (times s from the log's start);
    ``plant_robot`` the simulated robot when it differs from the reference (the controller
    and every reader assume the reference); ``initial_pitch`` rad: the robot's tilt when
    the log starts (set after the drives' start-up); ``drives``: the drive train whose
    constants (k_p, k_i, switching frequency) the drives report at start-up, when they
    differ from the reference's; ``with_startup``: the log begins with the start-up's NMT
    and SDO exchange (a log from power-up), 1 ms a frame, before the driving;
    ``disturbance``: the plant's wheel-torque disturbance (a real drive train's cogging,
    ripple and current-loop error, the one the closed-loop Monte Carlo has; None: the
    model's torques exactly)."""
    timing = timing or BusTiming()
    if isinstance(disturbance, str):
        disturbance = TorqueDisturbance.reference()
    rng = np.random.default_rng(seed)
    robot, drive = RobotParams.reference(), DriveTrain.reference()
    bus = can.Bus(interface="virtual", channel=f"bus-recorder-{seed}-{id(rng)}",
                  receive_own_messages=False)
    vk = VirtualKrang(bus, seed=seed, imu_rate_hz=imu_rate_hz, robot=plant_robot or robot,
                      drivetrain=drives, disturbance=disturbance)
    proto = KrangProtocol(ProtocolConfig())
    ctrl = LqrController(WipModel(robot), drive)
    slip_id = pdo_id(LEFT_NODE if slip is None or slip.side == "left" else RIGHT_NODE,
                     Pdo.POSITION)
    slip_extra, slip_prev = 0.0, None

    startup: list[Frame] = []  # the start-up's frames both ways, in order

    def deliver(frames: list[Frame]) -> None:
        for f in frames:
            vk._handle(f)
            if not proto.drives_ready:
                startup.append(f)

    deliver(proto.start(vk.t))
    while not proto.drives_ready:  # start-up
        for f in vk.step():
            if f.can_id in _STARTUP_IDS:
                startup.append(f)
            deliver(proto.receive(Frame(f.can_id, f.data, vk.t), vk.t)[1])
        deliver(proto.poll(vk.t)[1])
    lines: list[tuple[float, str]] = []
    if with_startup:
        for i, f in enumerate(startup):
            stamp = T0 - 1e-3 * (len(startup) - i)
            lines.append((stamp, f"({stamp:.6f}) can0 {f.can_id:03X}#{f.data.hex().upper()}"))
    truth: list[tuple[float, ...]] = []
    if initial_pitch:
        vk.plant.set_pitch(initial_pitch)
    t_start = vk.t
    vk.plant.pushes = [replace(p, t_start=p.t_start + t_start) for p in pushes]  # log time
    x_ref = psi_ref = 0.0
    bus_free = -math.inf
    # the host's commands reach the drives at the end of their transmission (the bus's
    # arbitration below), up to a step or more after the step that computed them: until
    # then the drives run on the previous current (plant time s, frame)
    pending: list[tuple[float, Frame]] = []
    dt = vk.plant.dt
    while vk.t - t_start < seconds:
        arrivals = [(tp - vk.t, f) for tp, f in pending if tp - vk.t < dt]
        pending = [(tp, f) for tp, f in pending if tp - vk.t >= dt]
        rx = vk.step(arrivals)
        now = vk.t
        t_rel = now - t_start
        t_log = T0 + t_rel
        truth.append((t_log, *vk.plant.reduced_state()))
        on_bus: list[tuple[Frame, float]] = []
        for f in rx:
            deliver(proto.receive(Frame(f.can_id, f.data, now), now)[1])
            if slip is not None and f.can_id == slip_id:
                counts = int.from_bytes(f.data[2:6], "little", signed=True)
                if slip_prev is not None and slip.t_start <= t_rel < slip.t_start + slip.duration:
                    slip_extra += slip.gain * (counts - slip_prev)
                slip_prev = counts
                f = Frame(f.can_id, f.data[:2] + int(counts + round(slip_extra)).to_bytes(
                    4, "little", signed=True) + f.data[6:])
            on_bus.append((f, t_log + timing.ready_after_s(f.can_id, rng)))
        deliver(proto.poll(now)[1])
        v, r, a, j, s = profile(t_rel)
        x_ref += v * dt
        psi_ref += r * dt
        tau = ctrl.torques(vk.plant.reduced_state(), Reference(v, r, a, j, s, x_ref, psi_ref))
        n_sensed = len(on_bus)
        for f in proto.command_torque(float(tau[0]), float(tau[1]), now):
            on_bus.append((f, t_log + timing.command_ready_s))
        done, bus_free = arbitrate([(f.can_id, len(f.data), t) for f, t in on_bus],
                                   timing.bitrate, bus_free)
        pending += [(now + (t_done - t_log), f)
                    for (f, _), t_done in zip(on_bus[n_sensed:], done[n_sensed:], strict=True)]
        for (f, _), stamp in zip(on_bus, host_stamps(done, timing.host_jitter_s, rng),
                                 strict=True):
            lines.append((stamp, f"({stamp:.6f}) can0 {f.can_id:03X}#{f.data.hex().upper()}"))
    bus.shutdown()
    lines.sort(key=lambda p: p[0])  # as received: in timestamp order
    return Recording([ln for _, ln in lines], np.array(truth))


def write_log(path: Path, lines: list[str]) -> Path:
    """The lines as a candump file, gzip-compressed when ``path`` ends in .gz."""
    opener = gzip.open if path.suffix == ".gz" else open
    with opener(path, "wt") as f:  # type: ignore[operator]
        f.write("\n".join(lines) + "\n")
    return path


def truth_at(truth: NDArray[np.float64], t_abs: NDArray[np.float64]) -> NDArray[np.float64]:
    """Truth (N, 6) interpolated at the absolute times ``t_abs`` s."""
    return np.column_stack([np.interp(t_abs, truth[:, 0], truth[:, 1 + i]) for i in range(6)])
