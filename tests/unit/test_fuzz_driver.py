"""Fuzz the running driver (I/O thread, python-can) in-process on python-can's virtual bus:
100,000 random frames from a third node while the virtual Krang streams and a controller
commands torque. No exception escapes the I/O thread, the driver received every frame on
the bus (nothing dropped), its counters account for each, and no current command on the
bus exceeds the limits."""

from __future__ import annotations

import random
import threading
import time

import can

from krang_hw.amc_codec import parse_current_command
from krang_hw.app.virtual_krang import VirtualKrang
from krang_hw.driver import KrangDriver
from krang_hw.frames import Frame
from krang_hw.protocol import ProtocolConfig
from krang_hw.scaling import DriveScaling
from krang_hw.startup import StartupParams
from krang_hw.torque import TorqueLimits

OUR_IDS = [0x000, 0x090, 0x040, 0x050, *range(0x2E0, 0x2EE), 0x5A0, 0x5A1, 0x620, 0x621]


def test_fuzz_running_driver() -> None:
    ch = f"fuzz-{random.random()}"
    mk = lambda: can.Bus(interface="virtual", channel=ch, receive_own_messages=False)  # noqa: E731
    limits = TorqueLimits(max_wheel_torque_nm=40.0, max_current_a=25.0)
    vk = VirtualKrang(mk(), time_scale=1.0, imu_rate_hz=200.0, owns_bus=True).start()
    fuzzer = mk()
    sent: list[Frame] = []  # what the driver put on the bus (its tx tap)
    cfg = ProtocolConfig(limits=limits, startup=StartupParams(tpdo_period_ms=5))
    drv = KrangDriver(mk(), cfg, owns_bus=True,
                      on_frame=lambda f, d: sent.append(f) if d == "tx" else None)
    try:
        drv.start(timeout_s=10.0)
        stop = threading.Event()
        rng = random.Random(99)

        def controller() -> None:
            while not stop.is_set():
                tau = rng.choice([rng.uniform(-300, 300), float("nan"), 1e9])
                drv.command(tau, -tau)
                if drv.proto.torque is not None and drv.proto.torque.latched:
                    with drv._lock:
                        drv.proto.torque.clear()
                time.sleep(0.001)

        th = threading.Thread(target=controller, daemon=True)
        th.start()
        n = 100_000
        frng = random.Random(7)
        for i in range(n):
            cid = frng.choice(OUR_IDS) if frng.random() < 0.6 else frng.randrange(0x800)
            fuzzer.send(can.Message(arbitration_id=cid, data=frng.randbytes(frng.randrange(9)),
                                    is_extended_id=False))
            if i % 2000 == 0:
                time.sleep(0.001)  # let the I/O thread breathe, as a real bus would
        time.sleep(0.5)
        stop.set()
        th.join()
        vk.stop()
        deadline = time.monotonic() + 30.0  # drain: the I/O thread may lag behind a burst
        while drv.io["rx"] < n + vk.counters["tx"] and time.monotonic() < deadline:
            time.sleep(0.05)
        assert drv.error is None and drv._thread is not None and drv._thread.is_alive()
        c = drv.counters()
        frames, io = c["frames"], c["io"]
        assert sum(frames.values()) == drv.proto.frames_total == io["rx"]
        # everyone else's frames: the fuzzer's and the virtual Krang's, none dropped
        assert io["rx"] == n + vk.counters["tx"]
        assert frames["malformed"] > 1000 and c["torque"]["accepted"] > 100
    finally:
        drv.close()
    fuzzer.shutdown()
    lsb = DriveScaling(600, 20000.0, 1).current_command.factor
    currents = [abs(parse_current_command(f)[1]) * lsb for f in sent
                if f.can_id in (0x2E2, 0x2E9)]
    assert len(currents) > 200
    assert max(currents) <= limits.max_current_a + lsb
