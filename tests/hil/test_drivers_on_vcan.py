"""The drivers against the virtual Krang on real SocketCAN (vcan0), with outside observers:
candump (can-utils) and a separate raw python-can socket.

Rates are modest for User-Mode Linux: TPDOs every 10 ms per drive (the client configures
Timer 1), DMU at 100 Hz, about 1,000 frames/s in all.
"""

from __future__ import annotations

import subprocess
import threading
import time

import can
import pytest

from krang_hw.amc_codec import parse_current_command
from krang_hw.driver import KrangDriver
from krang_hw.frames import Frame, StartupError
from krang_hw.imu_stream import ImuStreamParams
from krang_hw.protocol import ProtocolConfig, Side
from krang_hw.startup import StartupParams
from krang_hw.torque import TorqueLimits, TripReason
from krang_hw.virtual.krang import VirtualKrang

pytestmark = pytest.mark.hil

CURRENT_IDS = (0x2E2, 0x2E9)


def hil_config(**startup: float) -> ProtocolConfig:
    return ProtocolConfig(startup=StartupParams(tpdo_period_ms=10, **startup),
                          drive_timeout_s=0.25, imu=ImuStreamParams(stall_s=0.25),
                          limits=TorqueLimits(watchdog_s=0.05))


def bus(channel: str) -> can.BusABC:
    return can.Bus(interface="socketcan", channel=channel, receive_own_messages=False)


class Observer:
    """A separate raw socket recording every frame with its kernel timestamp."""

    def __init__(self, channel: str) -> None:
        self.bus = bus(channel)
        self.frames: list[Frame] = []
        self._stop = threading.Event()
        self._th = threading.Thread(target=self._run, daemon=True)
        self._th.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            m = self.bus.recv(timeout=0.05)
            if m is not None:
                self.frames.append(Frame(m.arbitration_id, bytes(m.data), m.timestamp))

    def close(self) -> None:
        self._stop.set()
        self._th.join()
        self.bus.shutdown()


@pytest.fixture
def krang(vcan_channel: str):
    vk = VirtualKrang(bus(vcan_channel), imu_rate_hz=100.0, owns_bus=True).start()
    yield vk
    vk.stop()


def test_start_read_and_command(vcan_channel: str, krang: VirtualKrang) -> None:
    with KrangDriver(bus(vcan_channel), hil_config(), owns_bus=True) as drv:
        drv.start(timeout_s=20.0)
        time.sleep(0.3)
        left, right = drv.wheel(Side.LEFT), drv.wheel(Side.RIGHT)
        assert left.state == right.state == "operation enabled"
        assert left.age_s is not None and left.age_s < 0.1
        assert drv.last_imu is not None
        # at rest the accelerometer sees +1 g, tilted by q_imu = κ about the mounting
        ax, ay, az = drv.last_imu.accel
        assert (ax * ax + ay * ay + az * az) ** 0.5 == pytest.approx(9.81, abs=0.2)
        for _ in range(20):
            drv.command(12.705, 12.705)  # 10 A per wheel
            time.sleep(0.01)
        assert krang.left.current == pytest.approx(10.0, abs=0.01)
        assert krang.right.current == pytest.approx(10.0, abs=0.01)
        assert krang.right.command_counts < 0  # mirrored on the bus
        for _ in range(5):  # keep commanding: 50 ms of silence would trip the watchdog
            drv.command(12.705, 12.705)
            time.sleep(0.01)
        assert drv.wheel(Side.LEFT).current == pytest.approx(10.0, abs=0.05)
        pos = drv.wheel(Side.LEFT).position
        assert pos is not None and pos > 0  # the wheels turned forward relative to the body
    c = drv.counters()
    print("COUNTERS", c)
    assert c["frames"]["malformed"] == 0 and c["io"]["tx_errors"] == 0


