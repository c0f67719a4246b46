"""krang play: a log's frames onto a bus in order, with their spacing scaled."""

from __future__ import annotations

import itertools
import threading
import time
from pathlib import Path

import can
import pytest

from krang_hw.app.frame_clock import FrameClock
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


def _bus_log(tmp_path: Path, step_at: int, step_s: float) -> Path:
    """2 s of a DMU rate frame (its counter in the last byte) and a drive frame each ms; the
    recording host's clock steps by ``step_s`` before sample ``step_at``."""
    lines = []
    for k in range(2000):
        t = 1700000000.0 + 1e-3 * k + (step_s if k >= step_at else 0.0)
        lines.append(f"({t:.6f}) can0 040#00000000000000{k % 256:02X}")
        lines.append(f"({t + 3e-4:.6f}) can0 2E3#2700{k:08X}")
    f = tmp_path / f"step{step_s:+g}.log"
    f.write_text("\n".join(lines) + "\n")
    return f


@pytest.mark.parametrize("step_s", [0.3, -1.0])
def test_the_recording_hosts_clock_steps_are_not_played(tmp_path: Path, step_s: float) -> None:
    """A step forward (told by the DMU's counter) or back (by the stamps) of the recording
    host's clock: the played spacing goes on 1 ms a sample through it; as stamped, the bus
    would fall silent for 0.3 s, or get a second of frames at once."""
    from replay.play import _clock_steps

    log = _bus_log(tmp_path, 1000, step_s)
    own, shifts = _clock_steps(str(log))
    if step_s > 0:
        assert list(shifts.values()) == [pytest.approx(step_s, abs=1e-5)]
    at = [a for a, _ in schedule(read_log(log), clock=FrameClock(own), shifts=shifts)]
    # when each goes out: a frame due earlier than the one before goes at once (the two
    # after a step back, before it is confirmed, keep their stamps)
    sent = list(itertools.accumulate(at, max))
    assert max(b - a for a, b in itertools.pairwise(sent)) < 2e-3
    assert sent[-1] == pytest.approx(1.9993, abs=3e-3)
    raw = list(itertools.accumulate((a for a, _ in schedule(read_log(log))), max))
    assert max(b - a for a, b in itertools.pairwise(raw)) == pytest.approx(
        max(step_s, 0.0) + 7e-4, abs=1e-5)  # as stamped: the 0.3 s of silence
