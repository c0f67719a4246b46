"""The I/O driver's lifecycle on python-can's virtual bus: start-up, and zero current plus
the Shutdown controlword on close, on an exception and on SIGTERM."""

from __future__ import annotations

import os
import random
import signal
import time

import can
import pytest

from krang_hw.amc_codec import Pdo, parse_current_command, pdo_id
from krang_hw.app.virtual_krang import VirtualKrang
from krang_hw.driver import KrangDriver
from krang_hw.frames import Frame
from krang_hw.imu_stream import ImuStreamParams
from krang_hw.protocol import ProtocolConfig
from krang_hw.startup import StartupParams
from krang_hw.torque import TorqueLimits


def _pair():
    ch = f"life-{random.random()}"
    vk = VirtualKrang(can.Bus(interface="virtual", channel=ch), imu_rate_hz=200.0,
                      owns_bus=True).start()
    # liveness deadlines relaxed: this test is about shutdown, not about a loaded machine
    cfg = ProtocolConfig(drive_timeout_s=0.5, imu=ImuStreamParams(stall_s=0.5),
                         limits=TorqueLimits(watchdog_s=0.5))
    drv = KrangDriver(can.Bus(interface="virtual", channel=ch), cfg, owns_bus=True)
    drv.start(timeout_s=10.0)
    return vk, drv


def _drive(drv: KrangDriver, n: int = 20) -> None:
    for _ in range(n):
        drv.command(10.0, 10.0)
        time.sleep(0.002)


def _assert_shut_down(vk: VirtualKrang) -> None:
    time.sleep(0.05)
    assert vk.left.current == 0.0 and vk.right.current == 0.0
    assert vk.left.state.value == "ready to switch on" == vk.right.state.value
    vk.stop()


def test_exception_inside_the_context_shuts_down() -> None:
    vk, drv = _pair()
    with pytest.raises(RuntimeError, match="controller bug"), drv:
        _drive(drv)
        assert vk.left.current > 5.0
        raise RuntimeError("controller bug")
    _assert_shut_down(vk)
    drv.command(10.0, 10.0)  # after close: a no-op, nothing moves
    assert vk.left.current == 0.0


def test_sigterm_shuts_down() -> None:
    vk, drv = _pair()
    drv.install_signal_handlers()
    _drive(drv)
    assert vk.right.current > 5.0
    with pytest.raises(SystemExit) as exc:
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.5)  # the handler runs here
    assert exc.value.code == 128 + signal.SIGTERM
    _assert_shut_down(vk)
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # previous handler restored


@pytest.mark.parametrize("allowed", [True, False])
def test_the_io_thread_asks_for_sched_fifo_and_runs_on_if_refused(
        monkeypatch: pytest.MonkeyPatch, allowed: bool) -> None:
    calls = []

    def fake(pid: int, policy: int, param: os.sched_param) -> None:
        calls.append((pid, policy, param.sched_priority))
        if not allowed:
            raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", fake)
    ch = f"rt-{random.random()}"
    vk = VirtualKrang(can.Bus(interface="virtual", channel=ch), imu_rate_hz=200.0,
                      owns_bus=True).start()
    cfg = ProtocolConfig(drive_timeout_s=0.5, imu=ImuStreamParams(stall_s=0.5),
                         limits=TorqueLimits(watchdog_s=0.5))
    drv = KrangDriver(can.Bus(interface="virtual", channel=ch), cfg, owns_bus=True,
                      rt_priority=40)
    with drv:
        drv.start(timeout_s=10.0)  # refused or not, the drives come up
        _drive(drv)
        assert vk.left.current > 5.0
    _assert_shut_down(vk)
    assert calls == [(0, os.SCHED_FIFO, 40)]  # this thread (pid 0), once
    if allowed:
        assert drv.rt_status == "SCHED_FIFO 40"
    else:
        assert drv.rt_status.startswith("normal: SCHED_FIFO 40 refused")
        assert "CAP_SYS_NICE" in drv.rt_status  # what to do about it


