"""The EKF driven by the protocol's events (krang_hw.app.feed): the reference robot balances in
closed loop over the real frame protocol, every byte between the LQR + EKF and the virtual
Krang (drives and DMU) going through KrangProtocol, on a simulated clock."""

from __future__ import annotations

import math

import can
import numpy as np
import pytest

from estimator.model import WipModel
from estimator.params import DriveTrain, ImuParams, RobotParams
from krang_hw.app.feed import EstimatorFeed
from krang_hw.app.virtual_krang import VirtualKrang
from krang_hw.frames import Frame
from krang_hw.protocol import KrangProtocol, ProtocolConfig
from krang_hw.sim.control import LqrController, Reference

ROBOT, IMU, DRIVE = RobotParams.reference(), ImuParams.reference(), DriveTrain.reference()


def run(seconds: float, push_at: float | None = None) -> tuple[EstimatorFeed, list, VirtualKrang]:
    """Start-up, 1 s on the stand (the plant held still), then balancing for ``seconds``."""
    bus = can.Bus(interface="virtual", channel="feed-test", receive_own_messages=False)
    vk = VirtualKrang(bus, seed=3, initial_pitch=math.radians(1.0))
    proto = KrangProtocol(ProtocolConfig())
    feed = EstimatorFeed(ROBOT, IMU, DRIVE)
    ctrl = LqrController(WipModel(ROBOT), DRIVE)
    vk.on_stand = True  # until the estimator has its standing data

    def deliver(frames: list[Frame]) -> None:
        for f in frames:
            vk._handle(f)

    deliver(proto.start(vk.t))
    log = []
    t_balance = None
    while True:
        rx = vk.step()
        now = vk.t
        for f in rx:
            events, out = proto.receive(Frame(f.can_id, f.data, now), now)
            for ev in events:
                feed.on_event(ev)
            deliver(out)
        events, out = proto.poll(now)
        for ev in events:
            feed.on_event(ev)
        deliver(out)
        if not feed.initialized:
            if not feed.ready:
                continue
            feed.start(now)  # the robot leaves its stand
            vk.on_stand = False
        if t_balance is None:
            t_balance = now
        est = feed.estimate()
        assert est is not None
        tau = ctrl.torques(est.state, Reference())
        feed.command(now, float(tau[0]), float(tau[1]))
        deliver(proto.command_torque(float(tau[0]), float(tau[1]), now))
        log.append((now, vk.plant.reduced_state(), est.state.copy()))
        if now - t_balance >= seconds:
            break
    bus.shutdown()
    return feed, log, vk


def test_balances_over_the_frame_protocol_with_the_ekf_from_events() -> None:
    feed, log, _ = run(3.0)
    truth = np.array([r[1] for r in log])
    est = np.array([r[2] for r in log])
    assert np.abs(truth[:, 2]).max() < math.radians(3.0)  # it balanced
    err = est - truth
    rmse_phi = math.degrees(math.sqrt(np.mean(err[:, 2] ** 2)))
    assert rmse_phi < 0.1, rmse_phi
    assert abs(err[-1, 0]) < 0.005  # x from the encoders, relative to the start-up zero
    c = feed.counts
    assert c["imu_updates"] > 2900 and c["position_updates"] > 5800
    assert c["late_dropped"] == 0
    gated = sum(v["gated"] for v in feed.ekf.sensor_counts.values())
    assert gated == 0
    assert feed.estimate().torque_source == "commanded"


def test_same_events_same_estimates() -> None:
    """Replay's premise: the estimator reads no clock, so the same events give bit-identical
    estimates."""
    _, a, _ = run(0.3)
    _, b, _ = run(0.3)
    assert len(a) == len(b)
    for (ta, _, ea), (tb, _, eb) in zip(a, b, strict=True):
        assert ta == tb
        np.testing.assert_array_equal(ea, eb)


def test_measured_currents_take_over_without_commands() -> None:
    """With no commands (another process drives the motors, or a log without /cmd/torque),
    the drives' current feedback is the EKF's torque input."""
    feed = EstimatorFeed(ROBOT, IMU, DRIVE, command_timeout_s=0.1)
    from krang_hw.amc_codec import Pdo
    from krang_hw.imu_stream import ImuSample
    from krang_hw.protocol import Side, WheelFeedback

    g = (0.0, 0.0, 0.0)
    f = tuple(float(v) for v in feed.init.imu.x_axis)  # any fixed specific force
    for k in range(1200):
        t = k * 1e-3
        for side in (Side.LEFT, Side.RIGHT):
            feed.on_event(WheelFeedback(side, Pdo.POSITION, t, 0.0, 0x637))
        feed.on_event(ImuSample(t, k, g, (9.81 * f[0], 9.81 * f[1], 9.81 * f[2]), 0, 0))
    assert feed.ready and not feed.initialized  # standing data, but still on the stand
    feed.start()
    # dated the frame time minus the IMU latency
    assert feed.initialized and feed.ekf.t == pytest.approx(1.199 - feed.ekf.tuning.imu_latency_s)
    t = 1.5  # 0.3 s after the last sample, and no command ever
    feed.on_event(WheelFeedback(Side.LEFT, Pdo.CURRENT, t, 2.0, 0x637))
    feed.on_event(WheelFeedback(Side.RIGHT, Pdo.CURRENT, t, -2.0, 0x637))
    k = DRIVE.wheel_torque_per_amp()
    np.testing.assert_allclose(feed.ekf.tau_latest, [2.0 * k, -2.0 * k])
    assert feed.estimate().torque_source == "measured"


def test_start_needs_the_standing_data() -> None:
    feed = EstimatorFeed(ROBOT, IMU, DRIVE)
    with pytest.raises(RuntimeError, match=r"standing data incomplete \(need 1\.0 s"):
        feed.start(0.0)
