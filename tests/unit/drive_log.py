"""Recording a candump log of the virtual Krang driving in closed loop, with the truth beside
it: what `krang replay` is tested on. Frames are stamped as on a real bus
(``krang_hw.bus_timing.arbitrate``): each is ready a device-specific moment after its
sampling instant, then waits for the bus, where the lowest identifier wins, and is stamped
when received plus the host's jitter; the host's own commands are in the log too, queued
the same way."""

from __future__ import annotations

import gzip
import math
from pathlib import Path

import can
import numpy as np

from estimator.model import WipModel
from estimator.params import DriveTrain, RobotParams
from krang_hw.app.virtual_krang import VirtualKrang
from krang_hw.bus_timing import arbitrate, host_stamps
from krang_hw.frames import Frame
from krang_hw.protocol import KrangProtocol, ProtocolConfig
from krang_hw.sim.control import LqrController, Reference
from krang_hw.sim.plant import Push
from krang_hw.sim.scenarios import Profile

ROBOT, DRIVE = RobotParams.reference(), DriveTrain.reference()
T0 = 1_700_000_000.0  # the log's clock: epoch seconds, as candump writes them
DRIVE_READY = {0x20: 1.5e-4, 0x21: 3.0e-4}  # s after sampling the frame is ready, per drive
IMU_READY = 1.0e-4
COMMAND_READY = 1.0e-4  # after the step the host computed it in
HOST_JITTER = 2e-5  # s, the host's stamp delay scale


def record(seconds: float, profile: Profile, pushes: tuple[Push, ...] = (), seed: int = 1,
           imu_rate_hz: float = 1000.0) -> tuple[list[str], np.ndarray]:
    """(candump -l lines, truth rows (t, x, ψ, φ, ẋ, ψ̇, φ̇) at every plant step)."""
    rng = np.random.default_rng(seed)
    bus = can.Bus(interface="virtual", channel=f"drive-log-{seed}", receive_own_messages=False)
    vk = VirtualKrang(bus, seed=seed, pushes=pushes, imu_rate_hz=imu_rate_hz)
    proto = KrangProtocol(ProtocolConfig())
    ctrl = LqrController(WipModel(ROBOT), DRIVE)

    def deliver(frames: list[Frame]) -> None:
        for f in frames:
            vk._handle(f)

    deliver(proto.start(vk.t))
    while not proto.drives_ready:  # start-up (not logged: the log starts mid-stream)
        for f in vk.step():
            deliver(proto.receive(Frame(f.can_id, f.data, vk.t), vk.t)[1])
        deliver(proto.poll(vk.t)[1])
    lines: list[tuple[float, str]] = []
    truth: list[tuple[float, ...]] = []
    t_start = vk.t
    x_ref = psi_ref = 0.0
    bus_free = -math.inf
    while vk.t - t_start < seconds:
        rx = vk.step()
        now = vk.t
        t_log = T0 + (now - t_start)
        truth.append((t_log, *vk.plant.reduced_state()))
        on_bus: list[tuple[Frame, float]] = []
        for f in rx:
            node = 0x20 if 0x2E3 <= f.can_id <= 0x2E6 else 0x21
            ready = IMU_READY if f.can_id in (0x40, 0x50) else DRIVE_READY[node]
            on_bus.append((f, t_log + ready))
            deliver(proto.receive(Frame(f.can_id, f.data, now), now)[1])
        deliver(proto.poll(now)[1])
        v, r, a, j, s = profile(now - t_start)
        x_ref += v * vk.plant.dt
        psi_ref += r * vk.plant.dt
        tau = ctrl.torques(vk.plant.reduced_state(),
                           Reference(v, r, a, j, s, x_ref, psi_ref))
        for f in proto.command_torque(float(tau[0]), float(tau[1]), now):
            on_bus.append((f, t_log + COMMAND_READY))
            vk._handle(f)
        done, bus_free = arbitrate([(f.can_id, len(f.data), t) for f, t in on_bus],
                                   bus_free_at=bus_free)
        for (f, _), stamp in zip(on_bus, host_stamps(done, HOST_JITTER, rng), strict=True):
            lines.append((stamp, f"({stamp:.6f}) can0 {f.can_id:03X}#{f.data.hex().upper()}"))
    bus.shutdown()
    lines.sort(key=lambda p: p[0])  # as received: in timestamp order
    return [ln for _, ln in lines], np.array(truth)


def write_log(path: Path, lines: list[str]) -> Path:
    opener = gzip.open if path.suffix == ".gz" else open
    with opener(path, "wt") as f:  # type: ignore[operator]
        f.write("\n".join(lines) + "\n")
    return path


def truth_at(truth: np.ndarray, t_abs: np.ndarray) -> np.ndarray:
    """Truth (N, 6) interpolated at the absolute times t_abs."""
    return np.column_stack([np.interp(t_abs, truth[:, 0], truth[:, 1 + i]) for i in range(6)])


DRIVE_AND_TURN = Profile(accel=((0.2, 1.5, 1.0),), yaw_rate=((1.0, 10.0, 0.8),))
DEG = math.pi / 180.0
