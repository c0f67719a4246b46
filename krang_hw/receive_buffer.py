"""A SocketCAN bus's kernel receive buffer, enlarged: frames that arrive while the reading
thread is held up (a first kernel load, a slow log write, a loaded machine) wait in the
kernel instead of being dropped. The default (net.core.rmem_default, 208 KiB) held 278
frames on vcan (40 ms of Krang's 7,000 frames/s), 4 MiB all of 10,000
(tests/hil/test_socketcan_bed.py).

SO_RCVBUFFORCE (root or CAP_NET_ADMIN) goes past net.core.rmem_max; otherwise SO_RCVBUF,
which the kernel caps there. A bus without a socket (virtual, socket pair) is left as it
is."""

from __future__ import annotations

import contextlib
import socket

import can

__all__ = ["enlarge_receive_buffer"]

SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)  # Linux


def enlarge_receive_buffer(bus: can.BusABC, nbytes: int) -> int | None:
    """Ask for ``nbytes`` of receive buffer on ``bus``'s socket; returns what the kernel
    granted (bytes, as it reports them: twice the usable size), or None without a socket."""
    sock = getattr(bus, "socket", None)
    if not isinstance(sock, socket.socket) or nbytes <= 0:
        return None
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, nbytes)
    except OSError:  # not privileged: as far as net.core.rmem_max allows
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, nbytes)
    return int(sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))