def test_watchdog_zeroes_current_seen_by_candump(vcan_channel: str, krang: VirtualKrang) -> None:
    with KrangDriver(bus(vcan_channel), hil_config(), owns_bus=True) as drv:
        drv.start(timeout_s=20.0)
        dump = subprocess.Popen(["candump", "-L", f"{vcan_channel},2E2:7FF,2E9:7FF"],
                                stdout=subprocess.PIPE, text=True)
        time.sleep(0.3)
        for _ in range(30):
            drv.command(20.0, -20.0)
            time.sleep(0.01)
        time.sleep(0.4)  # the controller went silent
        dump.terminate()
        out, _ = dump.communicate(timeout=5)
        assert drv.proto.torque.counts["watchdog_trips"] == 1
    frames = []
    for line in out.splitlines():
        stamp, _, frame = line.split()
        cid, data = frame.split("#")
        frames.append((float(stamp.strip("()")), int(cid, 16), bytes.fromhex(data)))
    nonzero = [f for f in frames if parse_current_command(Frame(f[1], f[2]))[1] != 0]
    t_last = max(f[0] for f in nonzero)
    first_zero = {cid: min(f[0] for f in frames if f[1] == cid and f[0] > t_last)
                  for cid in CURRENT_IDS}
    latency = {cid: t - (t_last + 0.05) for cid, t in first_zero.items()}
    print(f"\nwatchdog: zero current {latency[0x2E2] * 1e3:.1f} ms (left), "
          f"{latency[0x2E9] * 1e3:.1f} ms (right) after the 50 ms deadline")
    for cid in CURRENT_IDS:
        assert -0.002 <= latency[cid] <= 0.03, latency
    assert krang.left.current == 0.0 and krang.right.current == 0.0


def test_drive_fault_zeroes_both_motors(vcan_channel: str, krang: VirtualKrang) -> None:
    obs = Observer(vcan_channel)
    try:
        with KrangDriver(bus(vcan_channel), hil_config(), owns_bus=True) as drv:
            drv.start(timeout_s=20.0)
            stop = threading.Event()

            def controller() -> None:
                while not stop.is_set():
                    drv.command(15.0, 15.0)
                    time.sleep(0.01)

            th = threading.Thread(target=controller, daemon=True)
            th.start()
            time.sleep(0.3)
            assert krang.right.current > 10.0
            t_fault = time.time()
            krang.left.fault()
            time.sleep(0.3)
            stop.set()
            th.join()
            assert drv.proto.torque.tripped == TripReason.DRIVE_FAULT
            assert krang.right.current == 0.0 and krang.left.current == 0.0
    finally:
        obs.close()
    # the first left TPDO (any of 0x2E3-0x2E6: all carry the statusword) showing the fault
    fault_tpdo = min(f.timestamp for f in obs.frames
                     if 0x2E3 <= f.can_id <= 0x2E6 and len(f.data) >= 2
                     and f.data[0] & 0x4F == 0x08 and f.timestamp >= t_fault)
    after = [f for f in obs.frames if f.can_id in CURRENT_IDS and f.timestamp > fault_tpdo]
    # a command already on its way when the fault TPDO went out may still be non-zero; from
    # the first zero frame on, every current frame of that drive is zero
    first = {cid: min(f.timestamp for f in after
                      if f.can_id == cid and parse_current_command(f)[1] == 0)
             for cid in CURRENT_IDS}
    assert all(parse_current_command(f)[1] == 0 for f in after if f.timestamp >= first[f.can_id])
    print(f"\ndrive fault: both zeroed {max(first.values()) - fault_tpdo:.4f} s after the "
          "fault statusword")
    assert max(first.values()) - fault_tpdo < 0.03


def test_startup_against_a_late_drive(vcan_channel: str, krang: VirtualKrang) -> None:
    krang.left.sdo_delay_s = 0.15  # every answer after the 100 ms timeout
    with KrangDriver(bus(vcan_channel), hil_config(), owns_bus=True) as drv:
        drv.start(timeout_s=60.0)
        assert drv.proto.drives_ready


