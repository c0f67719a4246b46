"""The logs `krang replay`'s tests run on: the virtual Krang driving in closed loop with the
truth beside it (``krang_hw.app.bus_recorder``), and the profile most of them use."""

from __future__ import annotations

import math

from krang_hw.app.bus_recorder import T0, record, truth_at, write_log
from krang_hw.sim.scenarios import Profile

__all__ = ["DEG", "DRIVE_AND_TURN", "T0", "record", "truth_at", "write_log"]

DRIVE_AND_TURN = Profile(accel=((0.2, 1.5, 1.0),), yaw_rate=((1.0, 10.0, 0.8),))
DEG = math.pi / 180.0
