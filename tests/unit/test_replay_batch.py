"""The batched replay (``replay.bulk`` reading, ``replay.batch``'s compiled loop) against the
frame-by-frame one (``read_log`` + ``Replay.frame``, the daemon's path): the same frames
read with the same counts, the same estimates bit for bit and the same summary, on logs
that take every way the compiled loop hands back to Python (garbage, SDO, foreign,
extended, FD and malformed frames, a drive fault, the filter's start, lockout recoveries,
a slip, a shove, --from/--to)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from krang_hw.app.bus_recorder import BusTiming, Slip
from krang_hw.app.config import KrangConfig
from krang_hw.sim.plant import Push
from replay.bulk import clock_steps_from_counter, read_chunks
from replay.engine import Replay, Row
from replay.logs import LogStats, read_log
from tests.unit.drive_log import DRIVE_AND_TURN, record, write_log


def _stamp(line: str) -> float:
    return float(line[1:line.index(")")])


@pytest.fixture(scope="module")
def lines() -> list[str]:
    """4 s of driving and turning, a 70 N shove from the side at 2 s and the left wheel
    slipping at 3 s; frames with real-bus timing."""
    rec = record(4.0, DRIVE_AND_TURN, (Push(2.0, 0.2, (0.0, 0.0, 70.0)),), seed=5,
                 timing=BusTiming(ready_spread_s=2e-4), slip=Slip(3.0, 0.3, 0.4, "left"))
    return rec.lines


def _noisy(lines: list[str]) -> list[str]:
    """The log with everything the compiled decoder does not decode itself mixed in."""
    out = list(lines)
    t = _stamp(out[3000])

    def at(k: int, body: str, suffix: str = "") -> None:
        out.insert(k, f"({_stamp(out[k]):.6f}) can0 {body}{suffix}")

    at(100, "123#0102")  # another device's
    at(200, "5A0#4B41600027000000")  # an SDO response of the left drive
    at(300, "1ABCDEF0#0102")  # extended ID
    at(400, "2E3##1AABBCCDDEEFF00112233")  # CAN FD
    at(500, "040#0102")  # a DMU half too short: malformed
    at(600, "2E3#2700")  # a position TPDO too short: malformed
    at(700, "2E2#R")  # a remote request
    at(800, "20000080#0000000000000000")  # an error frame
    at(900, "2E9#8F0078C8", " T")  # direction given
    out.insert(1000, "not a frame at all")
    out.insert(1001, "")
    out.insert(1002, f"({t:.6f})\tcan0 2E5#27000500")  # odd spacing: Python parses it
    out.insert(1003, f"({t:.6f}) can0 2e5#27000500\r")  # lower case, CRLF
    # the left drive reports FAULT in one position TPDO (statusword 0x0008), then recovers
    k = next(i for i in range(5000, len(out)) if " 2E3#" in out[i])
    head, data = out[k].split("#")
    out[k] = head + "#0800" + data[4:]
    return out


def _frames_of(chunks: list) -> list[tuple[float, int, bytes, int]]:
    rows = []
    for ch in chunks:
        for i in range(ch.n):
            data = bytes(ch.data[i, :ch.dlc[i]])
            rows.append((float(ch.t[i]), int(ch.can_id[i]), data, int(ch.tx[i]),
                         int(ch.seq[i])))
    return rows


def test_bulk_reader_gives_the_frames_and_counts_of_read_log(lines: list[str],
                                                             tmp_path: Path) -> None:
    log = write_log(tmp_path / "noisy.log", _noisy(lines[:20000]))
    st_a, st_b = LogStats(), LogStats()
    a = [(lf.frame.timestamp, lf.frame.can_id, lf.frame.data,
          -1 if lf.tx is None else int(lf.tx), lf.seq) for lf in read_log(log, st_a)]
    b = _frames_of(list(read_chunks(log, st_b)))
    assert a == b
    assert [r[4] for r in a] == list(range(len(a)))  # numbered in file order
    assert (st_a.frames, st_a.bad_lines, st_a.error_frames, st_a.bad_examples) == (
        st_b.frames, st_b.bad_lines, st_b.error_frames, st_b.bad_examples)
    assert st_a.bad_lines == 1 and st_a.error_frames == 2 and st_a.not_classic == 2


def _both(log: Path, config: KrangConfig | None = None, start: str = "flying",
          shifts: dict[int, float] | None = None, **run: float) -> tuple[tuple, tuple]:
    results = []
    for batched in (False, True):
        rep = Replay(config, start=start, clock_shifts=shifts)
        rows: list[tuple] = []

        def on_row(r: Row, rows: list[tuple] = rows) -> None:
            rows.append((r.t, r.t_frame, r.state.tobytes(), r.sigma.tobytes(), r.ok,
                         r.torque_source))

        if batched:
            rep.run_batched(read_chunks(log), on_rows=lambda b: [
                on_row(b.row(k)) for k in range(len(b))], **run)  # type: ignore[arg-type]
        else:
            rep.run(read_log(log), on_row=on_row, **run)  # type: ignore[arg-type]
        series = [(r.t, r.state.tobytes()) for r in rep.series]
        results.append((rows, rep.summary(), series, rep.feed.ekf.P.tobytes()))
    return results[0], results[1]


def _clock_back(lines: list[str], at_s: float, step_s: float) -> list[str]:
    """The log with the host's clock stepped back by ``step_s`` at ``at_s`` s of it."""
    t0, out = _stamp(lines[0]), []
    for ln in lines:
        t = _stamp(ln)
        if t - t0 >= at_s:
            ln = f"({t - step_s:.6f})" + ln[ln.index(")") + 1:]
        out.append(ln)
    return out


