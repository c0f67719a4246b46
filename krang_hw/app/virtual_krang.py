"""The virtual Krang: two simulated AMC drives and a DMU on a python-can bus, with the
plant simulator behind them, stepping in real time (or ``time_scale`` times slower).

    krang sim --channel vcan0            # on SocketCAN
    VirtualKrang(can.Bus(interface="virtual", channel="k"))   # in-process, for tests

Simulated time is the devices' clock: TPDO cycles, SDO delays and DMU samples are in plant
seconds. ``imu_rate_hz`` and the drives' Timer-1 cycle (set by the client at start-up) set
the frame rate; inside UML keep the total near 1,000 frames/s.

``frame_timing`` (``bus_timing.BusTiming``, its host jitter unused): the frames of a step go
out together, stamped by the receiving host when they arrive, as before; but each drive's
position is the angle of its frame's delay earlier (θ − ω·delay), the delay being what a
real bus gives that frame: the drive's ready time after sampling, then the wait behind the
step's other frames by CAN-ID priority (``bus_timing.arbitrate``, the bus's backlog carried
from step to step). So the daemon sees positions that trail their stamps by 0.2-0.6 ms, as
on the robot, without scheduling frames to the microsecond. The host's commands enter the
arbitration as ready ``command_ready_s`` into each step (the simulator cannot know when
they are sent); the DMU's signals are not shifted (they change too slowly for 0.1-0.3 ms to
matter).

``disturbance``: the plant's random wheel-torque disturbance (``TorqueDisturbance``: what a
real drive train adds beyond the model, drawn from ``seed``); none by default, as the live
test bed runs; the offline recorder's logs have the reference one.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable, Sequence

import can
import numpy as np

from estimator.params import DriveTrain, ImuParams, RobotParams, TorqueDisturbance
from krang_hw.amc_codec import Pdo, pdo_id
from krang_hw.bus_timing import BusTiming, arbitrate
from krang_hw.canopen_codec import sdo_tx_id
from krang_hw.frame_reader import frame_reader
from krang_hw.frames import Frame
from krang_hw.sim.plant import IX, Plant, Push
from krang_hw.sim.sensors import ImuModel
from krang_hw.virtual.devices import TIMER_TOLERANCE_S, VirtualDmu, VirtualDrive

__all__ = ["VirtualKrang"]

MAX_BACKLOG_S = 0.005  # s of frames waiting on an overloaded bus, at most
MAX_CATCH_UP_S = 0.5  # s the sim loop may be behind and still send every step's frames
# the CPU and the GIL let go: sched_yield releases the GIL around the call (time.sleep(0)
# only the GIL, where there is no sched_yield)
_yield = getattr(os, "sched_yield", lambda: time.sleep(0))


def _can_id(f: Frame) -> int:
    return f.can_id


class VirtualKrang:
    def __init__(self, bus: can.BusABC, *, robot: RobotParams | None = None,
                 drivetrain: DriveTrain | None = None, imu: ImuParams | None = None,
                 time_scale: float = 1.0, imu_rate_hz: float = 1000.0, seed: int = 0,
                 dmu_streaming: bool = False, pushes: Sequence[Push] = (),
                 left_node: int = 0x20, right_node: int = 0x21, dt: float = 1e-3,
                 initial_pitch: float = 0.0, owns_bus: bool = False,
                 frame_timing: BusTiming | None = None,
                 disturbance: TorqueDisturbance | None = None) -> None:
        if time_scale <= 0:
            raise ValueError("time_scale must be > 0 (1 = real time, 10 = ten times slower)")
        self.bus = bus
        self.owns_bus = owns_bus
        robot = robot or RobotParams.reference()
        drivetrain = drivetrain or DriveTrain.reference()
        self.plant = Plant(robot, drivetrain, dt=dt, pushes=pushes, disturbance=disturbance,
                           rng=None if disturbance is None
                           else np.random.default_rng([seed, 1]))
        # load the compiled plant step now: a first step when the robot leaves its stand
        # would stall the frame stream for a moment (drives and DMU "lost")
        Plant(robot, drivetrain, dt=dt).step((0.0, 0.0))
        self.plant.set_pitch(initial_pitch)
        self.imu_model = ImuModel(imu or ImuParams.reference(), robot,
                                  np.random.default_rng(seed))
        self.left = VirtualDrive(left_node, k_p=drivetrain.k_p, k_i=drivetrain.k_i,
                                 k_s_raw=round(drivetrain.switching_frequency_hz / 1000 * 65536),
                                 sign=1)
        self.right = VirtualDrive(right_node, k_p=drivetrain.k_p, k_i=drivetrain.k_i,
                                  k_s_raw=round(drivetrain.switching_frequency_hz / 1000
                                                * 65536), sign=-1)
        self.dmu = VirtualDmu(streaming=dmu_streaming)
        self.time_scale = time_scale
        self.imu_period = 1.0 / imu_rate_hz
        self.counters = {"steps": 0, "rx": 0, "tx": 0, "tx_errors": 0, "overruns": 0,
                         "frames_lost": 0}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        # the socket pair's: a step's frames in one datagram (krang run --sim)
        self._send_frames: Callable[[list[tuple[int, bytes]], float], None] | None = getattr(
            bus, "send_frames", None)
        self._next_imu = 0.0
        self._enc0 = self.plant.wheel_angles_rel_body()
        self.on_stand = False  # True: held still at its pose (the plant is not integrated)
        self.frame_timing = frame_timing
        self._timing_rng = np.random.default_rng(seed + 7919)
        self._pos_ids = (pdo_id(left_node, Pdo.POSITION), pdo_id(right_node, Pdo.POSITION))
        self._nodes = (left_node, right_node)
        self._sdo_answer_ids = frozenset(sdo_tx_id(n) for n in self._nodes)
        # each drive's position delay (s) from the last step's arbitration, the bus's backlog
        # and the host's last command frames (id, length)
        self.position_delay_s = ([0.0, 0.0] if frame_timing is None
                                 else [frame_timing.drive_ready_s[n] for n in self._nodes])
        self._bus_free = -np.inf
        self._commands: dict[int, int] = {}
        # after each step: (plant time s, true (x, ψ, φ, ẋ, ψ̇, φ̇)), e.g. to export the truth
        self.on_step: Callable[[float, np.ndarray], None] | None = None
        # the host's wall clock (s) of the step running now, when the sim loop paces it: the
        # instant its frames were due, not when this Python thread got to send them
        self.step_stamp: float | None = None

    @property
    def t(self) -> float:
        """Simulated time, s."""
        return self.plant.t

    def truth(self) -> tuple[float, np.ndarray]:
        """(plant time s, the true (x, ψ, φ, ẋ, ψ̇, φ̇)) now, consistent with each other."""
        with self._lock:
            return self.plant.t, np.array(self.plant.reduced_state(), dtype=float)

    def _handle(self, frame: Frame) -> None:
        with self._lock:
            if self.frame_timing is not None and frame.can_id in self._command_ids:
                self._commands[frame.can_id] = len(frame.data)
            self._deliver(frame, self.plant.t)

    def _deliver(self, frame: Frame, now: float) -> None:
        """``frame`` to every device at plant time ``now`` s (the lock held)."""
        self.left.handle(frame, now)
        self.right.handle(frame, now)
        self.dmu.handle(frame)

    def step(self, arrivals: Sequence[tuple[float, Frame]] = ()) -> list[Frame]:
        """One plant step with the drives' currents; returns the frames now due.
        ``arrivals``: (offset s into the step, frame) the drives receive within it (an
        offline recorder's commands, at the end of their transmission): a current command
        among them changes its wheel's current there, not at the step's start."""
        with self._lock:
            start = (self.left.current, self.right.current)
            changes, now = [], self.plant.t
            for off, f in sorted(arrivals, key=lambda a: a[0]):
                before = (self.left.current, self.right.current)
                self._deliver(f, now + off)
                after = (self.left.current, self.right.current)
                changes += [(off, w, after[w]) for w in (0, 1) if after[w] != before[w]]
            if self.on_stand:
                self.plant.hold()
            else:
                self.plant.step(start, changes)
            s, t = self.plant.state, self.plant.t
            xd, psid, phid = (float(v) for v in s[IX.XD:])
            rate_l, rate_r = self.plant.model.wheel_rates(xd, psid, phid)
            ang_l, ang_r = self.plant.wheel_angles_rel_body()
            d_l, d_r = self.position_delay_s  # the angles their frames' delay ago
            self.left.set_motion(ang_l - self._enc0[0] - rate_l * d_l, rate_l)
            self.right.set_motion(ang_r - self._enc0[1] - rate_r * d_r, rate_r)
            self.left.tick(t)
            self.right.tick(t)
            out = self.left.due(t) + self.right.due(t)
            if t + TIMER_TOLERANCE_S >= self._next_imu:
                self._next_imu += self.imu_period
                r = self.imu_model.read(self.plant)
                out += self.dmu.tick(r.gyro, r.accel)
            if self.frame_timing is not None and out:
                self._queue_on_bus(out, t)
            self.counters["steps"] += 1
            if self.on_step is not None:
                self.on_step(t, np.array(self.plant.reduced_state(), dtype=float))
            return out

    @property
    def _command_ids(self) -> tuple[int, int]:
        return tuple(pdo_id(n, Pdo.CURRENT_COMMAND) for n in self._nodes)  # type: ignore[return-value]

    def _queue_on_bus(self, out: list[Frame], t: float) -> None:
        """The step's frames (and the host's commands) through the bus's arbitration: each
        drive's position delay for the next step."""
        ft = self.frame_timing
        assert ft is not None
        frames = [(f.can_id, len(f.data), t + ft.ready_after_s(f.can_id, self._timing_rng))
                  for f in out]
        frames += [(cid, n, t + ft.command_ready_s) for cid, n in self._commands.items()]
        done, free = arbitrate(frames, ft.bitrate, self._bus_free)
        self._bus_free = min(free, t + MAX_BACKLOG_S)  # an overloaded bus: do not grow forever
        for (cid, _, _), t_done in zip(frames, done, strict=False):
            if cid in self._pos_ids:
                self.position_delay_s[self._pos_ids.index(cid)] = t_done - t

    def _rx_loop(self) -> None:
        read = frame_reader(self.bus)
        while not self._stop.is_set():
            try:
                frame = read(0.01)
            except (can.CanError, OSError):
                time.sleep(0.01)  # a bus that is down: do not spin
                continue
            if isinstance(frame, Frame):
                self.counters["rx"] += 1
                self._handle(frame)

    def _sim_loop(self) -> None:
        """Steps the plant every dt (× time_scale) of the host's clock and sends each step's
        frames stamped with the instant the step was due (``step_stamp``). A bus whose
        driver stamps frames itself (SocketCAN: the kernel, on arrival) ignores the stamp;
        the socket pair of ``krang run --sim`` carries it, as a kernel would have stamped
        the frames of devices that keep their schedule: a Python loop on a loaded host
        sends them up to a millisecond late (σ 0.44-0.67 ms of the stamps' intervals in
        make demo logs), and those late stamps were the measurement times the EKF got."""
        wall_dt = self.plant.dt * self.time_scale
        next_t = time.monotonic()
        wall_minus_mono = time.time() - next_t
        send_frame = getattr(self.bus, "send_frame", None)  # the socket pair's, no Message
        while not self._stop.is_set():
            self.step_stamp = stamp = next_t + wall_minus_mono
            # all of a step's frames are queued at once: the bus's arbitration delivers
            # them lowest ID first (the DMU's 0x40/0x50 before the drives' TPDOs), not in
            # the order the devices were stepped
            self._send_all(sorted(self.step(), key=_can_id), stamp, send_frame)
            next_t += wall_dt
            now = time.monotonic()
            delay = next_t - now
            if delay > 0:
                time.sleep(delay)
            elif delay < -MAX_CATCH_UP_S:
                # hopelessly behind: the plant runs through the steps it missed, their
                # frames lost, so its time stays the host's. (Restarting the schedule, as
                # this did for any 50 ms, froze the plant while the stamps jumped ahead: the
                # EKF then predicted the robot on over a gap it had stood still in.)
                self.counters["overruns"] += 1
                while next_t < now:
                    self.step_stamp = stamp = next_t + wall_minus_mono
                    # a device's answers are not lost with its periodic frames: a drive
                    # answers each SDO request, however late its host reads the bus
                    out = self.step()
                    answers = [f for f in out if f.can_id in self._sdo_answer_ids]
                    self.counters["frames_lost"] += len(out) - len(answers)
                    self._send_all(answers, stamp, send_frame)
                    next_t += wall_dt
            else:
                # behind by less: the steps due go out without waiting, each stamped when it
                # was due, as a reader that was held up finds frames waiting in its buffer;
                # one step at a time, the GIL and the CPU let go between them, so that a
                # catch-up does not starve the threads and processes beside it (the HIL
                # tests' daemon runs in this process, in a one-CPU guest: its watchdog poll
                # once came 77 ms late during one)
                _yield()

    def _send_all(self, frames: Sequence[Frame], stamp: float,
                  send_frame: Callable[[int, bytes, float], None] | None) -> None:
        if self._send_frames is not None and len(frames) > 1:
            try:
                self._send_frames([(f.can_id, f.data) for f in frames], stamp)
                self.counters["tx"] += len(frames)
            except (can.CanError, OSError):
                self.counters["tx_errors"] += len(frames)
            return
        for f in frames:
            try:
                if send_frame is not None:
                    send_frame(f.can_id, f.data, stamp)
                else:
                    self.bus.send(can.Message(timestamp=stamp, arbitration_id=f.can_id,
                                              data=f.data, is_extended_id=False))
                self.counters["tx"] += 1
            except (can.CanError, OSError):
                self.counters["tx_errors"] += 1

    def start(self) -> VirtualKrang:
        for target, name in ((self._rx_loop, "vkrang-rx"), (self._sim_loop, "vkrang-sim")):
            th = threading.Thread(target=target, name=name, daemon=True)
            th.start()
            self._threads.append(th)
        return self

    def stop(self) -> None:
        self._stop.set()
        for th in self._threads:
            th.join(timeout=1.0)
        if self.owns_bus:
            self.bus.shutdown()

    def __enter__(self) -> VirtualKrang:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
