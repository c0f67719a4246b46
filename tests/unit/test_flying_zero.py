"""The encoders' zero of a flying start: read while the wheels turn, it is off by each
drive's latency error at the start's wheel rate (modelled: the encoders read
θ − (ω − ω₀) δ) and by the newest angles' own spread (the heading part is the state ζ).
A heading that no sensor observes must keep its uncertainty; a standing start is exact."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from krang_hw.app.bus_recorder import BusTiming
from krang_hw.app.config import KrangConfig
from krang_hw.sim.scenarios import Profile
from replay.engine import Replay
from replay.logs import read_log
from tests.unit.drive_log import record, truth_at, write_log
from tests.unit.test_feed import run

ZETA = 20


def test_a_standing_start_leaves_the_zero_exact() -> None:
    feed, _, _ = run(1.0)
    ekf = feed.ekf
    assert ekf.x[ZETA] == 0.0
    assert not np.any(ekf.P[ZETA])  # never touched by an update


@pytest.mark.parametrize("spread, scheduled", [(0.0, True), (2e-4, False)])
def test_recovery_from_a_tilt_on_the_first_frame_keeps_the_heading_consistent(
        tmp_path: Path, spread: float, scheduled: bool) -> None:
    # the wheels accelerate hard from the first frame on: a 5° tilt to recover from while
    # speeding up, frames 0.15/0.3 ms late, queued, 20 µs of stamp jitter; on the
    # documented bus with the frames on their schedules (the default), and with each frame
    # ready a further 0-0.2 ms late (the stress variant) dated by its stamps. The stress
    # variant on the schedules is NOT consistent yet: ψ's e²/σ² 31, 0.33 mrad off with σ
    # 0.025 (21 before δ's walk on the schedules fell to 10 µs/√s; docs/results.md)
    rec = record(3.0, Profile(accel=((0.0, 1.0, 1.0),)), seed=5,
                 timing=BusTiming(ready_spread_s=spread), initial_pitch=math.radians(5.0))
    log = write_log(tmp_path / "tilt.log", rec.lines)
    cfg = KrangConfig.loads(f"[estimator]\nframe_schedule = {str(scheduled).lower()}\n")
    rep = Replay(cfg, start="flying")
    t, psi, sig = [], [], []
    zeta0: list[float] = []  # ζ's prior σ, and the floor of ψ's σ it sets

    def on_row(row) -> None:  # type: ignore[no-untyped-def]
        if not zeta0:
            P = rep.feed.ekf.P
            # the encoders observe ψ + ζ: ψ's σ tends to that of its prior and ζ's combined
            zeta0.extend((math.sqrt(P[ZETA, ZETA]),
                          math.sqrt(P[1, 1] * P[ZETA, ZETA] / (P[1, 1] + P[ZETA, ZETA]))))
        t.append(row.t_frame)
        psi.append(row.state[1])
        sig.append(row.sigma[1])

    rep.run(read_log(log), on_row=on_row)
    t_a = np.array(t)
    err = np.array(psi) - truth_at(rec.truth, t_a)[:, 1]
    err -= err[0]  # ψ relative to where the filter started
    keep = t_a - t_a[0] >= 0.5
    e2s2 = float(np.mean((err[keep] / np.array(sig)[keep]) ** 2))
    print(f"\nψ after the flying start: e²/σ² {e2s2:.2f}, |e| max "
          f"{np.max(np.abs(err[keep])) * 1e3:.3f} mrad, σ {sig[-1] * 1e3:.3f} mrad "
          f"(ζ's prior {zeta0[0] * 1e3:.3f} mrad)")
    assert zeta0[0] > 1e-5  # the zero, read at speed, has a spread
    assert sig[-1] >= 0.9 * zeta0[1]  # ψ's σ does not collapse below what nothing observes
    assert e2s2 < 9.0  # 310 (σ 0.007 mrad) with the zero taken as exact, read at no rate