@pytest.mark.parametrize("case", ["clean", "noisy", "window", "stand", "tight", "clock_back",
                                  "clock_forward"])
def test_batched_replay_is_bit_identical(case: str, lines: list[str], tmp_path: Path) -> None:
    cfg, start, run, shifts = None, "flying", {}, None
    src = lines
    if case == "noisy":
        src = _noisy(lines)
    elif case == "window":
        run = {"t_from": 0.7, "t_to": 3.2}
    elif case == "stand":  # standing data at first: the auto start takes them
        src = _noisy(lines)
        start = "auto"
    elif case == "tight":  # a tight gate: lockout recoveries, push alarms
        cfg = KrangConfig.default()
        cfg.tables["estimator"].update(gate_probability=0.99, recover_after_s=0.004,
                                       encoder_time_sigma_s=[2e-5, 2e-5],
                                       push_alarm_probability=0.01)
    elif case == "clock_back":  # the host's clock 0.5 s back at 2 s: re-dated, not lost
        src = _clock_back(lines, 2.0, 0.5)
    elif case == "clock_forward":  # 0.3 s forward at 2 s: told by the DMU's counter
        src = _clock_back(lines, 2.0, -0.3)
    log = write_log(tmp_path / f"{case}.log", src)
    if case == "clock_forward":
        shifts = clock_steps_from_counter(log)
    (rows_a, sum_a, ser_a, p_a), (rows_b, sum_b, ser_b, p_b) = _both(log, cfg, start, shifts,
                                                                     **run)
    assert len(rows_a) > 2000
    assert rows_a == rows_b
    assert sum_a == sum_b
    assert ser_a == ser_b
    assert p_a == p_b
    if case == "noisy":
        assert sum_a["malformed"] and sum_a["frames"]["foreign"] and sum_a["frames"][
            "sdo_response"]
        assert sum_a["feed"]["other"] > 0
    if case == "tight":
        rec = sum(d["recoveries"] for d in sum_a["sensors"].values())
        assert rec > 0 and sum_a["push_alarms"] > 0
    if case == "window":
        t = np.array([r[0] for r in rows_a])
        assert t[0] >= 0.7 and t[-1] <= 3.2
    if case in ("clock_back", "clock_forward"):
        (step,) = sum_a["clock_steps"]
        assert step["at_s"] == pytest.approx(2.0, abs=2e-3)
        assert step["step_s"] == pytest.approx(-0.5 if case == "clock_back" else 0.3, abs=2e-3)
        t = np.array([r[1] for r in rows_a])  # the estimator's times go on, none lost
        assert np.all(np.diff(t) > 0) and np.max(np.diff(t)) < 3e-3
        rows_c, sum_c, _, _ = _both(write_log(tmp_path / "plain.log", lines))[0]
        assert abs(len(rows_a) - len(rows_c)) <= 2 and sum_c["clock_steps"] == []
        phi_a = np.frombuffer(b"".join(r[2] for r in rows_a[-1000:]), float).reshape(-1, 6)
        phi_c = np.frombuffer(b"".join(r[2] for r in rows_c[-1000:]), float).reshape(-1, 6)
        assert np.max(np.abs(phi_a[:, 2] - phi_c[:, 2])) < 1e-4  # rad: φ as without the step


def test_slip_and_start_are_seen(lines: list[str], tmp_path: Path) -> None:
    """The log's own events happen in the batched run: the filter starts flying, the slip
    is detected, the shove raises the push alarm."""
    rep = Replay()
    rep.run_batched(read_chunks(write_log(tmp_path / "a.log", lines)))
    s = rep.summary()
    assert s["start_kind"] == "flying" and s["started_at_s"] < 0.5
    assert rep.feed.ekf.slips["encoder_left"] >= 1
    assert s["push_alarms"] >= 1
    assert s["rows"] > 3500
    assert abs(s["duration_s"] - (_stamp(lines[-1]) - _stamp(lines[0]))) < 1e-9


def test_cli_csv_is_the_same_batched_and_frame_by_frame(lines: list[str],
                                                        tmp_path: Path) -> None:
    """`krang replay --csv` runs batched; with `--out` (every update's innovation) frame by
    frame: the two CSV files are byte-identical."""
    from krang_hw.cli import main

    log = write_log(tmp_path / "drive.log.gz", _noisy(lines))
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    assert main(["replay", str(log), "--csv", str(a), "-q"]) == 0
    assert main(["replay", str(log), "--csv", str(b), "--out", str(tmp_path / "b.mcap"),
                 "-q"]) == 0
    assert a.read_bytes() == b.read_bytes()
    assert len(a.read_text().splitlines()) > 3000


def test_cli_re_dates_a_candump_log_whose_clock_stepped_forward(
        lines: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """`krang replay` of a candump log with the host's clock 0.3 s forward at 2 s: the
    DMU's counter tells the step, the CLI says so, and the estimates go on 1 ms apart."""
    from krang_hw.cli import main

    log = write_log(tmp_path / "fwd.log", _clock_back(lines, 2.0, -0.3))
    out = tmp_path / "fwd.csv"
    assert main(["replay", str(log), "--csv", str(out), "-q"]) == 0
    assert re.search(r"the host's clock stepped \+(299\.9|300\.[01]) ms at 2\.0",
                     capsys.readouterr().err)
    t = np.genfromtxt(out, delimiter=",", names=True)["t"]
    assert np.max(np.diff(t)) < 3e-3
