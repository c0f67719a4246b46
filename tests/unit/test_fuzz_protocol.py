"""Fuzz: 100,000 random frames (random IDs with ours over-represented, DLC 0-8, random
bytes) into a running protocol between real traffic and torque commands. Nothing escapes,
the counters account for every frame, and no current frame ever exceeds the limits."""

from __future__ import annotations

import random

from krang_hw.amc_codec import parse_current_command
from krang_hw.frames import Frame
from krang_hw.protocol import ProtocolConfig
from krang_hw.torque import TorqueLimits
from tests.unit.harness import PureBus

OUR_IDS = [0x000, 0x090, 0x040, 0x050, *range(0x2E0, 0x2EE), 0x5A0, 0x5A1, 0x620, 0x621,
           0x1A0, 0x1A1, 0x7A0]


def test_fuzz_100k_frames() -> None:
    limits = TorqueLimits(max_wheel_torque_nm=50.0, max_current_a=30.0)
    bus = PureBus(ProtocolConfig(limits=limits))
    bus.start()
    for _ in range(300):
        bus.step()
    assert bus.proto.drives_ready
    rng = random.Random(1234)
    sent_before = sum(bus.proto.frames.values())
    fed = 0
    current_ids = {0x2E2, 0x2E9}
    lsb = bus.proto.torque.left.current_command.factor
    worst = 0.0
    n_total = 100_000
    while fed < n_total:
        for _ in range(50):
            cid = rng.choice(OUR_IDS) if rng.random() < 0.6 else rng.randrange(0x800)
            data = rng.randbytes(rng.randrange(9))
            _events, out = bus.proto.receive(Frame(cid, data, bus.now), bus.now)
            bus.send(out)
            fed += 1
        tau = rng.choice([rng.uniform(-500, 500), float("nan"), float("inf"), 1e300])
        bus.send(bus.proto.command_torque(tau, -tau, bus.now))
        bus.step()
        if bus.proto.torque.latched and rng.random() < 0.2:
            bus.proto.torque.clear()  # an operator clearing faults keeps the path busy
    for f in bus.wire:
        if f.can_id in current_ids:
            _cw, counts = parse_current_command(f)
            worst = max(worst, abs(counts) * lsb)
    counted = sum(bus.proto.frames.values()) - sent_before
    real = counted - fed  # frames of the real traffic during the run
    assert real >= 0
    assert sum(bus.proto.frames.values()) == bus.proto.frames_total
    assert worst <= limits.max_current_a + lsb
    assert bus.proto.torque.counts["accepted"] > 100  # commands really went through
    assert bus.proto.frames["malformed"] > 1000
    assert bus.proto.frames["unknown_in_range"] > 100
