"""The drivers against the virtual Krang on real SocketCAN (vcan0), with outside observers:
candump (can-utils) and a separate raw python-can socket.

Rates are modest for User-Mode Linux: TPDOs every 10 ms per drive (the client configures
Timer 1), DMU at 100 Hz, about 1,000 frames/s in all. Under a slower guest every period,
deadline, sleep and tolerance is stretched by ``hil_scale`` (KRANG_HIL_TIME_SCALE, set by
scripts/with-vcan): the virtual Krang runs its clock that much slower and the driver's
deadlines are that much longer, so each test checks the same timing relation.
"""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from collections.abc import Sequence

import can
import pytest

from krang_hw.amc_codec import parse_current_command
from krang_hw.app.virtual_krang import VirtualKrang
from krang_hw.driver import KrangDriver
from krang_hw.frames import Frame, StartupError
from krang_hw.imu_stream import ImuStreamParams
from krang_hw.protocol import ProtocolConfig, Side
from krang_hw.receive_buffer import enlarge_receive_buffer
from krang_hw.startup import StartupParams
from krang_hw.torque import TorqueLimits, TripReason

pytestmark = pytest.mark.hil

CURRENT_IDS = (0x2E2, 0x2E9)


def hil_config(scale: float, **startup: float) -> ProtocolConfig:
    """The driver's configuration for HIL, its wall-clock deadlines stretched by scale (the
    TPDO period is in the virtual drives' own, already stretched, time)."""
    return ProtocolConfig(
        startup=StartupParams(tpdo_period_ms=10, sdo_timeout_s=0.1 * scale,
                              retry_interval_s=0.1 * scale, **startup),
        drive_timeout_s=0.25 * scale,
        imu=ImuStreamParams(stall_s=0.25 * scale, listen_s=0.2 * scale,
                            toggle_wait_s=0.2 * scale),
        limits=TorqueLimits(watchdog_s=0.05 * scale, zero_repeat_s=0.01 * scale))


def bus(channel: str) -> can.BusABC:
    return can.Bus(interface="socketcan", channel=channel, receive_own_messages=False)


class Observer:
    """A separate raw socket recording every frame (or only ``can_ids``, filtered by the
    kernel) with its kernel timestamp. Its receive buffer is enlarged and drained at close,
    so the frames it had not read yet while the guest held its thread up are recorded too:
    up to the close, none lost. The drain is bounded (DRAIN_S): an observer that cannot
    keep up with the bus fails the test rather than hang it."""

    DRAIN_S = 30.0

    def __init__(self, channel: str, can_ids: Sequence[int] | None = None) -> None:
        filters = None if can_ids is None else [
            {"can_id": i, "can_mask": 0x7FF, "extended": False} for i in can_ids]
        self.bus = can.Bus(interface="socketcan", channel=channel,
                           receive_own_messages=False, can_filters=filters)
        enlarge_receive_buffer(self.bus, 4 << 20)
        self.frames: list[Frame] = []
        self._closed_at: float | None = None
        self.drained = True
        self._th = threading.Thread(target=self._run, daemon=True)
        self._th.start()

    def _run(self) -> None:
        while True:
            m = self.bus.recv(timeout=0.05)
            end = self._closed_at
            if end is not None and (m is None or m.timestamp > end):
                return
            if end is not None and time.time() > end + self.DRAIN_S:
                self.drained = False
                return
            if m is not None:
                self.frames.append(Frame(m.arbitration_id, bytes(m.data), m.timestamp))

    def close(self) -> None:
        self._closed_at = time.time()  # the kernel stamps frames on this clock
        self._th.join()
        self.bus.shutdown()
        if sys.exc_info()[0] is None:  # called from a finally: the test's own error first
            assert self.drained, (f"the observer still had frames of before its close "
                                  f"{self.DRAIN_S:g} s later")


def test_frame_reader_gives_what_python_can_gives_on_vcan(vcan_channel: str) -> None:
    """The receive loops read SocketCAN's socket themselves (krang_hw.frame_reader): on
    vcan0, two sockets see the same frames, one through python-can's recv, one through
    the reader: the same IDs, data and kernel stamps, and the frames no protocol models
    (extended, remote) flagged rather than returned."""
    from krang_hw.frame_reader import NOT_MODELLED, SocketcanReader, frame_reader, from_message

    tx, theirs, ours = bus(vcan_channel), bus(vcan_channel), bus(vcan_channel)
    try:
        read = frame_reader(ours)
        assert isinstance(read, SocketcanReader)
        sent = [can.Message(arbitration_id=0x2E3 + (i % 9), data=bytes([i % 256] * (i % 9)),
                            is_extended_id=False) for i in range(200)]  # < 278 a buffer holds
        sent.insert(60, can.Message(arbitration_id=0x18FF0001, data=b"\x01",
                                     is_extended_id=True))
        sent.insert(150, can.Message(arbitration_id=0x2E2, is_remote_frame=True, dlc=0,
                                     is_extended_id=False))
        for m in sent:
            tx.send(m)
        a = [from_message(theirs.recv(timeout=1.0)) for _ in sent]
        b = [read(1.0) for _ in sent]
        assert [None if f is NOT_MODELLED else f for f in b] == a
        assert sum(f is NOT_MODELLED for f in b) == 2
        assert read(0.01) is None
    finally:
        for x in (tx, theirs, ours):
            x.shutdown()


