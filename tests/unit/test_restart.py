"""A filter that diverges starts again in flight (``EstimatorFeed``, ``ekf_cycle.diverged``):
it never publishes a non-finite or impossible state for the rest of a run, x and ψ go on
where they were, and replay's batched loop does the same bit for bit."""

from __future__ import annotations

import math
import re
import struct
from pathlib import Path

import numpy as np
import pytest

from estimator import ekf_cycle as cyc
from estimator.params import DriveTrain, ImuParams, RobotParams
from krang_hw.app import feed_kernel as fk
from krang_hw.app import frame_kernel as frk
from krang_hw.app.bus_recorder import Recording
from krang_hw.app.config import KrangConfig
from krang_hw.app.estimation import FrameEstimator
from krang_hw.app.feed import EstimatorFeed
from replay.bulk import read_chunks
from replay.engine import Replay, Row
from replay.logs import read_log
from tests.unit.drive_log import DEG, DRIVE_AND_TURN, record, truth_at, write_log

_STAMP = re.compile(r"^\((\d+\.\d+)\)(.*)$")


@pytest.fixture(scope="module")
def rec() -> Recording:
    return record(2.5, DRIVE_AND_TURN, seed=4)


def _rows(rep: Replay, log: Path, poison_at: float | None = None) -> list[Row]:
    rows: list[Row] = []
    for lf in read_log(log):
        if rep.t0 is None:
            rep.t0 = lf.frame.timestamp
        if poison_at is not None and lf.frame.timestamp - rep.t0 >= poison_at:
            rep.feed.ekf.x[3] = math.nan  # ẋ: as a numerical blow-up would leave it
            poison_at = None
        row = rep.frame(lf)
        if row is not None:
            rows.append(row)
    return rows


def _assert_batched_is_the_same(log: Path, rep: Replay, rows: list[Row]) -> None:
    """Replay's compiled batched loop on ``log`` makes the same counts and estimates, bit
    for bit, as ``rep`` frame by frame."""
    bat = Replay(start="flying")
    got: list[Row] = []
    bat.run_batched(read_chunks(log),
                    on_rows=lambda b: got.extend(b.row(i) for i in range(len(b))))
    assert bat.feed.counts == rep.feed.counts
    assert [(r.t, r.state.tobytes(), r.sigma.tobytes()) for r in got] == [
        (r.t, r.state.tobytes(), r.sigma.tobytes()) for r in rows]


def test_a_non_finite_state_restarts_the_filter_in_flight(rec: Recording, tmp_path: Path) -> None:
    log = write_log(tmp_path / "drive.log", rec.lines)
    rep = Replay(start="flying")
    rows = _rows(rep, log, poison_at=1.2)
    assert rep.feed.counts["restarts"] == 1
    assert rep.feed.start_kind == "flying"
    st = np.array([r.state for r in rows])
    assert np.isfinite(st).all()  # the poisoned update's state is not published
    t = np.array([r.t_frame for r in rows])
    k = int(np.searchsorted(t, rep.t0 + 1.2))
    gap = t[k] - t[k - 1]
    assert 0.01 <= gap <= 0.03  # the new start's window: FlyingInit's 20 ms
    # x and ψ go on where they were (the robot drives at up to 1 m/s and turns)
    assert abs(st[k, 0] - st[k - 1, 0]) < 0.03 and abs(st[k, 1] - st[k - 1, 1]) < 0.03
    truth = truth_at(rec.truth, t)
    after = t >= t[k] + 0.5
    err = st[after] - truth[after]
    assert np.sqrt(np.mean(err[:, 2] ** 2)) < 0.1 * DEG
    assert np.sqrt(np.mean(err[:, 3] ** 2)) < 0.02
    # x's error is what it was before the restart (0.3 mm), and stays so: x went on at its
    # rate through the new start's window (10 mm of driving)
    before_err = st[k - 1, 0] - truth[k - 1, 0]
    assert np.max(np.abs(st[k:, 0] - truth[k:, 0] - before_err)) < 0.003


def test_a_standing_start_is_not_taken_after_divergence() -> None:
    feed = EstimatorFeed(RobotParams.reference(), ImuParams.reference(), DriveTrain.reference())
    feed._restarting = True  # as ``_diverged`` leaves it
    assert not feed.ready
    with pytest.raises(RuntimeError, match="restarts in flight"):
        feed.start(0.0)


def _stretched(lines: list[str], factor: float) -> list[str]:
    t0 = float(_STAMP.match(lines[0]).group(1))  # type: ignore[union-attr]
    out = []
    for ln in lines:
        m = _STAMP.match(ln)
        assert m is not None
        out.append(f"({t0 + (float(m.group(1)) - t0) * factor:.6f}){m.group(2)}")
    return out


