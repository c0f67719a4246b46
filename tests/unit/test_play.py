"""krang play: a log's frames onto a bus in order, with their spacing scaled."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import can
import pytest

from krang_hw.frames import Frame
from replay.logs import LogFrame, read_log
from replay.play import play, schedule


def _log(tmp_path: Path) -> Path:
    f = tmp_path / "drive.log"
    lines = [f"({1700000000.0 + 0.01 * i:.6f}) vcan0 {0x2E3 + (i % 2):03X}#27000{i % 10}000000"
             for i in range(50)]
    lines.insert(10, "garbage line")
    f.write_text("\n".join(lines) + "\n")
    return f


def test_the_schedule_keeps_the_spacing_scaled_and_order() -> None:
    frames = [LogFrame(Frame(0x40, b"", 10.0 + t), tx) for t, tx in
              ((0.0, False), (0.5, True), (0.4, False), (1.0, False))]
    got = list(schedule(frames, speed=2.0))
    assert [round(at, 9) for at, _ in got] == [0.0, 0.25, 0.2, 0.5]
    assert [round(at, 9) for at, _ in schedule(frames, rx_only=True)] == [0.0, 0.4, 1.0]
    with pytest.raises(ValueError):
        list(schedule(frames, speed=0))


def test_played_frames_arrive_in_order_with_their_timing(tmp_path: Path) -> None:
    log = _log(tmp_path)
    ch = f"play-{time.monotonic_ns()}"
    tx = can.Bus(interface="virtual", channel=ch)
    rx = can.Bus(interface="virtual", channel=ch)
    got: list[can.Message] = []

    def listen() -> None:
        while len(got) < 50:
            m = rx.recv(timeout=2.0)
            if m is None:
                return
            got.append(m)

    th = threading.Thread(target=listen)
    th.start()
    counts = play(tx, read_log(log), speed=5.0)
    th.join()
    tx.shutdown()
    rx.shutdown()
    assert counts["sent"] == 50 and counts["errors"] == 0
    want = [lf.frame for lf in read_log(log)]
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(f.can_id, f.data) for f in want]
    span = got[-1].timestamp - got[0].timestamp
    assert span == pytest.approx(0.49 / 5.0, abs=0.03)  # 0.49 s of log at 5x