@pytest.fixture
def krang(vcan_channel: str, hil_scale: float):
    vk = VirtualKrang(bus(vcan_channel), imu_rate_hz=100.0, owns_bus=True,
                      time_scale=hil_scale).start()
    yield vk
    vk.stop()


def test_start_read_and_command(vcan_channel: str, krang: VirtualKrang,
                                hil_scale: float) -> None:
    s = hil_scale
    with KrangDriver(bus(vcan_channel), hil_config(s), owns_bus=True) as drv:
        drv.start(timeout_s=20.0 * s)
        time.sleep(0.3 * s)
        left, right = drv.wheel(Side.LEFT), drv.wheel(Side.RIGHT)
        assert left.state == right.state == "operation enabled"
        assert left.age_s is not None and left.age_s < 0.1 * s
        assert drv.last_imu is not None
        # at rest the accelerometer sees +1 g, tilted by q_imu = κ about the mounting
        ax, ay, az = drv.last_imu.accel
        assert (ax * ax + ay * ay + az * az) ** 0.5 == pytest.approx(9.81, abs=0.2)
        for _ in range(20):
            drv.command(12.705, 12.705)  # 10 A per wheel
            time.sleep(0.01 * s)
        assert krang.left.current == pytest.approx(10.0, abs=0.01)
        assert krang.right.current == pytest.approx(10.0, abs=0.01)
        assert krang.right.command_counts < 0  # mirrored on the bus
        for _ in range(5):  # keep commanding: 50 ms of silence would trip the watchdog
            drv.command(12.705, 12.705)
            time.sleep(0.01 * s)
        assert drv.wheel(Side.LEFT).current == pytest.approx(10.0, abs=0.05)
        pos = drv.wheel(Side.LEFT).position
        assert pos is not None and pos > 0  # the wheels turned forward relative to the body
    c = drv.counters()
    print("COUNTERS", c)
    assert c["frames"]["malformed"] == 0 and c["io"]["tx_errors"] == 0


def test_watchdog_zeroes_current_seen_by_candump(vcan_channel: str, krang: VirtualKrang,
                                                  hil_scale: float) -> None:
    s = hil_scale
    cfg = hil_config(s)
    with KrangDriver(bus(vcan_channel), cfg, owns_bus=True) as drv:
        drv.start(timeout_s=20.0 * s)
        dump = subprocess.Popen(["candump", "-L", f"{vcan_channel},2E2:7FF,2E9:7FF"],
                                stdout=subprocess.PIPE, text=True)
        time.sleep(0.3 * s)
        for _ in range(30):
            drv.command(20.0, -20.0)
            time.sleep(0.01 * s)
        time.sleep(0.4 * s)  # the controller went silent
        dump.terminate()
        out, _ = dump.communicate(timeout=5 * s)
        assert drv.proto.torque.counts["watchdog_trips"] == 1
        late, gap = drv.proto.torque.watchdog_late_s, drv.proto.torque.watchdog_poll_gap_s
        sent = drv.watchdog_sent_late_s
        assert late is not None and gap is not None and sent is not None
    frames = []
    for line in out.splitlines():
        stamp, _, frame = line.split()
        cid, data = frame.split("#")
        frames.append((float(stamp.strip("()")), int(cid, 16), bytes.fromhex(data)))
    nonzero = [f for f in frames if parse_current_command(Frame(f[1], f[2]))[1] != 0]
    t_last = max(f[0] for f in nonzero)
    first_zero = {cid: min(f[0] for f in frames if f[1] == cid and f[0] > t_last)
                  for cid in CURRENT_IDS}
    deadline = cfg.limits.watchdog_s
    latency = {cid: t - (t_last + deadline) for cid, t in first_zero.items()}
    print(f"\nwatchdog: zero current {latency[0x2E2] * 1e3:.1f} ms (left), "
          f"{latency[0x2E9] * 1e3:.1f} ms (right) after the {deadline * 1e3:.0f} ms deadline, "
          f"the poll {late * 1e3:.1f} ms late, sent {sent * 1e3:.1f} ms late")
    # the trip came at the first poll past the deadline (its lateness within the gap from
    # the poll before: the host's scheduling), and the zero frames were on the bus before
    # their send returned (candump's stamps and the driver's clock: a few µs apart)
    assert 0.0 <= late <= gap and late <= sent, (late, gap, sent)
    for cid in CURRENT_IDS:
        assert -0.002 * s <= latency[cid] <= sent + 0.001, (latency, sent)
    assert krang.left.current == 0.0 and krang.right.current == 0.0


