"""CAN receive path cost, natively: decode + dispatch per frame, and frames/s sustained by
the running driver with zero drops, beside python-can's bare receive loop, in one run.

    python bench/bench_can.py [CHANNEL]

With a SocketCAN CHANNEL (``vcan0``, natively) the receive of one frame is also compared
there; always on the socket pair of ``krang run --sim``.

The traffic is Krang's at 1 kHz: per millisecond 4 TPDOs per drive and the DMU's two
frames (10 frames). This machine's kernel has no CAN, so the bus is python-can's in-process
"virtual" interface, pre-filled with N frames; each reader drains it and is timed.
(Performance is never measured inside User-Mode Linux.) Target: ≥ 10,000 frames/s.
"""

from __future__ import annotations

import select
import socket
import statistics
import struct
import sys
import time
from collections.abc import Callable
from pathlib import Path

import can

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from krang_hw.amc_codec import Pdo, build_feedback
from krang_hw.app.virtual_krang import VirtualKrang
from krang_hw.dmu_codec import build_half
from krang_hw.driver import KrangDriver, from_message
from krang_hw.frame_reader import SO_TIMESTAMPNS, SocketcanReader, frame_reader
from krang_hw.frames import Frame
from krang_hw.pair_bus import bus_pair
from krang_hw.protocol import KrangProtocol

N = 100_000


def traffic(n: int) -> list[Frame]:
    out: list[Frame] = []
    i = 0
    while len(out) < n:
        for node in (0x20, 0x21):
            out.append(build_feedback(node, Pdo.STATUSWORD, 0x27))
            out.append(build_feedback(node, Pdo.POSITION, 0x27, 1000 + i))
            out.append(build_feedback(node, Pdo.VELOCITY, 0x27, 5000 - i))
            out.append(build_feedback(node, Pdo.CURRENT, 0x27, 300))
        out.append(build_half(0x40, 10, -10, 3, 0, i))
        out.append(build_half(0x50, 2000, 2100, 2300, 0, i))
        i += 1
    return out[:n]


def started_protocol() -> KrangProtocol:
    """A protocol whose drives went through the real start-up with the virtual Krang."""
    ch = "bench-start"
    vk = VirtualKrang(can.Bus(interface="virtual", channel=ch), owns_bus=True).start()
    drv = KrangDriver(can.Bus(interface="virtual", channel=ch), owns_bus=True)
    drv.start(timeout_s=10.0)
    proto = drv.proto
    drv.close()
    vk.stop()
    return proto


def per_frame_dispatch_us(proto: KrangProtocol, frames: list[Frame]) -> float:
    runs = []
    for _ in range(5):
        t0 = time.perf_counter()
        for k, f in enumerate(frames):
            proto.receive(f, k * 1e-4)
        runs.append((time.perf_counter() - t0) / len(frames) * 1e6)
    return statistics.median(runs)


def prefilled(channel: str, frames: list[Frame]) -> can.BusABC:
    rx = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    tx = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    for f in frames:
        tx.send(can.Message(arbitration_id=f.can_id, data=f.data, is_extended_id=False))
    tx.shutdown()
    return rx


def bare_loop_fps(frames: list[Frame]) -> tuple[float, int]:
    bus = prefilled("bench-bare", frames)
    got = 0
    t0 = time.perf_counter()
    while bus.recv(timeout=0.5) is not None:
        got += 1
    dt = time.perf_counter() - t0 - 0.5  # minus the final timeout
    bus.shutdown()
    return got / dt, len(frames) - got


def driver_fps(frames: list[Frame]) -> tuple[float, int]:
    bus = prefilled("bench-drv", frames)
    drv = KrangDriver(bus, owns_bus=True)
    proto = started_protocol()
    drv.proto = proto  # drives already enabled: every TPDO is fully decoded
    t0 = time.perf_counter()
    drv._stop.clear()
    import threading

    th = threading.Thread(target=drv._run, daemon=True)
    th.start()
    while drv.io["rx"] < len(frames) and time.perf_counter() - t0 < 60:
        time.sleep(0.001)
    dt = time.perf_counter() - t0
    drv._stop.set()
    th.join()
    bus.shutdown()
    assert sum(proto.frames.values()) == proto.frames_total
    return drv.io["rx"] / dt, len(frames) - drv.io["rx"]


