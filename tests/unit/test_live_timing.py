"""The live virtual Krang's frame timing (``BusTiming`` from [sim]): positions trail their frames by
what a real bus gives them (ready time, then the wait behind the step's other frames by
CAN-ID priority), so the daemon sees what it sees on the robot."""

from __future__ import annotations

import math

import can
import numpy as np

from krang_hw.app.config import KrangConfig
from krang_hw.app.virtual_krang import VirtualKrang
from krang_hw.bus_timing import BusTiming
from krang_hw.frames import Frame
from krang_hw.protocol import KrangProtocol, ProtocolConfig, Side, WheelFeedback
from krang_hw.sim.plant import IX


def _run(timing: BusTiming | None, steps: int = 400) -> tuple[VirtualKrang, list, list]:
    bus = can.Bus(interface="virtual", channel=f"live-timing-{id(timing)}")
    vk = VirtualKrang(bus, seed=2, frame_timing=timing)
    proto = KrangProtocol(ProtocolConfig())
    for f in proto.start(vk.t):
        vk._handle(f)
    while not proto.drives_ready:
        for f in vk.step():
            for g in proto.receive(Frame(f.can_id, f.data, vk.t), vk.t)[1]:
                vk._handle(g)
        for g in proto.poll(vk.t)[1]:
            vk._handle(g)
    got, truth = [], []
    for _ in range(steps):
        # a constant current: the wheels spin up relative to the body
        for f in proto.command_torque(4.0, 4.0, vk.t):
            vk._handle(f)
        frames = vk.step()
        ang = np.array(vk.plant.wheel_angles_rel_body()) - np.array(vk._enc0)
        rates = vk.plant.model.wheel_rates(*(float(v) for v in vk.plant.state[IX.XD:]))
        for f in frames:
            for ev in proto.receive(Frame(f.can_id, f.data, vk.t), vk.t)[0]:
                if isinstance(ev, WheelFeedback) and ev.value is not None and ev.pdo.name \
                        == "POSITION":
                    k = 0 if ev.side == Side.LEFT else 1
                    got.append((k, ev.value))
                    truth.append((k, float(ang[k]), float(rates[k])))
    bus.shutdown()
    return vk, got, truth


def _on() -> BusTiming:
    cfg = KrangConfig.loads("[sim]\nframe_timing = true\n")
    timing = cfg.live_timing()
    assert timing is not None and KrangConfig.default().live_timing() is None  # off by default
    return timing


def test_positions_trail_by_the_queued_delay() -> None:
    vk, got, truth = _run(_on())
    d = vk.position_delay_s
    # ready 0.15 / 0.3 ms, then behind the DMU pair, the commands and the left drive's
    # frames: 0.2-0.6 ms once queued, the right drive later than the left
    assert 1.5e-4 < d[0] < d[1] < 8e-4, d
    lag = []
    for (k, v), (_, ang, rate) in zip(got[-200:], truth[-200:], strict=True):
        if abs(rate) > 1.0:
            lag.append(((ang - v) / rate, k))
    assert len(lag) > 50
    for k in (0, 1):
        lk = np.array([x for x, s in lag if s == k])
        # the reported angle is the one of the delay earlier, up to the encoder's counts
        assert abs(np.median(lk) - d[k]) < 1e-4, (np.median(lk), d[k])


def test_without_timing_positions_are_the_step_s() -> None:
    _, got, truth = _run(None, steps=200)
    err = [abs(v - ang) for (_, v), (_, ang, _) in zip(got, truth, strict=True)]
    # the encoder's counts: 2π / (4000 · 4 · 15) at most
    assert max(err) <= 2 * math.pi / 60000 + 1e-12
