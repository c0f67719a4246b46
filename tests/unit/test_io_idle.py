"""Work beside the CAN I/O thread waits for its pauses: ``KrangDriver.on_idle`` is called
when the thread's socket is empty (never between frames already queued), the MCAP writer
drains after it (``McapLog.idle``), and the virtual Krang sends each step's frames in the
bus's arbitration order (lowest ID first), so that the DMU's pair, which makes the state,
is not read behind the drives' TPDOs."""

from __future__ import annotations

import threading
import time
from pathlib import Path

from krang_hw.app.mcap_log import McapLog
from krang_hw.app.realtime import PauseSignal
from krang_hw.app.virtual_krang import VirtualKrang
from krang_hw.driver import KrangDriver
from krang_hw.frames import Frame
from krang_hw.imu_stream import ImuStreamParams
from krang_hw.pair_bus import bus_pair
from krang_hw.protocol import ProtocolConfig
from krang_hw.torque import TorqueLimits


def _wait(cond, timeout_s: float = 5.0) -> bool:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.001)
    return True


def _loop_only(drv: KrangDriver) -> threading.Thread:
    """The driver's I/O loop without a start-up (no drives here): frames of IDs it does
    not know are only counted."""
    th = threading.Thread(target=drv._run, daemon=True)
    th.start()
    return th


def test_on_idle_comes_when_the_socket_is_empty_not_between_queued_frames() -> None:
    a, b = bus_pair("idle")
    drv = KrangDriver(b, ProtocolConfig(), owns_bus=True)
    seen: list[int] = []
    release = threading.Event()

    def on_idle() -> None:
        seen.append(drv.io["rx"])
        if len(seen) == 1:
            release.wait(5.0)  # the thread held in its first pause while 50 frames queue

    drv.on_idle = on_idle
    th = _loop_only(drv)
    try:
        assert _wait(lambda: len(seen) == 1)
        for i in range(50):
            a.send_frame(0x123, bytes([i]), time.time())
        release.set()
        assert _wait(lambda: len(seen) >= 2)
        assert seen[:2] == [0, 50]  # all 50 taken before the next pause
    finally:
        drv._stop.set()
        th.join(2.0)
        a.shutdown()
        b.shutdown()


def test_a_failing_on_idle_is_counted_and_the_loop_goes_on() -> None:
    a, b = bus_pair("idle-fail")
    drv = KrangDriver(b, ProtocolConfig(), owns_bus=True)

    def on_idle() -> None:
        raise RuntimeError("boom")

    drv.on_idle = on_idle
    th = _loop_only(drv)
    try:
        for i in range(5):
            a.send_frame(0x123, bytes([i]), time.time())
            time.sleep(0.005)
        assert _wait(lambda: drv.io["rx"] == 5)
        assert drv.io["callback_errors"] >= 5 and th.is_alive()
    finally:
        drv._stop.set()
        th.join(2.0)
        a.shutdown()
        b.shutdown()


def test_a_paced_log_drains_on_idle_and_without_it_too(tmp_path: Path) -> None:
    log = McapLog(tmp_path, flush_s=0.05).start()
    try:
        log.idle()  # from now on drains wait for idle calls
        log.write("health", 1_000, {"n": 1})
        assert _wait(lambda: log.counts["written"] == 1)
        for _ in range(200):  # idle calls keep coming: drains follow them
            log.write("health", 2_000, {"n": 2})
            log.idle()
            time.sleep(0.0005)
        assert _wait(lambda: log.counts["written"] == 201)
        log.write("health", 3_000, {"n": 3})  # no idle call any more: written all the same
        assert _wait(lambda: log.counts["written"] == 202)
    finally:
        log.close()
    assert log.counts["dropped_full"] == 0 and log.error is None


def test_a_pause_signal_ends_an_armed_wait_and_keeps_no_set_from_before() -> None:
    sig = PauseSignal()
    sig.set()  # nobody waits: not kept (an Event would be)
    t0 = time.monotonic()
    assert not sig.wait(0.05)
    assert time.monotonic() - t0 >= 0.04
    got: list[bool] = []
    th = threading.Thread(target=lambda: got.append(sig.wait(5.0)))
    th.start()
    deadline = time.monotonic() + 5.0
    while not sig._armed and time.monotonic() < deadline:  # the waiter is armed
        time.sleep(0.001)
    t0 = time.monotonic()
    sig.set()
    th.join(5.0)
    assert got == [True] and time.monotonic() - t0 < 1.0
    th = threading.Thread(target=lambda: got.append(sig.wait(5.0)))
    th.start()
    while not sig._armed and time.monotonic() < deadline + 5.0:
        time.sleep(0.001)
    sig.wake()  # closing: ends the wait
    th.join(5.0)
    assert got == [True, True]


def test_the_virtual_krang_sends_a_steps_frames_lowest_id_first() -> None:
    a, b = bus_pair("order")
    vk = VirtualKrang(a, owns_bus=True).start()
    cfg = ProtocolConfig(drive_timeout_s=0.5, imu=ImuStreamParams(stall_s=0.5),
                         limits=TorqueLimits(watchdog_s=0.5))
    rx: list[Frame] = []
    drv = KrangDriver(b, cfg, owns_bus=True,
                      on_frame=lambda f, d: rx.append(f) if d == "rx" else None)
    try:
        drv.start(timeout_s=10.0)
        n0 = len(rx)
        assert _wait(lambda: len(rx) > n0 + 700)  # about 0.1 s of feedback and DMU
        steps: dict[float, list[int]] = {}
        for f in rx[n0:]:
            steps.setdefault(f.timestamp, []).append(f.can_id)  # one stamp per step
        full = [ids for ids in steps.values() if len(ids) >= 4]
        assert len(full) > 50
        assert all(ids == sorted(ids) for ids in full)
        assert all(ids[0] < 0x100 for ids in full if any(i < 0x100 for i in ids))  # the DMU
    finally:
        drv.close()
        vk.stop()
