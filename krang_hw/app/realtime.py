"""Habits of the daemon's processes (the daemon, the simulator child, the zenoh controller)
that keep a Python process's pauses short enough for a 1 kHz loop:

- no automatic garbage collection: a generation-2 pass holds the GIL for 10-40 ms
  (measured in the daemon), long enough to miss the drives' 20 ms liveness deadline. What
  exists after start-up is frozen; ``collect_young`` (well under 1 ms) runs from a thread
  that can afford it, at about 10 Hz;
- the GIL changes hands every 1 ms instead of 5 ms, so a busy thread delays the CAN
  thread by at most that much. (It was 0.2 ms. On a host where the daemon needs most of a
  core, each forced hand-over between the CAN and MCAP threads costs more than it saves.
  In six paired `krang run --sim` runs, 1 ms gave the lower frame → put p99 in all six, for
  example 3.4 against 35 ms and 10 against 40 ms, and the lower CPU in five. A frame's own
  handling grew by 0.02–0.2 ms at p99.)"""

from __future__ import annotations

import gc
import sys
import threading
import time

__all__ = ["SWITCH_INTERVAL_S", "GcControl", "PauseSignal"]

SWITCH_INTERVAL_S = 1e-3


class GcControl:
    def __init__(self) -> None:
        self.collections = 0
        self.max_ms = 0.0
        self._saved_switch: float | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    def engage(self) -> GcControl:
        gc.collect()
        gc.freeze()
        gc.disable()
        self._saved_switch = sys.getswitchinterval()
        sys.setswitchinterval(SWITCH_INTERVAL_S)
        return self

    def collect_young(self) -> None:
        t = time.perf_counter()
        gc.collect(1)
        self.collections += 1
        self.max_ms = max(self.max_ms, (time.perf_counter() - t) * 1e3)

    def run_in_background(self, period_s: float = 0.1) -> GcControl:
        """For processes without a main loop of their own: collect from a thread."""
        def loop() -> None:
            while not self._stop.wait(period_s):
                self.collect_young()

        self._thread = threading.Thread(target=loop, name="krang-gc", daemon=True)
        self._thread.start()
        return self

    def release(self) -> None:
        self._stop.set()
        gc.enable()
        if self._saved_switch is not None:
            sys.setswitchinterval(self._saved_switch)
            self._saved_switch = None

    def stats(self) -> dict[str, float]:
        return {"collections": self.collections, "max_ms": self.max_ms}


class PauseSignal:
    """A busy thread's "I am pausing now" to a thread that waits for such a pause (the CAN
    I/O thread's empty socket, for the MCAP writer's drain and the health report).

    ``set`` costs an attribute read unless a waiter is armed: ``threading.Event.set`` takes
    its condition's lock and notifies each time, and the I/O thread pauses 1,000 times a
    second (``Condition.notify`` was 3 % of its GIL-holding samples, py-spy --gil). A set
    that comes before ``wait`` armed is not kept: the waiter then waits for the next pause,
    at most its ``timeout``."""

    __slots__ = ("_armed", "_event")

    def __init__(self) -> None:
        self._event = threading.Event()
        self._armed = False

    def wait(self, timeout: float) -> bool:
        """Until the next ``set``, at most ``timeout`` s; True if it came."""
        self._event.clear()
        self._armed = True
        try:
            return self._event.wait(timeout)
        finally:
            self._armed = False

    def set(self) -> None:
        if self._armed:
            self._armed = False
            self._event.set()

    def wake(self) -> None:
        """End a wait now, armed or not (closing)."""
        self._armed = False
        self._event.set()
