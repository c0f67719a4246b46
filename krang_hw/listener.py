"""A receive-only bus tap: every frame on the bus, with its kernel timestamp, to a callback,
and nothing ever sent. For a daemon that estimates beside another controller (the robot's
own software drives the motors) or on a recorded drive played onto a bus (`krang play`).

The interface going down and up again is reported (``link.down``, counted) and survived, as
in ``KrangDriver``'s I/O thread; a failing callback is counted, never fatal.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import can

from krang_hw.frame_reader import frame_reader
from krang_hw.frames import Frame
from krang_hw.link import LinkHealth

__all__ = ["BusListener"]

RECV_TIMEOUT_S = 0.05


class BusListener:
    def __init__(self, bus: can.BusABC, on_frame: Callable[[Frame, str], None],
                 owns_bus: bool = True) -> None:
        self.bus = bus
        self.on_frame = on_frame
        self.owns_bus = owns_bus
        self.counts = {"rx": 0, "not_modelled": 0, "rx_errors": 0, "callback_errors": 0,
                       "bus_down": 0, "bus_recoveries": 0}
        self.link = LinkHealth(self.counts)
        self.error: BaseException | None = None  # the thread died of this (a bug)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="krang-listen", daemon=True)

    def start(self) -> BusListener:
        self._thread.start()
        return self

    def close(self, timeout_s: float = 1.0) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout_s)
        if self.owns_bus:
            self.bus.shutdown()

    def _run(self) -> None:
        read = frame_reader(self.bus)
        try:
            while not self._stop.is_set():
                try:
                    frame = read(RECV_TIMEOUT_S)
                except (can.CanError, OSError) as exc:
                    time.sleep(self.link.receive_failed(exc))
                    continue
                self.link.received(frame is not None)
                if frame is None:
                    continue
                if not isinstance(frame, Frame):
                    self.counts["not_modelled"] += 1
                    continue
                self.counts["rx"] += 1
                try:
                    self.on_frame(frame, "rx")
                except Exception:
                    self.counts["callback_errors"] += 1
        except BaseException as exc:  # a bug: the daemon's loop reports it and stops
            self.error = exc