def _interleaved(fill: Callable[[], object], theirs: Callable[[], None],
                 ours: Callable[[], None], batch: int, rounds: int) -> tuple[float, float]:
    """µs per frame of each reader: ``fill`` sends a batch, one reader drains it, in turn
    (interleaved, so a noisy host moves both); medians over ``rounds``."""
    times: dict[str, list[float]] = {"theirs": [], "ours": []}
    for _ in range(rounds):
        for name, fn in (("theirs", theirs), ("ours", ours)):
            fill()
            t0 = time.perf_counter()
            fn()
            times[name].append((time.perf_counter() - t0) / batch * 1e6)
    return statistics.median(times["theirs"]), statistics.median(times["ours"])


def receive_us(tx: can.BusABC, rx: can.BusABC, frames: list[Frame], batch: int = 100,
               rounds: int = 300) -> tuple[float, float]:
    """µs to receive one frame, python-can's ``recv`` + ``from_message`` against the
    project's ``frame_reader``."""
    msgs = [can.Message(arbitration_id=f.can_id, data=f.data, is_extended_id=False)
            for f in frames[:batch]]
    read = frame_reader(rx)

    def theirs() -> None:
        for _ in msgs:
            from_message(rx.recv(timeout=0.5))

    def ours() -> None:
        for _ in msgs:
            read(0.5)

    return _interleaved(lambda: [tx.send(m) for m in msgs], theirs, ours, batch, rounds)


def socketcan_like_us(frames: list[Frame], batch: int = 100, rounds: int = 300
                      ) -> tuple[float, float]:
    """SocketCAN's receive where the kernel has no CAN: a UDP socket stamps datagrams with
    SO_TIMESTAMPNS as a CAN socket stamps frames, so ``struct can_frame`` datagrams go
    through python-can's own path (``select`` then ``capture_message``, what
    ``SocketcanBus._recv_internal`` does) + ``from_message``, and through
    ``SocketcanReader``; interleaved batches, medians."""
    from can.interfaces.socketcan.socketcan import capture_message

    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.connect(rx.getsockname())
    dgrams = [struct.pack("=IB3x8s", f.can_id, len(f.data), f.data.ljust(8, b"\0"))
              for f in frames[:batch]]
    read = SocketcanReader(rx)

    def theirs() -> None:
        for _ in dgrams:
            select.select([rx], [], [], 0.5)
            from_message(capture_message(rx))

    def ours() -> None:
        for _ in dgrams:
            read(0.5)

    out = _interleaved(lambda: [tx.send(d) for d in dgrams], theirs, ours, batch, rounds)
    rx.close()
    tx.close()
    return out


def main() -> None:
    frames = traffic(N)
    like = socketcan_like_us(frames)
    a, b = bus_pair("bench-reader")
    rx_theirs, rx_ours = receive_us(a, b, frames)
    a.shutdown()
    b.shutdown()
    sock = None
    if len(sys.argv) > 1:  # a SocketCAN channel, e.g. vcan0 (natively, not in the guest)
        tx = can.Bus(interface="socketcan", channel=sys.argv[1])
        rx = can.Bus(interface="socketcan", channel=sys.argv[1])
        sock = receive_us(tx, rx, frames)
        tx.shutdown()
        rx.shutdown()
    proto = started_protocol()
    us = per_frame_dispatch_us(proto, frames[:50_000])
    bare, bare_drop = bare_loop_fps(frames)
    drv, drv_drop = driver_fps(frames)
    print(f"CAN receive path, {N} frames of Krang's 1 kHz traffic mix, python-can "
          f"{can.__version__}, Python {sys.version.split()[0]}")
    print(f"  decode + dispatch (KrangProtocol.receive), no I/O: {us:.2f} µs/frame "
          f"= {1e6 / us:,.0f} frames/s")
    print("  receive one frame        python-can recv + from_message   frame_reader")
    print(f"    socket pair (--sim)      {rx_theirs:10.2f} µs {rx_ours:22.2f} µs")
    print(f"    SocketCAN's, on UDP      {like[0]:10.2f} µs {like[1]:22.2f} µs")
    if sock is not None:
        print(f"    SocketCAN {sys.argv[1]:14s} {sock[0]:10.2f} µs {sock[1]:22.2f} µs")
    print(f"  {'reader':34s} {'frames/s':>10s} {'dropped':>8s}")
    print(f"  {'python-can bare recv loop':34s} {bare:10,.0f} {bare_drop:8d}")
    print(f"  {'KrangDriver I/O thread (full)':34s} {drv:10,.0f} {drv_drop:8d}   "
          f"target ≥ 10,000: {'ok' if drv >= 10_000 and drv_drop == 0 else 'MISSED'}")


if __name__ == "__main__":
    main()