def test_a_log_too_slow_to_be_physical_never_gives_an_impossible_state(
        rec: Recording, tmp_path: Path) -> None:
    """A log played 200 times slower than recorded (a HIL test's slowed guest received
    one 48 times slower, which diverged to NaN then): a robot that falls far too slowly
    for the model. The filter diverges and restarts (about 40 times; at 48 times slower
    whether it diverges at all depends on the tuning); every published state stays
    possible, and the compiled batched loop makes the same restarts bit for bit."""
    lines = rec.lines
    log = write_log(tmp_path / "slow.log", _stretched(lines[len(lines) // 5:][:3000], 200.0))
    rep = Replay(start="flying")
    rows = _rows(rep, log)
    st = np.array([r.state for r in rows])
    assert rep.feed.counts["restarts"] >= 1
    assert np.isfinite(st).all()
    assert np.max(np.abs(st[:, 2])) <= cyc.PHI_LIMIT
    assert np.max(np.abs(st[:, 3])) <= cyc.SPEED_LIMIT
    _assert_batched_is_the_same(log, rep, rows)


def test_the_daemons_frame_path_restarts_at_the_same_frame_as_replay(
        rec: Recording, tmp_path: Path) -> None:
    """The daemon's path (``FrameEstimator.frame_code``, no Step built) on the poisoned log
    publishes the replay's states, bit for bit, and none from the poisoned update."""
    log = write_log(tmp_path / "drive.log", rec.lines)
    want = [(r.t_frame, r.state.tobytes()) for r in _rows(Replay(start="flying"), log, 1.2)]
    est, got = _daemon_path(log, poison_at=1.2)
    assert est.feed.counts["restarts"] == 1
    assert got == want


def _daemon_path(log: Path, poison_at: float | None = None
                 ) -> tuple[FrameEstimator, list[tuple[float, bytes]]]:
    """The daemon's frame path on ``log``: its estimator and the (t, state bytes) it
    publishes, ẋ poisoned with NaN at ``poison_at`` s when given."""
    est = FrameEstimator(KrangConfig.default(), start="flying")
    got: list[tuple[float, bytes]] = []
    t0 = None
    for lf in read_log(log):
        t0 = lf.frame.timestamp if t0 is None else t0
        if poison_at is not None and lf.frame.timestamp - t0 >= poison_at:
            est.feed.ekf.x[3] = math.nan
            poison_at = None
        r = est.frame_code(lf.frame)
        updated = (r >= 0 and est.route >= frk.R_DMU and r % 4 == fk.UPDATED) or (
            r == -1 and est.step.imu_update)
        if updated:
            e = est.estimate()
            assert e is not None
            got.append((e.t, e.state.tobytes()))
    return est, got


def _cut(lines: list[str], start: float, length: float) -> list[str]:
    """The log without any frame for ``length`` s from ``start`` s after its first."""
    t0 = float(_STAMP.match(lines[0]).group(1))  # type: ignore[union-attr]
    return [ln for ln in lines
            if not start <= float(_STAMP.match(ln).group(1)) - t0 < start + length]  # type: ignore[union-attr]


@pytest.mark.parametrize("length, restarts", [(0.03, 0), (0.08, 0), (0.5, 1)])
def test_a_gap_in_the_bus_restarts_the_filter_only_when_long(
        rec: Recording, tmp_path: Path, length: float, restarts: int) -> None:
    """No frame for 0.5 s while driving and turning (the bus down, the controller's torques
    unseen): the filter starts again in flight after it, and x and ψ go on from what the
    encoders rolled through the gap. 30 ms is followed without a restart. The batched loop
    makes the same restarts bit for bit."""
    log = write_log(tmp_path / "gap.log", _cut(rec.lines, 1.5, length))
    rep = Replay(start="flying")
    rows = _rows(rep, log)
    assert rep.feed.counts["gap_restarts"] == restarts
    assert rep.feed.counts["restarts"] == restarts
    t = np.array([r.t_frame for r in rows])
    st = np.array([r.state for r in rows])
    sig = np.array([r.sigma for r in rows])
    err = st - truth_at(rec.truth, t)
    after = t >= rep.t0 + 1.5 + length
    k = int(np.argmax(after))  # the first estimate after the gap
    # x and ψ: what they were before the gap (about 1 mm, 0.01°), plus the new start's φ
    # error through the encoders' model (σ_φ / BR); the kept rates would be centimetres off
    assert abs(err[k, 0]) < 0.005 and abs(err[k, 1]) < 0.1 * DEG
    z = np.abs(err[after]) / sig[after]
    assert np.max(z[:, :6]) < 5.0  # consistent from the first estimate after it
    if restarts:  # a restart knows x and ψ no better than the filter before the gap did,
        # to the run's end (the encoders, which see only the pose against their zero, do
        # not take that back)
        last = int(np.argmax(t >= rep.t0 + 1.5)) - 1
        assert np.all(sig[after][:, :2] >= sig[last, :2]), (sig[last, :2], sig[after][:, :2].min(0))
    counts = rep.feed.ekf.sensor_counts
    assert counts["encoder_left"]["gated"] + counts["encoder_right"]["gated"] <= 2, counts
    later = t >= rep.t0 + 1.5 + length + 0.3
    assert np.sqrt(np.mean(err[later, 2] ** 2)) < 0.1 * DEG
    assert np.sqrt(np.mean(err[later, 3] ** 2)) < 0.02
    _assert_batched_is_the_same(log, rep, rows)


def _jumped(lines: list[str], reset_at: float, spike_at: float) -> list[str]:
    """The left drive's position counter reset to 0 at ``reset_at`` s (a drive that
    rebooted counts from there) and one corrupted position frame at ``spike_at`` s."""
    t0 = float(_STAMP.match(lines[0]).group(1))  # type: ignore[union-attr]
    out, base, spiked = [], None, False
    for ln in lines:
        t = float(_STAMP.match(ln).group(1)) - t0  # type: ignore[union-attr]
        head, data = ln.rsplit("#", 1)
        if head.endswith(" 2E3"):
            sw, pos = struct.unpack("<Hi", bytes.fromhex(data))
            if t >= reset_at:
                base = pos if base is None else base
                pos -= base
            if t >= spike_at and not spiked:
                pos, spiked = pos + 400_000, True
            ln = f"{head}#{struct.pack('<Hi', sw, pos).hex().upper()}"
        out.append(ln)
    return out


def test_a_jump_of_a_position_counter_leaves_the_pose_where_it_was(
        rec: Recording, tmp_path: Path) -> None:
    """The left drive's counter restarts from 0 while the robot drives and turns, and a
    corrupted frame reads 100 motor turns off once: three jumps, taken out, so x and ψ do
    not follow them (the lockout recovery pulled them metres and hundreds of degrees
    off), and nothing is gated for long."""
    log = write_log(tmp_path / "jump.log", _jumped(rec.lines, 1.2, 1.8))
    rep = Replay(start="flying")
    rows = _rows(rep, log)
    assert rep.feed.counts["encoder_jumps"] == 3
    assert rep.feed.counts["restarts"] == 0
    t = np.array([r.t_frame for r in rows])
    err = np.array([r.state for r in rows]) - truth_at(rec.truth, t)
    assert np.max(np.abs(err[:, 0])) < 0.003  # m
    assert np.max(np.abs(err[:, 1])) < 0.1 * DEG
    left = rep.feed.ekf.sensor_counts["encoder_left"]
    assert left["gated"] <= 5
    _assert_batched_is_the_same(log, rep, rows)


def test_the_encoders_timing_spread_learns_nothing_from_a_gap(
        rec: Recording, tmp_path: Path) -> None:
    """The first encoder updates after 80 ms without frames have an S made of the state's
    own uncertainty: they say how wrong the state is, not how the frames are timed. The
    spread learned before the gap (11-13 µs) stays; one such sample, weighted by the 80 ms
    since the last, took it to its 1-µs floor, and on krang-drive-1 the encoders were then
    gated for 10 ms after each gap."""
    log = write_log(tmp_path / "gap.log", _cut(rec.lines, 1.5, 0.08))
    rep = Replay(start="flying")
    spreads: dict[str, tuple[float | None, float | None]] = {}
    for lf in read_log(log):
        if rep.t0 is None:
            rep.t0 = lf.frame.timestamp
        if rep.frame(lf) is None:
            continue
        t = lf.frame.timestamp - rep.t0
        key = "before" if t < 1.5 else "after" if t > 1.59 else None
        if key and (key == "before" or key not in spreads):
            spreads[key] = rep.feed.ekf.encoder_time_sigma()
    for before, after in zip(spreads["before"], spreads["after"], strict=True):
        assert before is not None and after is not None
        assert after > 0.8 * before, spreads


def test_the_daemons_frame_path_restarts_after_a_gap_as_replay(
        rec: Recording, tmp_path: Path) -> None:
    """The daemon's path (``FrameEstimator.frame_code``) on a log with 0.5 s cut out restarts
    at the same frame as replay and publishes its states bit for bit, x and ψ carried on
    by the encoders alike."""
    log = write_log(tmp_path / "gap.log", _cut(rec.lines, 1.5, 0.5))
    rep = Replay(start="flying")
    want = [(r.t_frame, r.state.tobytes()) for r in _rows(rep, log)]
    est, got = _daemon_path(log)
    assert est.feed.counts["gap_restarts"] == rep.feed.counts["gap_restarts"] == 1
    assert got == want
