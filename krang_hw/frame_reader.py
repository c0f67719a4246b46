"""Frames read straight off a bus's socket, for the receive loops (the driver's I/O thread,
the listener, the virtual Krang).

python-can's ``bus.recv`` waits in a ``select`` before every read and builds a
``can.Message`` per frame (keyword arguments, checks, its software filter pass), which the
loop then turns into a ``Frame``. ``bench/bench_can.py``, one frame: SocketCAN's path (on a
UDP socket stamped the same way: this host has no CAN) 21.6 µs against 8.9 µs read here;
the socket pair of ``--sim`` 6.1 against 3.9 µs. Krang's bus brings 6,000 frames a second.
So where the bus is one whose socket layout is known, the loop reads that socket itself,
without a wait while frames are queued:

- python-can's ``SocketcanBus`` (the robot's ``can0``, ``vcan0``): its raw CAN socket, a
  ``struct can_frame`` per ``recvmsg`` and the kernel's receive stamp from the
  ``SO_TIMESTAMPNS`` the bus turned on, the stamp python-can itself would give. The bus
  still opens, filters (in the kernel), sends and shuts down; only the receive is ours;
- ``PairBus`` (``krang run --sim``): its own datagrams;
- any other bus: ``bus.recv`` and ``from_message``, as before.

A reader returns a ``Frame``, ``None`` when ``timeout`` s passed with nothing, or
``NOT_MODELLED`` for a frame the protocol layer does not model (error, remote, extended,
FD). Errors of the socket (``ENETDOWN`` when the interface goes down) propagate as
``OSError``, as python-can's ``CanOperationError`` does for its own."""

from __future__ import annotations

import math
import select
import socket
import struct
import time
from collections.abc import Callable

import can
from can.interfaces.socketcan import SocketcanBus

from krang_hw.frames import NOT_MODELLED, Frame, NotModelled
from krang_hw.pair_bus import PairBus

__all__ = ["NOT_MODELLED", "FrameReader", "SocketcanReader", "frame_reader", "from_message"]


FrameReader = Callable[[float], "Frame | NotModelled | None"]

# linux/can.h: the sizes of a classic and an FD frame
CAN_MTU = 16
CANFD_MTU = 72
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
_HEADER = struct.Struct("=IB")  # can_id, len (then 3 bytes of padding and flags, 8 data)
_TIMESPEC = struct.Struct("@ll")
_ANCILLARY = socket.CMSG_SPACE(_TIMESPEC.size)


def from_message(msg: can.Message) -> Frame | None:
    """None for frames the protocol layer does not model (error, remote, extended, FD)."""
    if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id or msg.is_fd \
            or msg.arbitration_id > 0x7FF or len(msg.data) > 8:
        return None
    return Frame(msg.arbitration_id, bytes(msg.data), msg.timestamp)


def _poll_ms(deadline: float) -> int:
    return max(1, math.ceil((deadline - time.monotonic()) * 1e3))


class SocketcanReader:
    """The receive half of a python-can ``SocketcanBus``, on its raw socket."""

    __slots__ = ("_poll", "_sock")

    def __init__(self, sock: socket.socket) -> None:
        self._sock = sock
        self._poll = select.poll()
        self._poll.register(sock, select.POLLIN)

    def __call__(self, timeout: float) -> Frame | NotModelled | None:
        deadline = time.monotonic() + timeout
        while True:
            try:
                cf, anc, _flags, _addr = self._sock.recvmsg(CANFD_MTU, _ANCILLARY,
                                                            socket.MSG_DONTWAIT)
            except BlockingIOError:
                # empty: wait once, for what is left of the timeout
                if time.monotonic() >= deadline or not self._poll.poll(_poll_ms(deadline)):
                    return None
                continue
            can_id, n = _HEADER.unpack_from(cf)
            # any flag (extended, remote, error) sets a bit above the 11 of a standard ID
            if len(cf) != CAN_MTU or can_id > 0x7FF or n > 8:
                return NOT_MODELLED
            stamp = time.time()  # no stamp asked for (not python-can's socket): now
            for level, kind, data in anc:
                if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS:
                    sec, nsec = _TIMESPEC.unpack_from(data)
                    stamp = sec + nsec * 1e-9
            return Frame(can_id, cf[8:8 + n], stamp)


def _generic_reader(bus: can.BusABC) -> FrameReader:
    def read(timeout: float) -> Frame | NotModelled | None:
        msg = bus.recv(timeout=timeout)
        if msg is None:
            return None
        f = from_message(msg)
        return NOT_MODELLED if f is None else f

    return read


def frame_reader(bus: can.BusABC) -> FrameReader:
    """The fastest correct reader for ``bus`` (module docstring)."""
    if isinstance(bus, PairBus):
        return bus.recv_frame
    # a software filter (python-can applies one when the kernel could not) must stay
    if isinstance(bus, SocketcanBus) and (
            bus.filters is None or getattr(bus, "_is_filtered", False)):
        return SocketcanReader(bus.socket)
    return _generic_reader(bus)
