"""Proves the SocketCAN test bed: python-can's socketcan bus on vcan0 sends and receives with
kernel timestamps, and can-utils (cansend, candump) interoperate with it as outside clients."""

from __future__ import annotations

import subprocess
import time

import can
import pytest

pytestmark = pytest.mark.hil


def _bus(channel: str) -> can.BusABC:
    return can.Bus(interface="socketcan", channel=channel, receive_own_messages=False)


def test_python_can_roundtrip_with_kernel_timestamps(vcan_channel: str) -> None:
    with _bus(vcan_channel) as tx, _bus(vcan_channel) as rx:
        before = time.time()
        for i in range(20):
            tx.send(can.Message(arbitration_id=0x2E0 + i % 7, data=bytes([i, 0xAA, 0x55]),
                                is_extended_id=False))
        got = [rx.recv(timeout=2.0) for _ in range(20)]
        after = time.time()
    assert all(m is not None for m in got)
    msgs = [m for m in got if m is not None]
    assert [m.data[0] for m in msgs] == list(range(20))
    assert [m.arbitration_id for m in msgs] == [0x2E0 + i % 7 for i in range(20)]
    stamps = [m.timestamp for m in msgs]
    # Kernel receive timestamps (SO_TIMESTAMP): wall clock, inside the send window, ordered.
    assert all(before - 0.5 <= t <= after + 0.5 for t in stamps)
    assert stamps == sorted(stamps)


def test_interfaces_are_separate_buses(vcan_pair: tuple[str, str]) -> None:
    a, b = vcan_pair
    with _bus(a) as tx, _bus(b) as rx:
        tx.send(can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False))
        assert rx.recv(timeout=0.3) is None


def test_cansend_reaches_python_can(vcan_channel: str) -> None:
    with _bus(vcan_channel) as rx:
        subprocess.run(["cansend", vcan_channel, "2E5#0100FEFF"], check=True, timeout=10)
        msg = rx.recv(timeout=3.0)
    assert msg is not None
    assert msg.arbitration_id == 0x2E5
    assert bytes(msg.data) == bytes.fromhex("0100FEFF")


def test_candump_sees_python_can(vcan_channel: str, hil_scale: float) -> None:
    dump = subprocess.Popen(["candump", "-L", "-n", "3", vcan_channel],
                            stdout=subprocess.PIPE, text=True)
    try:
        time.sleep(0.5 * hil_scale)  # let candump bind before we send
        with _bus(vcan_channel) as tx:
            for i in range(3):
                tx.send(can.Message(arbitration_id=0x40, data=bytes(range(i, i + 8)),
                                    is_extended_id=False))
        out, _ = dump.communicate(timeout=10 * hil_scale)
    finally:
        dump.kill()
    lines = out.strip().splitlines()
    assert len(lines) == 3
    # candump -L: "(1700000000.123456) vcan0 040#0001020304050607"
    for i, line in enumerate(lines):
        stamp, iface, frame = line.split()
        assert iface == vcan_channel
        assert float(stamp.strip("()")) > 0
        assert frame == "040#" + bytes(range(i, i + 8)).hex().upper()


def _held(cfg_toml: str, channel: str, n: int) -> int:
    """Frames a reader that reads nothing while ``n`` are sent still gets afterwards."""
    from krang_hw.app.config import KrangConfig

    reader = KrangConfig.loads(f'[bus]\nchannel = "{channel}"\n{cfg_toml}').open_bus()
    try:
        with _bus(channel) as tx:
            for i in range(n):
                tx.send(can.Message(arbitration_id=0x2E3, data=i.to_bytes(4, "little"),
                                    is_extended_id=False))
        got = []
        while (m := reader.recv(timeout=0.2)) is not None:
            got.append(int.from_bytes(m.data, "little"))
    finally:
        reader.shutdown()
    assert got == list(range(len(got)))  # in order; a full buffer drops the newest
    return len(got)


def test_the_receive_buffer_holds_a_stalled_readers_frames(vcan_channel: str) -> None:
    """[bus] receive_buffer_kb (4096 by default, root here): 10,000 frames, 1.4 s of
    Krang's 7,000 frames/s, wait in the kernel for a reader that is held up; the kernel's
    default buffer kept 278 (40 ms)."""
    n = 10_000
    big = _held("", vcan_channel, n)
    small = _held("receive_buffer_kb = 0", vcan_channel, n)
    print(f"held of {n}: {big} with 4096 KiB, {small} with the default buffer")
    assert big == n
    assert small < n // 2
