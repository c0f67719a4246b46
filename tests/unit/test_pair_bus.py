"""The socket-pair bus (``krang run --sim``): frames both ways with the sender's clock,
out-of-band records to the callback only, a closed peer reported."""

from __future__ import annotations

import time

import can
import pytest

from krang_hw.pair_bus import _FRAME, MAX_BATCH, bus_pair


def test_frames_both_ways_stamped_at_send_and_records_kept_apart() -> None:
    a, b = bus_pair("t")
    records: list[bytes] = []
    b.on_record = records.append
    try:
        t0 = time.time()
        a.send(can.Message(arbitration_id=0x2E3, data=b"\x27\x00\x01\x02\x03\x04",
                           is_extended_id=False))
        a.send_record(b"T-truth")
        a.send(can.Message(arbitration_id=0x40, data=b"", is_extended_id=False))
        m1, m2 = b.recv(timeout=1.0), b.recv(timeout=1.0)
        assert (m1.arbitration_id, bytes(m1.data)) == (0x2E3, b"\x27\x00\x01\x02\x03\x04")
        assert (m2.arbitration_id, bytes(m2.data)) == (0x40, b"")
        assert t0 <= m1.timestamp <= m2.timestamp <= time.time()
        assert records == [b"T-truth"]
        assert b.recv(timeout=0.01) is None
        b.send(can.Message(arbitration_id=0x2E2, data=b"\x8f\x00\x00\x00",
                           is_extended_id=False))
        assert a.recv(timeout=1.0).arbitration_id == 0x2E2
        with pytest.raises(ValueError):
            a.send_record(b"F is a frame")
    finally:
        a.shutdown()
    with pytest.raises(can.CanOperationError, match="closed"):
        b.recv(timeout=1.0)
    assert b.closed_by_peer
    b.shutdown()


def test_a_frame_keeps_its_stamp_and_its_arrival_is_the_send_instant() -> None:
    """The virtual Krang stamps a frame with when its step was due; the daemon's latency
    starts at the frame's arrival (the send), as a kernel's receive stamp would."""
    a, b = bus_pair("t")
    try:
        due = time.time() - 0.5  # a sender half a second behind its schedule
        t0 = time.time()
        a.send_frame(0x2E3, b"\x27\x00\x01\x02\x03\x04", due)
        t1 = time.time()
        f = b.recv_frame(1.0)
        assert f.timestamp == due
        assert t0 <= b.arrival <= t1
        a.send(can.Message(timestamp=due, arbitration_id=0x40, data=b"",
                           is_extended_id=False))
        m = b.recv(timeout=1.0)
        assert m.timestamp == due and t1 <= b.arrival <= time.time()
    finally:
        a.shutdown()
        b.shutdown()


def test_a_steps_frames_in_one_datagram_come_out_one_by_one_in_order() -> None:
    """``send_frames``: the virtual Krang's step in one datagram (MAX_BATCH frames at most
    each); the reader still gets one frame per call, in the order sent, each with the
    step's stamp, then nothing; a record sent after the batch comes after its frames."""
    a, b = bus_pair("t")
    records: list[bytes] = []
    b.on_record = records.append
    try:
        step = [(0x40, bytes(6)), (0x50, b"\x01\x02"), (0x2E3, b"\x27\x00\x01\x02\x03\x04")]
        many = [(0x100 + i, bytes([i])) for i in range(MAX_BATCH + 6)]
        t0 = time.time()
        a.send_frames(step, 12.5)
        a.send_record(b"T-after")
        a.send_frames(many, 13.0)
        t1 = time.time()
        got = [b.recv_frame(1.0) for _ in step]
        assert [(f.can_id, f.data, f.timestamp) for f in got] == [
            (cid, data, 12.5) for cid, data in step]
        assert t0 <= b.arrival <= t1
        assert records == []  # not read yet: it follows the batch
        rest = [b.recv_frame(1.0) for _ in many]
        assert records == [b"T-after"]
        assert [(f.can_id, f.data) for f in rest] == many
        assert b.recv_frame(0.01) is None
        m = (a.send_frames([(0x2E2, b"\x8f\x00")], 1.0), b.recv(timeout=1.0))[1]
        assert (m.arbitration_id, bytes(m.data), m.timestamp) == (0x2E2, b"\x8f\x00", 1.0)
    finally:
        a.shutdown()
        b.shutdown()


def test_the_drivers_frames_of_one_send_share_a_datagram() -> None:
    """KrangDriver over the socket pair: the two currents of a torque command in one
    datagram, each counted, tapped and received in order; a failed send counted per
    frame."""
    from krang_hw.driver import KrangDriver
    from krang_hw.frames import Frame

    a, b = bus_pair("t")
    tapped: list[tuple[int, str]] = []
    drv = KrangDriver(a, on_frame=lambda f, d: tapped.append((f.can_id, d)))
    try:
        drv._send([Frame(0x2E2, b"\x8f\x00\x10\x00", 0.0), Frame(0x2E9, b"\x8f\x00\x20\x00", 0.0)])
        d = b.sock.recv(4096)  # the one datagram, read raw
        assert len(d) == 2 * _FRAME.size
        assert [(cid, data[:n]) for _, _, cid, n, data, _ in _FRAME.iter_unpack(d)] == [
            (0x2E2, b"\x8f\x00\x10\x00"), (0x2E9, b"\x8f\x00\x20\x00")]
        assert drv.io["tx"] == 2 and tapped == [(0x2E2, "tx"), (0x2E9, "tx")]
        b.shutdown()
        drv._send([Frame(0x2E2, bytes(4), 0.0), Frame(0x2E9, bytes(4), 0.0)])
        assert drv.io["tx"] == 2 and drv.io["tx_errors"] == 2
    finally:
        a.shutdown()
