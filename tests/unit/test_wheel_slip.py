"""Wheel slip (estimator robustness, item 5): one wheel loses traction for 0.3 s — its
encoder runs 30% fast — in a log of the virtual Krang driving at about 1.5 m/s and
turning. The EKF sees it, leaves that encoder out while it lasts, and neither φ nor x
follow the spinning wheel."""

from __future__ import annotations

import math

import numpy as np
import pytest

from krang_hw.app.config import KrangConfig
from krang_hw.frames import Frame
from replay.engine import Replay
from replay.logs import LogFrame
from tests.unit.drive_log import DRIVE_AND_TURN, T0, record, truth_at

SLIP_T, SLIP_S, SLIP_GAIN = 3.0, 0.3, 0.3
LEFT_POSITION = 0x2E3


def _frames(lines: list[str], slip: bool) -> list[LogFrame]:
    """The log as frames from 2 s on; with ``slip``, the left encoder gains SLIP_GAIN of its
    own motion during [SLIP_T, SLIP_T + SLIP_S) and keeps what it gained."""
    out, extra, prev = [], 0.0, None
    for ln in lines:
        stamp = float(ln[1:ln.index(")")])
        cid, data = ln.split()[2].split("#")
        can_id, raw = int(cid, 16), bytes.fromhex(data)
        if can_id == LEFT_POSITION:
            counts = int.from_bytes(raw[2:6], "little", signed=True)
            if prev is not None and slip and SLIP_T <= stamp - T0 < SLIP_T + SLIP_S:
                extra += SLIP_GAIN * (counts - prev)
            prev = counts
            raw = raw[:2] + int(counts + round(extra)).to_bytes(4, "little", signed=True)
        if stamp >= T0 + 2.0:
            out.append(LogFrame(Frame(can_id, raw, stamp)))
    return out


@pytest.fixture(scope="module")
def runs() -> dict[str, tuple[Replay, np.ndarray, np.ndarray]]:
    lines, truth = record(5.0, DRIVE_AND_TURN, seed=3)
    res = {}
    for name in ("clean", "slip"):
        rep = Replay(KrangConfig.default(), start="flying")
        rows = []
        rep.run(_frames(lines, name == "slip"), on_row=rows.append)
        t = np.array([r.t_frame for r in rows])
        est = np.array([r.state for r in rows])
        res[name] = (rep, t, est - truth_at(truth, t))
    return res


def test_the_slip_is_detected_once_on_the_slipping_wheel(runs: dict) -> None:
    rep = runs["slip"][0]
    assert rep.feed.ekf.slips == {"encoder_left": 1, "encoder_right": 0}
    assert runs["clean"][0].feed.ekf.slips == {"encoder_left": 0, "encoder_right": 0}
    assert not rep.feed.ekf.slipping  # over by the end, the encoder rejoined


def test_phi_and_x_do_not_follow_the_spinning_wheel(runs: dict) -> None:
    _, t, err = runs["slip"]
    _, t_c, err_c = runs["clean"]
    during = (t - T0 >= SLIP_T) & (t - T0 < SLIP_T + SLIP_S + 0.2)
    after = t - T0 >= SLIP_T + SLIP_S + 0.2
    phi_rmse = math.degrees(float(np.sqrt(np.mean(err[during, 2] ** 2))))
    during_c = (t_c - T0 >= SLIP_T) & (t_c - T0 < SLIP_T + SLIP_S + 0.2)
    phi_rmse_clean = math.degrees(float(np.sqrt(np.mean(err_c[during_c, 2] ** 2))))
    assert phi_rmse < phi_rmse_clean + 0.01, (phi_rmse, phi_rmse_clean)
    # the wheel gained 0.3 x 0.3 s x ~6 rad/s ≈ 0.5 rad ≈ 0.13 m: x must not take it
    x0 = err[0, 0]
    assert np.max(np.abs(err[during | after, 0] - x0)) < 0.01
    assert np.max(np.abs(err[after, 3])) < 0.02  # ẋ within 2 cm/s once it rejoined