def test_startup_error_against_a_silent_drive(vcan_channel: str, krang: VirtualKrang) -> None:
    krang.right.silent = True
    drv = KrangDriver(bus(vcan_channel), hil_config(attempts=2), owns_bus=True)
    with pytest.raises(StartupError, match=r"right drive \(node 0x21\) did not start after 2"):
        drv.start(timeout_s=30.0)


def test_driver_against_krang_sim_process(vcan_channel: str) -> None:
    """`krang sim` as a separate process is the peer: the same protocol across processes."""
    import sys

    sim = subprocess.Popen([sys.executable, "-m", "krang_hw.cli", "sim", "--channel",
                            vcan_channel, "--imu-rate", "100", "--duration", "30"],
                           stderr=subprocess.PIPE, text=True)
    try:
        # its ready line comes once it has imported, bound the bus and loaded its kernels
        ready = sim.stderr.readline() if sim.stderr else ""
        assert "virtual Krang on socketcan:" in ready, ready
        with KrangDriver(bus(vcan_channel), hil_config(), owns_bus=True) as drv:
            drv.start(timeout_s=20.0)
            for _ in range(30):
                drv.command(6.0, 6.0)
                time.sleep(0.01)
            w = drv.wheel(Side.LEFT)
            assert w.current == pytest.approx(6.0 / 1.2705, abs=0.05)
            assert drv.last_imu is not None
    finally:
        sim.terminate()
        _, err = sim.communicate(timeout=10)
    assert sim.returncode == 0 and "stopped at t =" in err, err  # SIGTERM: a clean stop


def test_ekf_from_live_frames(vcan_channel: str) -> None:
    """The EKF fed by the running driver's events (EstimatorFeed on on_event), frames with
    kernel timestamps from real SocketCAN: the virtual Krang stands on its stand at 2°; once
    a second of still DMU samples is in, start() gives the pitch to within the accelerometer
    bias (0.003 g ≈ 0.17° per axis, σ), and the updates that follow are accepted."""
    import math

    from estimator.feed import EstimatorFeed
    from estimator.params import DriveTrain, ImuParams, RobotParams

    vk = VirtualKrang(bus(vcan_channel), imu_rate_hz=100.0, owns_bus=True, seed=4,
                      initial_pitch=math.radians(2.0))
    vk.on_stand = True
    feed = EstimatorFeed(RobotParams.reference(), ImuParams.reference(),
                         DriveTrain.reference())
    lock = threading.Lock()  # on_event runs in the driver's I/O thread

    def on_event(ev: object) -> None:
        with lock:
            feed.on_event(ev)  # type: ignore[arg-type]

    vk.start()
    try:
        with KrangDriver(bus(vcan_channel), hil_config(), owns_bus=True,
                         on_event=on_event) as drv:
            drv.start(timeout_s=20.0)
            deadline = time.monotonic() + 10.0
            while time.monotonic() < deadline:
                with lock:
                    if feed.ready:
                        start = feed.start()
                        break
                time.sleep(0.05)
            time.sleep(0.2)  # updates from live frames, still on the stand
            with lock:
                est = feed.estimate()
                counts = dict(feed.counts)
                sensor_counts = feed.ekf.sensor_counts
    finally:
        vk.stop()
    assert est is not None, (counts, feed.init.restarts)
    assert abs(start.state[2] - math.radians(2.0)) < math.radians(0.6), start.state
    assert abs(est.state[0]) < 1e-3 and abs(est.state[3]) < 0.01  # standing still
    assert counts["position_updates"] > 10 and counts["imu_updates"] > 5
    assert counts["late_dropped"] == 0
    assert sum(c["gated"] for c in sensor_counts.values()) == 0, sensor_counts
    assert est.torque_source == "measured"  # nobody commands: the drives' currents (0 A)
