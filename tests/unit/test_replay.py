"""`krang replay` on candump logs of the virtual Krang driving in closed loop (frames stamped
with per-drive latency and spread, as on a real bus), cut to start mid-drive: the estimate
converges from a flying start, two replays are identical, outputs open, bad input gives one
line and a status, never a traceback."""

from __future__ import annotations

import gzip
import json
import math
from pathlib import Path

import numpy as np
import pytest

from krang_hw.cli import main
from tests.unit.drive_log import DRIVE_AND_TURN, T0, record, truth_at, write_log

STATE = ("x", "psi", "phi", "xdot", "psidot", "phidot")
COLUMNS = ("t,x,psi,phi,xdot,psidot,phidot,sigma_x,sigma_psi,sigma_phi,sigma_xdot,"
           "sigma_psidot,sigma_phidot")


@pytest.fixture(scope="module")
def drive() -> tuple[list[str], np.ndarray]:
    """5 s: accelerating to 1.5 m/s from 0.2 s, turning at 0.8 rad/s from 1 s."""
    return record(5.0, DRIVE_AND_TURN)


def _stamp(line: str) -> float:
    return float(line[1:line.index(")")])


@pytest.fixture(scope="module")
def cut_log(drive: tuple[list[str], np.ndarray], tmp_path_factory: pytest.TempPathFactory
            ) -> Path:
    """The log from 3 s on: the robot at 0.7 m/s and 0.8 rad/s, no standstill in it."""
    lines, _ = drive
    d = tmp_path_factory.mktemp("replay")
    return write_log(d / "mid-drive.log.gz", [ln for ln in lines if _stamp(ln) >= T0 + 3.0])


def _replay(log: Path, tmp: Path, name: str, *extra: str) -> tuple[int, Path]:
    out = tmp / f"{name}.csv"
    rc = main(["replay", str(log), "--csv", str(out), "-q", *extra])
    return rc, out


def test_flying_start_mid_drive_converges(cut_log: Path, drive: tuple[list[str], np.ndarray],
                                          tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    rc, out = _replay(cut_log, tmp_path, "a")
    assert rc == 0
    assert out.read_text().splitlines()[0].startswith(COLUMNS + ",")
    d = np.genfromtxt(out, delimiter=",", names=True)
    with gzip.open(cut_log, "rt") as f:
        t0 = _stamp(f.readline())
    truth = truth_at(drive[1], t0 + d["t"])
    est = np.column_stack([d[c] for c in STATE])
    err = est - truth
    err[:, :2] -= err[0, :2]  # x and ψ are relative to where the filter started
    assert truth[0, 3] > 0.5 and abs(truth[0, 4]) > 0.5  # it really started in motion
    after = d["t"] >= d["t"][0] + 0.2  # 0.2 s after the first frame
    phi_err = np.abs(err[after, 2]).max() / (math.pi / 180)
    xd_err = np.abs(err[after, 3]).max()
    print(f"\nflying start at {truth[0, 3]:.2f} m/s, {truth[0, 4]:.2f} rad/s: from 0.2 s on "
          f"|φ err| ≤ {phi_err:.3f}°, |ẋ err| ≤ {xd_err * 100:.2f} cm/s, "
          f"|x err| ≤ {np.abs(err[:, 0]).max() * 100:.2f} cm")
    assert phi_err < 0.2
    assert xd_err < 0.02
    assert np.abs(err[:, 0]).max() < 0.01
    # within its own σ, mostly: the covariance says how little is known at the start
    z = np.abs(err[after, 2]) / d["sigma_phi"][after]
    assert np.mean(z < 3.0) > 0.95
    summary = capsys.readouterr().err
    assert "filter start: flying" in summary
    assert ("no start-up in the log for the left and right drives: constants from the "
            "configuration") in summary


def test_two_replays_give_identical_csvs(cut_log: Path, tmp_path: Path) -> None:
    _, a = _replay(cut_log, tmp_path, "a")
    _, b = _replay(cut_log, tmp_path, "b")
    assert a.read_bytes() == b.read_bytes()


def test_mcap_output_and_report(cut_log: Path, tmp_path: Path) -> None:
    from mcap.reader import make_reader

    out = tmp_path / "re.mcap"
    rc = main(["replay", str(cut_log), "--out", str(out), "--report", str(tmp_path / "rep"),
               "-q", "--to", "1.0"])
    assert rc == 0
    counts: dict[str, int] = {}
    with out.open("rb") as f:
        for _schema, channel, _msg in make_reader(f).iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
    assert 980 <= counts["/state"] <= 1000  # 1 kHz for 1 s
    assert counts["/innovations"] >= 3 * counts["/state"]  # gyro, accel, both encoders
    assert 9 <= counts["/health"] <= 11
    for f in ("index.html", "states.png", "nis.png", "bus.png"):
        assert (tmp_path / "rep" / f).stat().st_size > 1000


def test_garbage_lines_and_foreign_frames_are_counted(drive: tuple[list[str], np.ndarray],
                                                     tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]
                                                     ) -> None:
    lines = [ln for ln in drive[0] if _stamp(ln) >= T0 + 3.0][:6000]
    lines[100:100] = ["not a frame at all", "(12.5) can0 2E3#ZZ", "(1.0) can0",
                      "(inf) can0 2E3#27004A000000", "(nan) can0 050#0A00F4FF10270011"]
    lines[200:200] = [f"({_stamp(lines[200]):.6f}) can0 123#0102"]  # another device's
    log = write_log(tmp_path / "noisy.log", lines)
    for extra in ((), ("--out", str(tmp_path / "noisy.mcap"))):  # batched, frame by frame
        rc, _ = _replay(log, tmp_path, "noisy", *extra)
        err = capsys.readouterr().err
        assert rc == 0
        assert "skipped: 5 lines that are not frames" in err
        assert "Traceback" not in err