def test_a_stall_of_the_io_thread_is_not_taken_for_a_lost_imu() -> None:
    """The I/O thread held up for 3 × the DMU's stall time while the DMU kept sending: the
    frames queued meanwhile are taken before the timers judge liveness (driver
    BACKLOG_LAG_S), so neither the IMU nor a drive counts as lost and nothing trips."""
    ch = f"stall-{random.random()}"
    # the DMU at 100 Hz and TPDOs every 10 ms (as in the HIL tests), timeouts of 0.2 s,
    # not the DMU's real 50 ms at 7,000 frames/s: the virtual Krang's Python thread is in
    # this process, and on a loaded 2-core host, starved by the 4,000 frames the I/O
    # thread drained after its stall, it once went silent for longer than that (a real
    # lost IMU)
    vk = VirtualKrang(can.Bus(interface="virtual", channel=ch), imu_rate_hz=100.0,
                      owns_bus=True).start()
    cfg = ProtocolConfig(startup=StartupParams(tpdo_period_ms=10), drive_timeout_s=0.2,
                         imu=ImuStreamParams(stall_s=0.2), limits=TorqueLimits(watchdog_s=0.5))
    stall = {"armed": False}

    def on_frame(frame: object, direction: str) -> None:
        if stall["armed"] and direction == "rx":
            stall["armed"] = False
            time.sleep(0.6)  # the thread held up; the virtual bus keeps the frames

    drv = KrangDriver(can.Bus(interface="virtual", channel=ch), cfg, owns_bus=True,
                      on_frame=on_frame)
    with drv:
        drv.start(timeout_s=10.0)
        time.sleep(0.2)
        stall["armed"] = True
        time.sleep(1.5)
        assert not stall["armed"]  # it stalled
        assert drv.proto.torque is not None and drv.proto.torque.tripped is None
        assert drv.proto.imu.state.value == "streaming"
        assert not any(d.lost for d in drv.proto.drives.values())
    vk.stop()


def test_a_trip_held_up_by_the_io_thread_is_reported_as_late_as_it_reached_the_bus() -> None:
    """The watchdog trips on time, but the I/O thread is held up 100 ms between its two zero
    frames (here in the tap of the left one; on a host, its scheduling or the GIL): the
    right drive's zero reaches the bus that much late, past ``watchdog_late_s`` (the poll's
    lateness) but before ``watchdog_sent_late_s`` (the deadline to the send's return)."""
    ch = f"late-{random.random()}"
    vk = VirtualKrang(can.Bus(interface="virtual", channel=ch), imu_rate_hz=200.0,
                      owns_bus=True).start()
    cfg = ProtocolConfig(drive_timeout_s=0.5, imu=ImuStreamParams(stall_s=0.5),
                         limits=TorqueLimits(watchdog_s=0.2))
    left_id = pdo_id(cfg.left_node, Pdo.CURRENT_COMMAND)
    right_id = pdo_id(cfg.right_node, Pdo.CURRENT_COMMAND)
    seen = can.Bus(interface="virtual", channel=ch)
    stall = {"armed": False, "done": False}
    drv: KrangDriver

    def on_frame(frame: Frame, direction: str) -> None:
        t = drv.proto.torque
        if (stall["armed"] and direction == "tx" and t is not None and t.tripped is not None
                and frame.can_id == left_id and parse_current_command(frame)[1] == 0):
            stall["armed"], stall["done"] = False, True
            time.sleep(0.1)

    drv = KrangDriver(can.Bus(interface="virtual", channel=ch), cfg, owns_bus=True,
                      on_frame=on_frame)
    try:
        with drv:
            drv.start(timeout_s=10.0)
            while seen.recv(0.0) is not None:  # what start-up sent
                pass
            stall["armed"] = True
            drv.command(10.0, 10.0)
            time.sleep(0.6)
            assert stall["done"]
            t = drv.proto.torque
            assert t is not None and t.counts["watchdog_trips"] == 1
            late, sent = t.watchdog_late_s, drv.watchdog_sent_late_s
            tq = drv.counters()["torque"]
            assert isinstance(tq, dict) and sent is not None
            assert tq["watchdog_sent_late_ms"] == sent * 1e3
        stamps: dict[int, list[tuple[float, int]]] = {left_id: [], right_id: []}
        while (m := seen.recv(0.0)) is not None:
            if m.arbitration_id in stamps:
                stamps[m.arbitration_id].append((m.timestamp, parse_current_command(
                    Frame(m.arbitration_id, bytes(m.data)))[1]))
    finally:
        seen.shutdown()
        vk.stop()
    # the send's return is past the poll by the held-up time (the host's pauses may add to
    # it, not take from it)
    assert late is not None and late + 0.095 <= sent < late + 0.4, (late, sent)
    t_cmd = next(ts for ts, c in stamps[right_id] if c != 0)
    t_zero_l = next(ts for ts, c in stamps[left_id] if ts > t_cmd and c == 0)
    t_zero_r = next(ts for ts, c in stamps[right_id] if ts > t_cmd and c == 0)
    # on the bus: the right zero the held-up time after the left one, and no later than the
    # send's return said (the command left the bus at or after the watchdog's start)
    assert t_zero_r - t_zero_l >= 0.095, (t_zero_l - t_cmd, t_zero_r - t_cmd)
    # (5 ms of slack: the bus stamps are the wall clock, python-can's virtual bus's, and the
    # driver's deadline and lateness the monotonic one; with 1 ms it failed once in CI by
    # 0.2 ms, on a host whose clocks are disciplined by NTP. The hold-up it is about is
    # 100 ms.)
    assert t_zero_r - t_cmd <= 0.2 + sent + 0.005, (t_zero_r - t_cmd, sent)
