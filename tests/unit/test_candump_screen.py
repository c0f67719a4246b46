"""candump's screen format (``candump -ta can0 > file``, what people often record) replays
as its ``-l`` twin does; screen lines without a clock, or with ``-td``'s stamps relative to
the previous frame, are refused with what to record instead."""

from __future__ import annotations

import datetime
import gzip
from pathlib import Path

import pytest

from replay.bulk import read_chunks
from replay.logs import LogError, LogStats, read_log

LINES_L = ["(1765036413.842812) can0 2E3#27004A000000",
           "(1765036413.842832) can0 2E4#270000000000",
           "(1765036413.842852) can0 2E5#27000500",
           "(1765036413.843000) can0 040#0100FEFF0200003C",
           "(1765036413.843020) can0 050#0A00F4FF10270011"]


def _screen(line: str, stamp: str | None = None, extra: str = "") -> str:
    ts, itf, fr = line.split()
    cid, data = fr.split("#")
    b = bytes.fromhex(data)
    head = f" {stamp or ts}" if stamp != "" else ""
    return f"{head}  {itf}  {extra}{cid}   [{len(b)}]  " + " ".join(f"{x:02X}" for x in b)


def _frames(path: Path) -> list[tuple[float, int, bytes, bool | None]]:
    return [(lf.frame.timestamp, lf.frame.can_id, lf.frame.data, lf.tx)
            for lf in read_log(path)]


def _chunked(path: Path) -> list[tuple[float, int, bytes]]:
    out = []
    for c in read_chunks(path):
        for i in range(len(c.t)):
            out.append((float(c.t[i]), int(c.can_id[i]), bytes(c.data[i, :c.dlc[i]])))
    return out


def test_the_screen_format_reads_as_its_l_twin(tmp_path: Path) -> None:
    ref = tmp_path / "l.log"
    ref.write_text("\n".join(LINES_L) + "\n")
    ta = tmp_path / "ta.log.gz"
    with gzip.open(ta, "wt") as f:
        f.write("\n".join(_screen(ln) for ln in LINES_L) + "\n")
    assert _frames(ta) == _frames(ref)
    assert _chunked(ta) == _chunked(ref)  # the batched replay's reader too


def test_local_dates_flags_remote_and_fd_frames(tmp_path: Path) -> None:
    t0 = datetime.datetime(2025, 12, 6, 15, 53, 33, 842812)
    lines = [_screen(LINES_L[0], f"({t0:%Y-%m-%d %H:%M:%S.%f})"),  # -tA
             _screen(LINES_L[1], "(1765036413.842832)", "RX - -  "),  # -x
             _screen(LINES_L[2], "(1765036413.842852)", "TX - -  "),
             " (1765036413.842900)  can0  2E3   [0]  remote request",
             " (1765036413.842950)  can0  2E3  [06]  27 00 4A 00 00 00",  # CAN FD
             " (1765036413.843000)  can0  12345678   [2]  01 02"]  # 29-bit
    p = tmp_path / "x.log"
    p.write_text("\n".join(lines) + "\n")
    st = LogStats()
    got = [(lf.frame.timestamp, lf.frame.can_id, lf.tx) for lf in read_log(p, st)]
    assert got == [(t0.timestamp(), 0x2E3, None), (1765036413.842832, 0x2E4, False),
                   (1765036413.842852, 0x2E5, True)]
    assert (st.error_frames, st.not_classic, st.bad_lines) == (1, 2, 0)


def test_no_clock_or_delta_stamps_are_refused_with_what_to_record(tmp_path: Path) -> None:
    bare = tmp_path / "bare.log"
    bare.write_text("\n".join(_screen(ln, "") for ln in LINES_L) + "\n")
    with pytest.raises(LogError, match=r"without timestamps.*candump -l"):
        read_log(bare)
    deltas = [0.0, 0.00002, 0.00002, 0.000148, 0.00002] * 4
    td = tmp_path / "td.log"
    td.write_text("\n".join(_screen(LINES_L[i % 5], f"({d:011.6f})")
                            for i, d in enumerate(deltas)) + "\n")
    for reader in (read_log, read_chunks):
        with pytest.raises(LogError, match="candump -td"):
            reader(td)
    # -tz: from the first frame, going forward: fine
    tz = tmp_path / "tz.log"
    tz.write_text("\n".join(_screen(LINES_L[i % 5], f"({i * 2e-4:011.6f})")
                            for i in range(20)) + "\n")
    assert len(_frames(tz)) == 20