def test_drive_fault_zeroes_both_motors(vcan_channel: str, krang: VirtualKrang,
                                       hil_scale: float) -> None:
    s = hil_scale
    obs = Observer(vcan_channel, (*CURRENT_IDS, 0x2E3, 0x2E4, 0x2E5, 0x2E6))
    try:
        with KrangDriver(bus(vcan_channel), hil_config(s), owns_bus=True) as drv:
            drv.start(timeout_s=20.0 * s)
            stop = threading.Event()

            def controller() -> None:
                while not stop.is_set():
                    drv.command(15.0, 15.0)
                    time.sleep(0.01 * s)

            th = threading.Thread(target=controller, daemon=True)
            th.start()
            time.sleep(0.3 * s)
            assert krang.right.current > 10.0
            t_fault = time.time()
            krang.left.fault()
            time.sleep(0.3 * s)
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
    assert max(first.values()) - fault_tpdo < 0.03 * s


def test_startup_against_a_late_drive(vcan_channel: str, krang: VirtualKrang,
                                      hil_scale: float) -> None:
    krang.left.sdo_delay_s = 0.15  # every answer after the 100 ms timeout (both stretched)
    with KrangDriver(bus(vcan_channel), hil_config(hil_scale), owns_bus=True) as drv:
        drv.start(timeout_s=60.0 * hil_scale)
        assert drv.proto.drives_ready


def test_startup_error_against_a_silent_drive(vcan_channel: str, krang: VirtualKrang,
                                              hil_scale: float) -> None:
    krang.right.silent = True
    drv = KrangDriver(bus(vcan_channel), hil_config(hil_scale, attempts=2), owns_bus=True)
    with pytest.raises(StartupError, match=r"right drive \(node 0x21\) did not start after 2"):
        drv.start(timeout_s=30.0 * hil_scale)


def test_driver_against_krang_sim_process(vcan_channel: str, hil_scale: float) -> None:
    """`krang sim` as a separate process is the peer: the same protocol across processes."""
    import sys

    s = hil_scale
    sim = subprocess.Popen([sys.executable, "-m", "krang_hw.cli", "sim", "--channel",
                            vcan_channel, "--imu-rate", "100", "--duration", f"{30 * s:g}",
                            "--time-scale", f"{s:g}"],
                           stderr=subprocess.PIPE, text=True)
    try:
        # its ready line comes once it has imported, bound the bus and loaded its kernels
        ready = sim.stderr.readline() if sim.stderr else ""
        assert "virtual Krang on socketcan:" in ready, ready
        with KrangDriver(bus(vcan_channel), hil_config(s), owns_bus=True) as drv:
            drv.start(timeout_s=20.0 * s)
            for _ in range(30):
                drv.command(6.0, 6.0)
                time.sleep(0.01 * s)
            w = drv.wheel(Side.LEFT)
            assert w.current == pytest.approx(6.0 / 1.2705, abs=0.05)
            assert drv.last_imu is not None
    finally:
        sim.terminate()
        _, err = sim.communicate(timeout=10 * s)
    assert sim.returncode == 0 and "stopped at t =" in err, err  # SIGTERM: a clean stop


def test_ekf_from_live_frames(vcan_channel: str, hil_scale: float) -> None:
    """The EKF fed by the running driver's events (EstimatorFeed on on_event), frames with
    kernel timestamps from real SocketCAN: the virtual Krang stands on its stand at 2°; once
    a second of still DMU samples is in, start() gives the pitch to within the accelerometer
    bias (0.003 g ≈ 0.17° per axis, σ), and the updates that follow are accepted. Under a
    stretched clock the feed gets the frames' kernel timestamps mapped back onto the virtual
    Krang's time (offsets divided by the scale), so the EKF's physics stays real time."""
    import dataclasses
    import math

    from estimator.params import DriveTrain, ImuParams, RobotParams
    from krang_hw.app.feed import EstimatorFeed

    s = hil_scale
    vk = VirtualKrang(bus(vcan_channel), imu_rate_hz=100.0, owns_bus=True, seed=4,
                      initial_pitch=math.radians(2.0), time_scale=s)
    vk.on_stand = True
    feed = EstimatorFeed(RobotParams.reference(), ImuParams.reference(),
                         DriveTrain.reference())
    lock = threading.Lock()  # on_event runs in the driver's I/O thread
    t0: list[float] = []

    def on_event(ev: object) -> None:
        t = getattr(ev, "t", None)
        if s != 1.0 and t is not None:
            if not t0:
                t0.append(t)
            ev = dataclasses.replace(ev, t=t0[0] + (t - t0[0]) / s)  # type: ignore[type-var]
        with lock:
            feed.on_event(ev)  # type: ignore[arg-type]

    vk.start()
    try:
        with KrangDriver(bus(vcan_channel), hil_config(s), owns_bus=True,
                         on_event=on_event) as drv:
            drv.start(timeout_s=20.0 * s)
            deadline = time.monotonic() + 10.0 * s
            while time.monotonic() < deadline:
                with lock:
                    if feed.ready:
                        start = feed.start()
                        break
                time.sleep(0.05 * s)
            time.sleep(0.2 * s)  # updates from live frames, still on the stand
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
