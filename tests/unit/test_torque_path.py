"""The torque path: limits, NaN/inf rejection, watchdog, fault latching; and the protocol's
use of it (drive fault, drive loss, IMU loss zero both motors)."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from krang_hw.amc_codec import Pdo, parse_current_command, pdo_id
from krang_hw.ds402 import DriveState
from krang_hw.protocol import DriveFault, ImuLost, ProtocolConfig, Side
from krang_hw.scaling import DriveScaling
from krang_hw.torque import TorqueLimits, TorquePath, TripReason
from tests.unit.harness import PureBus

L = DriveScaling(600, 20000.0, 1, sign=1)
R = DriveScaling(600, 20000.0, 1, sign=-1)


def path(**kw) -> TorquePath:
    return TorquePath(0x20, 0x21, L, R, TorqueLimits(**kw))


def sent_currents(frames) -> tuple[float, float]:
    (cw_l, c_l), (cw_r, c_r) = (parse_current_command(f) for f in frames)
    assert cw_l == cw_r == 0x008F
    return L.current_command.decode(c_l), -R.current_command.decode(c_r)


def test_command_is_encoded_with_mirror_sign() -> None:
    p = path()
    frames = p.command(12.705, 12.705, now=0.0)  # 10 A per wheel at 1.2705 N·m/A
    assert [f.can_id for f in frames] == [0x2E2, 0x2E9]
    i_l, i_r = sent_currents(frames)
    assert i_l == pytest.approx(10.0, abs=0.002) and i_r == pytest.approx(10.0, abs=0.002)
    assert parse_current_command(frames[1])[1] < 0  # the right drive sees the opposite sign


@given(st.floats(-1e6, 1e6), st.floats(-1e6, 1e6))
def test_limits_are_never_exceeded(tl: float, tr: float) -> None:
    p = path(max_wheel_torque_nm=60.0, max_current_a=40.0)
    i_l, i_r = sent_currents(p.command(tl, tr, now=0.0))
    lsb = L.current_command.factor
    assert abs(i_l) <= 40.0 + lsb and abs(i_r) <= 40.0 + lsb
    assert abs(p.last.torque[0]) <= 60.0 + 1e-9
    if abs(tl) > 60.0 or abs(tr) > 60.0:
        assert p.last.limited and p.counts["limited"] == 1


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_nonfinite_is_rejected_and_zeroes(bad: float) -> None:
    p = path()
    p.command(10.0, 10.0, now=0.0)
    frames = p.command(bad, 5.0, now=0.001)
    assert sent_currents(frames) == (0.0, 0.0)
    assert p.counts["rejected_nonfinite"] == 1 and p.tripped == TripReason.NONFINITE
    # not latched: the next good command goes through
    assert sent_currents(p.command(10.0, 10.0, now=0.002))[0] > 7.8


def test_watchdog_zeroes_after_the_deadline_and_repeats() -> None:
    p = path(watchdog_s=0.05, zero_repeat_s=0.01)
    p.command(20.0, -20.0, now=1.0)
    assert p.poll(1.049) == []
    frames = p.poll(1.0501)
    assert sent_currents(frames) == (0.0, 0.0)
    assert p.counts["watchdog_trips"] == 1 and p.tripped == TripReason.WATCHDOG
    assert p.watchdog_late_s == pytest.approx(1e-4, abs=1e-9)  # how late the poll came
    assert p.watchdog_poll_gap_s == pytest.approx(0.0011, abs=1e-9)  # since the one before
    assert p.poll(1.055) == []
    assert len(p.poll(1.061)) == 2  # re-sent while tripped
    assert p.counts["watchdog_trips"] == 1
    assert sent_currents(p.command(5.0, 5.0, now=1.07))[0] > 3.0  # fresh command re-arms
    assert p.poll(1.13) and p.watchdog_late_s == pytest.approx(0.01, abs=1e-9)
    assert p.watchdog_late_max_s == pytest.approx(0.01, abs=1e-9)


def test_fault_trip_latches_until_cleared() -> None:
    p = path()
    p.command(10.0, 10.0, now=0.0)
    assert sent_currents(p.trip(TripReason.DRIVE_FAULT, now=0.001)) == (0.0, 0.0)
    assert sent_currents(p.command(10.0, 10.0, now=0.02)) == (0.0, 0.0)
    assert p.counts["blocked_while_latched"] == 1
    p.clear()
    assert sent_currents(p.command(10.0, 10.0, now=0.03))[0] > 7.0


def test_limits_validate() -> None:
    with pytest.raises(ValueError, match="watchdog_s"):
        TorqueLimits(watchdog_s=0.0)
    with pytest.raises(ValueError, match="max_current_a"):
        TorqueLimits(max_current_a=math.nan)


def _running_bus(**cfg) -> PureBus:
    bus = PureBus(ProtocolConfig(**cfg))
    bus.start()
    for _ in range(300):  # the DMU comes up after the 0.2 s listen window and a toggle
        bus.step()
    assert bus.proto.drives_ready
    return bus


def _drive(bus: PureBus, n: int, tau: float = 20.0) -> None:
    for _ in range(n):
        bus.send(bus.proto.command_torque(tau, tau, bus.now))
        bus.step()


def test_drive_fault_zeroes_both_motors() -> None:
    bus = _running_bus()
    _drive(bus, 5)
    assert bus.left.current > 10 and bus.right.current > 10
    bus.left.fault()
    _drive(bus, 5)
    assert any(isinstance(e, DriveFault) for e in bus.events)
    assert bus.right.current == 0.0 and bus.left.current == 0.0
    assert bus.proto.torque.tripped == TripReason.DRIVE_FAULT


def test_drive_silence_zeroes_both_motors() -> None:
    bus = _running_bus()
    _drive(bus, 5)
    bus.left.silent = True
    _drive(bus, 80)  # past the 50 ms liveness deadline
    assert bus.proto.torque.tripped == TripReason.DRIVE_LOST
    assert bus.right.current == 0.0


def test_imu_loss_zeroes_when_configured() -> None:
    bus = _running_bus()
    _drive(bus, 5)
    bus.dmu.silent = True
    _drive(bus, 80)
    assert any(isinstance(e, ImuLost) for e in bus.events)
    assert bus.proto.torque.tripped == TripReason.IMU_LOST
    assert bus.left.current == 0.0 and bus.right.current == 0.0
    bus2 = _running_bus(zero_on_imu_loss=False)
    _drive(bus2, 5)
    bus2.dmu.silent = True
    _drive(bus2, 80)
    assert bus2.proto.torque.tripped is None and bus2.left.current > 10


def test_watchdog_through_the_protocol() -> None:
    bus = _running_bus()
    _drive(bus, 5)  # its last step is 1 ms after the last command
    for _ in range(48):
        bus.step()
    assert bus.left.current > 10  # 49 ms after the last command: still on
    for _ in range(3):
        bus.step()
    assert bus.left.current == 0.0 and bus.right.current == 0.0


def test_shutdown_frames_zero_and_disable() -> None:
    bus = _running_bus()
    _drive(bus, 5)
    bus.send(bus.proto.shutdown_frames(bus.now))
    bus.step()
    assert bus.left.current == 0.0 and bus.right.current == 0.0
    assert bus.left.state.value == "ready to switch on"


def test_fault_reset_on_request_restores_torque() -> None:
    bus = _running_bus()
    _drive(bus, 5)
    bus.left.fault()
    _drive(bus, 5)
    tp = bus.proto.torque
    assert bus.left.current == 0.0 and tp.latched and tp.latched_by == TripReason.DRIVE_FAULT
    # a later trip (a NaN command) is the latest reason, not why the path stays latched
    bus.send(bus.proto.command_torque(math.nan, 0.0, bus.now))
    assert tp.tripped == TripReason.NONFINITE and tp.latched_by == TripReason.DRIVE_FAULT
    bus.send(bus.proto.reset_faults(bus.now))
    for _ in range(100):
        bus.step()
    assert not tp.latched and tp.latched_by is None
    _drive(bus, 5)
    assert bus.left.state.value == "operation enabled"
    assert bus.left.current > 10 and bus.right.current > 10


def test_the_latch_clears_with_the_drive_state_enabled() -> None:
    """When the reset's start-up clears the latch, the drive's state is the one its
    read-back statusword says (operation enabled), not the older one of its last TPDO (here
    the fault's: the drive's TPDOs held back during the reset, as a busy bus may): a health
    report never shows the motors free beside a drive that is not enabled."""
    bus = _running_bus()
    _drive(bus, 5)
    bus.left.fault()
    _drive(bus, 5)
    tpdo = {pdo_id(bus.config.left_node, k) for k in (Pdo.POSITION, Pdo.VELOCITY,
                                                      Pdo.CURRENT, Pdo.STATUSWORD)}
    due = bus.left.due
    bus.left.due = lambda now: [f for f in due(now) if f.can_id not in tpdo]  # type: ignore
    bus.send(bus.proto.reset_faults(bus.now))
    for _ in range(200):
        bus.step()
        if not bus.proto.torque.latched:
            break
    assert not bus.proto.torque.latched
    d = bus.proto.drives[Side.LEFT]
    assert d.state == DriveState.OPERATION_ENABLED and not d.lost
