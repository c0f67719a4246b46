"""The daemon's pipeline through a step forward of the host's wall clock (its frames' stamps
jump, the monotonic clock they were read by does not): the estimator dates the frames on
(``frame_clock.StepDetector`` → ``FrameClock.shift``), logs the shift, and replay of the
MCAP log (frame by frame and batched) shifts at the same frame and reproduces the daemon's
states bit for bit."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from krang_hw.app.config import KrangConfig
from krang_hw.app.daemon import Pipeline
from krang_hw.app.mcap_log import McapLog
from krang_hw.frames import Frame
from krang_hw.protocol import Side
from krang_hw.startup import DriveConstants
from replay.bulk import read_chunks
from replay.engine import Replay, Row
from replay.logs import daemon_log_info, read_log
from tests.unit.drive_log import DRIVE_AND_TURN, record, write_log

STEP_S = 0.3


@pytest.fixture(scope="module")
def stepped(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[dict]]:
    tmp = tmp_path_factory.mktemp("clock")
    rec = record(2.0, DRIVE_AND_TURN, seed=4)
    frames = [lf.frame for lf in read_log(write_log(tmp / "drive.log", rec.lines))]
    t0 = frames[0].timestamp
    cfg = KrangConfig.default()
    log = McapLog(tmp / "logs", {"config": {"toml": cfg.to_toml()}}, flush_s=0.05).start()
    states: list[dict] = []
    pipe = Pipeline(cfg, log, lambda name, data, t=None: states.append(json.loads(data))
                    if name == "state" else None)  # type: ignore[arg-type]
    dt = cfg.drivetrain()
    c = DriveConstants(dt.k_p, dt.switching_frequency_hz, dt.k_i)
    pipe.begin({Side.LEFT: c, Side.RIGHT: c}, "flying")
    now = [0.0]
    pipe.monotonic = lambda: now[0]
    for f in frames:
        now[0] = 100.0 + (f.timestamp - t0) + 5e-5  # read 50 µs after it was stamped
        if f.timestamp - t0 >= 1.0:  # the wall clock 0.3 s ahead from 1 s on
            f = Frame(f.can_id, f.data, f.timestamp + STEP_S)
        pipe.frame(f, "rx")
    log.close()
    (mcap,) = (tmp / "logs").glob("*.mcap")
    return mcap, states


def test_the_daemon_dates_its_frames_on_through_the_step(stepped: tuple[Path, list[dict]]
                                                         ) -> None:
    mcap, states = stepped
    t = np.array([s["t"] for s in states])
    assert len(t) > 1800 and np.all(np.diff(t) > 0) and np.max(np.diff(t)) < 3e-3
    with mcap.open("rb") as fh:
        (rec,) = [json.loads(m.data) for _, _, m in make_reader(fh).iter_messages(
            topics=["/estimator/clock"])]
    assert rec["step_s"] == pytest.approx(STEP_S, abs=1e-4)
    info = daemon_log_info(mcap)
    assert info is not None and info.clock_shifts == {rec["seq"]: rec["step_s"]}


@pytest.mark.parametrize("batched", [False, True])
def test_replay_shifts_at_the_same_frame(stepped: tuple[Path, list[dict]],
                                         batched: bool) -> None:
    mcap, states = stepped
    info = daemon_log_info(mcap)
    assert info is not None and info.config_toml is not None
    rep = Replay(KrangConfig.loads(info.config_toml), start=info.start_mode or "flying",
                 constants=info.drive_constants(), begin_seq=info.begin_seq,
                 clock_shifts=info.clock_shifts)
    rows: list[Row] = []
    if batched:
        rep.run_batched(read_chunks(mcap), on_rows=lambda b: rows.extend(
            b.row(k) for k in range(len(b))))
    else:
        rep.run(read_log(mcap), on_row=rows.append)
    assert len(rows) == len(states)
    for row, st in zip(rows, states, strict=True):
        assert st["t"] == row.t_frame
        assert [st[k] for k in ("x", "psi", "phi", "xdot", "psidot", "phidot")] == \
            row.state.tolist()
    assert [s for _, s in rep.est.clock.steps] == [info.clock_shifts[k]
                                                   for k in info.clock_shifts]
