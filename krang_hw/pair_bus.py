"""A python-can bus over one end of a Unix SOCK_SEQPACKET socket pair: what one end sends,
the other receives, stamped with the sender's host clock at send (as SocketCAN stamps a
frame) or with the stamp the sender gives. It joins the daemon and the virtual Krang in a
child process (``krang run --sim``) on machines without CAN: in one process their Python
threads would share one GIL, and together they need more than one core (measured: 110% of
a core, frames 5 ms late).

Datagrams: a CAN frame is ``b"F"`` + f64 timestamp + u16 id + u8 length + 8 data bytes +
f64 host clock at the send, and a datagram may carry several (``send_frames``: the
virtual Krang's frames of one step, one system call on each side instead of one per
frame); any other first byte is an out-of-band record (the simulator's truth, a release
command), handed to ``on_record`` and not returned by ``recv``.

The send instant is what a kernel would stamp the frame with on arrival. The virtual Krang
stamps its frames with the instant their step was due instead (the EKF's measurement
times, as a device keeping its schedule gives them), and a Python loop on a loaded host
sends them late by up to milliseconds; after a receive, ``arrival`` holds the last frame's
send instant, so that the daemon's latency is measured from its frame's arrival, as on a
real bus, and the simulator's lag apart from it."""

from __future__ import annotations

import math
import select
import socket
import struct
import time
from collections.abc import Callable

import can

from krang_hw.frames import NOT_MODELLED, Frame, NotModelled

__all__ = ["PairBus", "bus_pair"]

_FRAME = struct.Struct("<cdHB8sd")
MAX_BATCH = 64  # frames in one datagram (28 bytes each)


def _pack(can_id: int, data: bytes, stamp: float, sent: float) -> bytes:
    """One frame's record: its stamp and the host clock at its send, s."""
    return _FRAME.pack(b"F", stamp, can_id, len(data), data.ljust(8, b"\0"), sent)


class PairBus(can.BusABC):
    def __init__(self, sock: socket.socket, channel: str = "pair",
                 on_record: Callable[[bytes], None] | None = None, **kwargs: object) -> None:
        self.sock = sock
        sock.settimeout(None)  # blocking: recv is non-blocking per call (MSG_DONTWAIT)
        self._poll = select.poll()
        self._poll.register(sock, select.POLLIN)
        self.on_record = on_record
        self.channel_info = f"socket pair '{channel}'"
        self.closed_by_peer = False
        self.arrival = 0.0  # s, host clock: the last received frame's send instant
        self._batch: list[tuple[bytes, float, int, int, bytes, float]] = []  # next first
        super().__init__(channel=channel, **kwargs)  # type: ignore[arg-type]

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Stamped ``msg.timestamp`` when the sender sets one (the virtual Krang: when its
        step was due), else the host clock now."""
        self.send_frame(msg.arbitration_id, bytes(msg.data), msg.timestamp or time.time())

    def send_frame(self, can_id: int, data: bytes, stamp: float) -> None:
        """``send`` without a python-can Message: the virtual Krang's 7,000 frames a second
        (a Message is about a tenth of its sim process's work)."""
        self._send(_pack(can_id, data, stamp, time.time()))

    def send_frames(self, frames: list[tuple[int, bytes]], stamp: float) -> None:
        """(id, data) frames, all stamped ``stamp``, in one datagram (at most MAX_BATCH a
        datagram): lost or received together, in this order, as a step's frames queued at
        once on a bus."""
        now = time.time()
        for i in range(0, len(frames), MAX_BATCH):
            self._send(b"".join(_pack(cid, data, stamp, now)
                                for cid, data in frames[i:i + MAX_BATCH]))

    def send_record(self, record: bytes) -> None:
        """An out-of-band datagram (first byte not ``F``)."""
        if record[:1] == b"F":
            raise ValueError("out-of-band records must not start with F")
        self._send(record)

    def _send(self, datagram: bytes) -> None:
        # non-blocking: a peer behind by a whole socket buffer loses the frame, as a bus
        # would (the sender counts it), rather than stalling the sender
        try:
            self.sock.send(datagram, socket.MSG_DONTWAIT)
        except OSError as exc:
            raise can.CanOperationError(f"pair bus send failed: {exc}") from exc

    def _next(self, timeout: float | None) -> tuple[bytes, float, int, int, bytes, float] | None:
        """The next frame's fields, from the last datagram's batch while it lasts."""
        if self._batch:
            return self._batch.pop()
        d = self._datagram(timeout)
        if d is None:
            return None
        if len(d) == _FRAME.size:
            return _FRAME.unpack(d)
        batch = list(_FRAME.iter_unpack(d))
        batch.reverse()
        self._batch = batch
        return batch.pop()

    def _datagram(self, timeout: float | None) -> bytes | None:
        """The next frame datagram (out-of-band records handed on), None after ``timeout``.
        While frames flow, one non-blocking recv each (no timeout to set, no poll); only an
        empty socket waits, in one poll bounded by what is left of ``timeout``."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            try:
                d = self.sock.recv(_FRAME.size * MAX_BATCH, socket.MSG_DONTWAIT)
            except BlockingIOError:
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0.0:
                    return None
                if not self._poll.poll(None if left is None else max(1, math.ceil(left * 1e3))):
                    return None
                continue
            except OSError as exc:
                raise can.CanOperationError(f"pair bus receive failed: {exc}") from exc
            if not d:
                self.closed_by_peer = True
                raise can.CanOperationError("the other end of the pair bus closed")
            if d[:1] == b"F" and len(d) % _FRAME.size == 0:
                return d
            if self.on_record is not None:
                self.on_record(d)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        f = self._next(timeout)
        if f is None:
            return None, False
        _, ts, cid, n, payload, self.arrival = f
        return can.Message(timestamp=ts, arbitration_id=cid, data=payload[:n],
                           is_extended_id=False, channel=self.channel_info), False

    def recv_frame(self, timeout: float) -> Frame | NotModelled | None:
        """``recv`` without python-can's Message (krang_hw.frame_reader): a Frame, None after
        ``timeout`` s, NOT_MODELLED for an ID or length no classic frame has."""
        f = self._next(timeout)
        if f is None:
            return None
        _, ts, cid, n, payload, self.arrival = f
        if cid > 0x7FF or n > 8:
            return NOT_MODELLED
        return Frame(cid, payload[:n], ts)

    def shutdown(self) -> None:
        try:
            self.sock.close()
        finally:
            super().shutdown()


def bus_pair(name: str = "pair") -> tuple[PairBus, PairBus]:
    """Both ends in this process (tests); ``socket.socketpair`` + ``PairBus`` per end for two
    processes."""
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    return PairBus(a, f"{name}-a"), PairBus(b, f"{name}-b")
