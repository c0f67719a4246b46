"""A drive's current changes when its command has arrived, within a plant step: the plant
integrates the step in pieces (``Plant.step(changes=...)``), and the offline bus recorder
hands each command to the drives at the end of its transmission on the bus, not when the
host computed it (before, the plant ran on a command up to 0.7 ms before its frame's
stamp, which no drive can do)."""

from __future__ import annotations

import numpy as np
import pytest

from estimator.model import RobotParams
from estimator.params import DriveTrain
from krang_hw.app.bus_recorder import T0, record
from krang_hw.bus_timing import BusTiming
from krang_hw.sim.plant import IX, Plant
from krang_hw.sim.scenarios import Profile

REF, DRIVE = RobotParams.reference(), DriveTrain.reference()


def _plant(dt: float = 1e-3) -> Plant:
    p = Plant(REF, DRIVE, dt=dt)
    p.set_pitch(0.05, phid=0.2)
    p.state[IX.XD] = 0.8
    p.state[IX.PSID] = 0.5
    return p


def test_a_change_within_a_step_is_the_two_pieces_bit_for_bit() -> None:
    a = _plant()
    a.step((1.0, -2.0), changes=[(4e-4, 0, 10.0), (7e-4, 1, 3.0)])
    b = _plant(dt=4e-4)
    b.step((1.0, -2.0))
    b.dt = 7e-4 - 4e-4  # the pieces' lengths as the step computes them
    b.step((10.0, -2.0))
    b.dt = 1e-3 - 7e-4
    b.step((10.0, 3.0))
    np.testing.assert_array_equal(a.state, b.state)
    assert a.t == pytest.approx(1e-3, abs=1e-15)


def test_a_change_at_the_start_is_the_new_current_for_the_whole_step() -> None:
    a, b = _plant(), _plant()
    a.step((0.0, 0.0), changes=[(0.0, 1, 5.0), (-1e-4, 0, 2.0)])
    b.step((2.0, 5.0))
    np.testing.assert_array_equal(a.state, b.state)


def test_no_change_is_the_held_step() -> None:
    a, b = _plant(), _plant()
    a.step((3.0, 4.0), changes=())
    b.step((3.0, 4.0))
    np.testing.assert_array_equal(a.state, b.state)


def test_a_change_beyond_the_step_or_bad_values_are_refused() -> None:
    with pytest.raises(ValueError):
        _plant().step((0.0, 0.0), changes=[(1e-3, 0, 1.0)])
    with pytest.raises(ValueError):
        _plant().step((0.0, 0.0), changes=[(1e-4, 2, 1.0)])
    with pytest.raises(ValueError):
        _plant().step((0.0, 0.0), changes=[(1e-4, 0, float("nan"))])


def _truth_speed(command_ready_s: float) -> np.ndarray:
    """ẋ of the recorded plant while it speeds up at 1 m/s² from 0.1 to 0.5 s."""
    rec = record(0.6, Profile(accel=((0.1, 0.4, 1.0),)), seed=3,
                 timing=BusTiming(command_ready_s=command_ready_s, host_jitter_s=0.0))
    t = rec.truth[:, 0] - T0
    return rec.truth[(t > 0.2) & (t < 0.5), 4]


def test_the_recorded_plant_feels_a_command_only_once_it_is_on_the_bus() -> None:
    """The same drive with the host's commands ready 0.1 ms and 0.6 ms after their step:
    the later commands act later, so the robot the LQR speeds up trails. Open loop that
    would be a·Δt = 5e-4 m/s; the LQR makes up most of it (measured 7.5e-5 m/s). When the
    plant took each command at once, both runs were the same to the bit."""
    early, late = _truth_speed(1e-4), _truth_speed(6e-4)
    lag = float(np.mean(early - late))
    assert 2e-5 < lag < 5e-4, f"ẋ of the later commands trails by {lag:.2e} m/s"