def test_truncated_gzip_replays_what_is_there(cut_log: Path, tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    data = cut_log.read_bytes()
    cut = tmp_path / "cut.log.gz"
    cut.write_bytes(data[: len(data) // 2])
    rc, out = _replay(cut, tmp_path, "cut")
    err = capsys.readouterr().err
    assert rc == 0
    assert "warning: cut.log.gz: the gzip stream ends early" in err
    assert len(out.read_text().splitlines()) > 100


@pytest.mark.parametrize(("content", "name", "message", "status"), [
    (None, "missing.log", "no such file", 2),
    (b"whatever", "trace.xyz", "unknown log format '.xyz'", 2),
    (b"", "empty.log", "no CAN frames in it", 2),
    (b"(1.0) can0 2E3#27004A000000\n(1.001) can0 2E3#27004B000000\n", "drives.log",
     "the log needs the DMU's frames", 1),
])
def test_bad_input_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                               content: bytes | None, name: str, message: str,
                               status: int) -> None:
    p = tmp_path / name
    if content is not None:
        p.write_bytes(content)
    assert main(["replay", str(p), "-q"]) == status
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_csv_other_python_can_format(cut_log: Path, tmp_path: Path) -> None:
    """An .asc log (python-can's writer) replays like the candump one."""
    import can

    from replay.logs import read_log

    asc = tmp_path / "mid.asc"
    with can.ASCWriter(str(asc)) as w:
        for i, lf in enumerate(read_log(cut_log)):
            if i >= 12000:
                break
            w.on_message_received(can.Message(timestamp=lf.frame.timestamp,
                                              arbitration_id=lf.frame.can_id,
                                              data=lf.frame.data, is_extended_id=False))
    rc, out = _replay(asc, tmp_path, "asc")
    assert rc == 0
    assert len(out.read_text().splitlines()) > 900


def test_no_lockout_after_the_filter_is_knocked_off(cut_log: Path,
                                                    drive: tuple[list[str], np.ndarray]
                                                    ) -> None:
    """A filter that is wrong and sure of it (ẋ off by 0.3 m/s, 300σ) must not reject its
    encoders for good: after recover_after_s of gating the states they see are inflated,
    the encoders are accepted again and ẋ comes back."""
    from replay.engine import Replay
    from replay.logs import read_log

    rep = Replay()
    frames = iter(read_log(cut_log))
    for lf in frames:
        rep.frame(lf)
        if rep.t_last >= 0.5:
            break
    ekf = rep.feed.ekf
    ekf.x[3] += 0.3
    t_knock = rep.t_last
    gated_before = rep.sensors["encoder_left"].gated
    errs = []
    for lf in frames:
        row = rep.frame(lf)
        if row is not None and row.t > t_knock + 0.5:
            t_abs = rep.t0 + row.t
            errs.append(row.state[3] - truth_at(drive[1], np.array([t_abs]))[0, 3])
        if rep.t_last > t_knock + 0.8:
            break
    gated = rep.sensors["encoder_left"].gated - gated_before
    assert ekf.recoveries["encoder_left"] + ekf.recoveries["encoder_right"] >= 1
    assert gated <= 40  # at 1 kHz: gated for at most recover_after_s (30 ms) in a row, once
    assert np.abs(errs).max() < 0.02  # ẋ within 2 cm/s 0.5 s after
    assert ekf.health(ekf.t)["recovering"]


def test_compare_against_a_reference_csv(cut_log: Path, drive: tuple[list[str], np.ndarray],
                                         tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    """--compare with a motion-capture-like reference: the simulator's truth as a CSV."""
    with gzip.open(cut_log, "rt") as f:
        t0 = _stamp(f.readline())
    truth = drive[1]
    ref = tmp_path / "truth.csv"
    sel = truth[:, 0] >= t0
    np.savetxt(ref, np.column_stack([truth[sel, 0] - t0, truth[sel, 1:]]), delimiter=",",
               header="t,x,psi,phi,xdot,psidot,phidot", comments="")
    rc, out = _replay(cut_log, tmp_path, "c", "--compare", str(ref))
    err = capsys.readouterr().err
    assert rc == 0
    line = next(ln for ln in err.splitlines() if ln.startswith("RMSE vs truth.csv"))
    rmse = {k: float(v) for k, v in
            (p.split()[:2] for p in line.split(": ", 1)[1].split(", "))}
    assert rmse["phi"] < math.radians(0.05) and rmse["xdot"] < 0.005
    assert (tmp_path / "compare.png").stat().st_size > 1000
    # against itself: zero
    rc = main(["replay", str(cut_log), "-q", "--compare", str(out)])
    line = next(ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("RMSE"))
    assert all(float(p.split()[1]) == 0.0 for p in line.split(": ", 1)[1].split(", "))


def test_compare_against_an_mcaps_state(cut_log: Path, tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    """--compare with an MCAP's /state (a daemon's log, or another replay's --out): its
    times are on the frame clock, the replay's from its first frame; the replay against its
    own --out is exactly zero, and each states its t on the frame clock, as the daemon."""
    mc = tmp_path / "r.mcap"
    assert main(["replay", str(cut_log), "-q", "--out", str(mc)]) == 0
    with gzip.open(cut_log, "rt") as f:
        t0 = _stamp(f.readline())
    from mcap.reader import make_reader

    with mc.open("rb") as fh:
        first = json.loads(next(make_reader(fh).iter_messages(topics=["/state"]))[2].data)
    assert first["t"] > t0  # the frame clock
    capsys.readouterr()
    assert main(["replay", str(cut_log), "-q", "--compare", str(mc)]) == 0
    line = next(ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("RMSE"))
    vals = [float(p.split()[1]) for p in line.split(": ", 1)[1].split(", ")]
    assert len(vals) == 6 and all(v == 0.0 for v in vals), line


def test_the_report_series_stays_bounded_and_spans_the_log(cut_log: Path,
                                                            monkeypatch: pytest.MonkeyPatch
                                                            ) -> None:
    from replay import engine
    from replay.logs import read_log

    monkeypatch.setattr(engine, "MAX_SERIES", 40)
    rep = engine.Replay()
    rep.run(read_log(cut_log))
    assert rep.rows > 1000 and len(rep.series) <= 41
    assert rep.series[0].t < 0.1 and rep.series[-1].t > rep.t_last - 0.5
    # the time bins of every statistic too: merged, wider, and nothing lost
    monkeypatch.setattr(engine, "MAX_BINS", 8)
    rep = engine.Replay()
    rep.run(read_log(cut_log))
    for stat in (*rep.sensors.values(), rep.bins_bits):
        bins = stat.bins if isinstance(stat, engine.SensorStats) else stat
        if isinstance(stat, engine.SensorStats) and not stat.updates:
            continue
        t, _ = bins.series()
        assert len(t) <= 8 and bins.width >= engine.BIN_S * 2
        assert t[0] < 0.5 and t[-1] + bins.width > rep.t_last
    enc = rep.sensors["encoder_left"]
    assert enc.bins.series()[1][:, 0].sum() == enc.updates
    assert rep.bins_bits.series()[1][:, 0].sum() == sum(s.bits for s in rep.ids.values())
