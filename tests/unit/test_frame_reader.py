"""The receive loops' readers (krang_hw.frame_reader) give the frames python-can's own
receive would: on the socket pair against ``PairBus.recv`` + ``from_message``; the
SocketCAN reader's parsing (struct can_frame and the kernel's SO_TIMESTAMPNS stamp) on a
UDP socket, which stamps its datagrams the same way, since this kernel has no CAN (the
real vcan0 comparison is tests/hil/test_drivers_on_vcan.py)."""

from __future__ import annotations

import socket
import struct
import time

import can
import pytest

from krang_hw.frame_reader import (
    CANFD_MTU,
    NOT_MODELLED,
    SO_TIMESTAMPNS,
    SocketcanReader,
    frame_reader,
    from_message,
)
from krang_hw.frames import Frame
from krang_hw.pair_bus import bus_pair

CAN_EFF_FLAG, CAN_RTR_FLAG, CAN_ERR_FLAG = 0x80000000, 0x40000000, 0x20000000


def can_frame(can_id: int, data: bytes) -> bytes:
    """linux/can.h struct can_frame: id, len, 3 bytes (pad, res0, len8_dlc), 8 data."""
    return struct.pack("=IB3x8s", can_id, len(data), data.ljust(8, b"\0"))


def test_pair_reader_gives_what_python_cans_recv_gives() -> None:
    a, b = bus_pair("reader")
    try:
        sent = [Frame(0x2E3, bytes([i, 2, 3, 4, 5, 6]), 0.0) for i in range(20)]
        sent += [Frame(0x040, b"", 0.0), Frame(0x7FF, bytes(8), 0.0)]
        for f in sent:
            a.send(can.Message(arbitration_id=f.can_id, data=f.data, is_extended_id=False))
            a.send(can.Message(arbitration_id=f.can_id, data=f.data, is_extended_id=False))
        read = frame_reader(b)
        for _ in sent:
            ours = read(1.0)
            theirs = from_message(b.recv(timeout=1.0))
            assert isinstance(ours, Frame) and theirs is not None
            assert (ours.can_id, ours.data) == (theirs.can_id, theirs.data)
            assert 0.0 < ours.timestamp <= theirs.timestamp < ours.timestamp + 0.1
        t = time.monotonic()
        assert read(0.02) is None
        assert time.monotonic() - t >= 0.02
    finally:
        a.shutdown()
        b.shutdown()


def test_pair_reader_hands_records_on_and_flags_ids_no_classic_frame_has() -> None:
    a, b = bus_pair("reader-oob")
    records: list[bytes] = []
    b.on_record = records.append
    try:
        a.send_record(b"Ttruth")
        a.send_frame(0x800, bytes(8), 1.5)  # 12 bits
        a.send(can.Message(arbitration_id=0x050, data=b"\x01", is_extended_id=False))
        read = frame_reader(b)
        assert read(1.0) is NOT_MODELLED
        f = read(1.0)
        assert isinstance(f, Frame) and (f.can_id, f.data) == (0x050, b"\x01")
        assert records == [b"Ttruth"]
    finally:
        a.shutdown()
        b.shutdown()


@pytest.fixture
def udp_pair() -> tuple[socket.socket, socket.socket]:
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.connect(rx.getsockname())
    yield rx, tx
    rx.close()
    tx.close()


def test_socketcan_reader_parses_can_frames_and_the_kernel_stamp(
        udp_pair: tuple[socket.socket, socket.socket]) -> None:
    rx, tx = udp_pair
    read = SocketcanReader(rx)
    t0 = time.time()
    tx.send(can_frame(0x2E3, bytes([0x27, 0, 1, 2, 3, 4])))
    tx.send(can_frame(0x040, b""))
    tx.send(can_frame(0x123 | CAN_EFF_FLAG, bytes(8)))  # extended
    tx.send(can_frame(0x2E2 | CAN_RTR_FLAG, b""))  # remote
    tx.send(can_frame(0x004 | CAN_ERR_FLAG, bytes(8)))  # error frame
    tx.send(can_frame(0x2E3, bytes(8))[:8] + bytes(CANFD_MTU - 8))  # an FD frame's size
    f1, f2 = read(1.0), read(1.0)
    t1 = time.time()
    assert isinstance(f1, Frame) and isinstance(f2, Frame)
    assert (f1.can_id, f1.data) == (0x2E3, bytes([0x27, 0, 1, 2, 3, 4]))
    assert (f2.can_id, f2.data) == (0x040, b"")
    # the kernel's receive stamps, not the times of the reads (loopback UDP may stamp
    # two packets a few tens of µs out of order, and a VM's CPUs' clocks differ as much)
    for f in (f1, f2):
        assert t0 - 1e-3 <= f.timestamp <= t1 + 1e-3
    assert [read(1.0) for _ in range(4)] == [NOT_MODELLED] * 4
    t = time.monotonic()
    assert read(0.02) is None
    assert time.monotonic() - t >= 0.02


def test_socketcan_reader_stamp_is_the_arrival_not_the_read(
        udp_pair: tuple[socket.socket, socket.socket]) -> None:
    rx, tx = udp_pair
    tx.send(can_frame(0x050, bytes(8)))
    t_sent = time.time()
    time.sleep(0.05)
    f = SocketcanReader(rx)(1.0)
    assert isinstance(f, Frame) and abs(f.timestamp - t_sent) < 0.02


def test_socketcan_reader_errors_propagate_as_oserror(
        udp_pair: tuple[socket.socket, socket.socket]) -> None:
    rx, _ = udp_pair
    read = SocketcanReader(rx)
    rx.close()
    with pytest.raises(OSError):
        read(0.01)


def test_other_buses_read_through_python_can() -> None:
    ch = f"reader-{time.monotonic()}"
    a = can.Bus(interface="virtual", channel=ch)
    b = can.Bus(interface="virtual", channel=ch)
    try:
        a.send(can.Message(arbitration_id=0x2E9, data=b"\x01\x02", is_extended_id=False))
        a.send(can.Message(arbitration_id=0x18FF0001, data=b"", is_extended_id=True))
        read = frame_reader(b)
        f = read(1.0)
        assert isinstance(f, Frame) and (f.can_id, f.data) == (0x2E9, b"\x01\x02")
        assert read(1.0) is NOT_MODELLED
        assert read(0.01) is None
    finally:
        a.shutdown()
        b.shutdown()
