"""Krang's bus on python-can: the thin I/O layer around ``KrangProtocol``.

One I/O thread owns reading the bus and the protocol's timers (start-up retries, DMU
toggle, liveness, the torque watchdog); ``command`` may be called from any thread. Every
frame in and out can be tapped (``on_frame``) for logging; events go to ``on_event``.

A bus that stops working (interface down, unplugged) is reported (``link.down``, counted)
and retried, and the loop resumes when it works again.

Safety: ``close`` always sends zero current and the Shutdown controlword, and is called on
normal exit (context manager, atexit), on SIGINT/SIGTERM (``install_signal_handlers``) and
when the I/O thread dies of an exception. A failing ``send`` is counted, never raised into
the loop.
"""

from __future__ import annotations

import atexit
import contextlib
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from types import FrameType

import can

from krang_hw.frame_reader import frame_reader, from_message
from krang_hw.frames import NOT_MODELLED, Frame, StartupError
from krang_hw.imu_stream import ImuSample
from krang_hw.link import LinkHealth
from krang_hw.protocol import Event, KrangProtocol, ProtocolConfig, Side
from krang_hw.sched import fifo_this_thread

__all__ = ["KrangDriver", "WheelState", "from_message", "to_message"]

POLL_INTERVAL_S = 0.002  # protocol timers run at least every 2 ms (the watchdog is 50 ms)
# ... and every watchdog / POLLS_PER_WATCHDOG for a longer watchdog (a HIL guest's, stretched
# by its time scale): the same resolution of the deadline, not a guest's CPU spent waking
# 500 times a second
POLLS_PER_WATCHDOG = 25
# A frame received more than BACKLOG_LAG_S after its stamp waited in the socket: this
# thread was held up (a host pause, a long GIL hold, the EKF's start). While such frames
# come, the timers wait for them, at most POLL_BACKLOG_S, so the frames queued meanwhile
# are taken before liveness is judged and the thread's own stall does not look like a
# silent DMU or drive (make demo: a daemon stall latched the torque path as a lost IMU while
# the DMU's frames sat in the socket). Frames on time: the timers every POLL_INTERVAL_S.
# (Both in units of the poll interval: 2 and 5 of them.)
BACKLOG_LAG_S = 2 * POLL_INTERVAL_S
POLL_BACKLOG_S = 5 * POLL_INTERVAL_S


@dataclass(frozen=True)
class WheelState:
    """Latest feedback of one wheel, robot signs: rad, rad/s, A; ``age_s`` since the last
    TPDO of that drive (monotonic)."""

    position: float | None
    velocity: float | None
    current: float | None
    statusword: int | None
    state: str | None
    age_s: float | None


@dataclass(frozen=True)
class DriverStatus:
    """What a health report shows of the driver, read at one moment (``KrangDriver.status``)."""

    counters: dict[str, object]
    wheels: dict[Side, WheelState]
    lost: dict[Side, bool]
    imu: str  # the DMU stream's state
    tripped: str | None  # the torque path's trip reason (name), None when clear
    latched: bool
    latched_by: str | None  # the trip reason (name) that latched it, None when not latched


def to_message(frame: Frame, timestamp: float = 0.0) -> can.Message:
    """``timestamp`` (s, host clock): the stamp for a bus that carries the sender's
    (``PairBus``); 0: none, the bus stamps it (SocketCAN ignores it)."""
    return can.Message(timestamp=timestamp, arbitration_id=frame.can_id, data=frame.data,
                       is_extended_id=False)


class KrangDriver:
    def __init__(self, bus: can.BusABC, config: ProtocolConfig | None = None, *,
                 on_event: Callable[[Event], None] | None = None,
                 on_frame: Callable[[Frame, str], None] | None = None,
                 clock: Callable[[], float] = time.monotonic,
                 owns_bus: bool = False, rt_priority: int = 0) -> None:
        """``rt_priority`` 1-99: the I/O thread runs SCHED_FIFO at that priority (Linux;
        needs CAP_SYS_NICE or root), so a frame is read as soon as it arrives whatever else
        the machine runs; 0: the normal scheduler. ``rt_status`` says which it got."""
        self.bus = bus
        # the socket pair's (krang run --sim): one send's frames in one datagram, as the
        # virtual Krang sends its steps
        self._send_frames: Callable[[list[tuple[int, bytes]], float], None] | None = getattr(
            bus, "send_frames", None)
        self.proto = KrangProtocol(config)
        self.poll_interval_s = max(POLL_INTERVAL_S,
                                   self.proto.config.limits.watchdog_s / POLLS_PER_WATCHDOG)
        self.on_event = on_event
        self.on_frame = on_frame
        self.clock = clock
        self.owns_bus = owns_bus
        self.io = {"rx": 0, "tx": 0, "tx_errors": 0, "rx_errors": 0, "not_modelled": 0,
                   "callback_errors": 0, "bus_down": 0, "bus_recoveries": 0}
        self.link = LinkHealth(self.io)  # the interface's up/down, from receives and sends
        self.last_imu: ImuSample | None = None
        # from the last watchdog trip's deadline until its zero frames' send returned (s)
        self.watchdog_sent_late_s: float | None = None
        self.error: BaseException | None = None
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._closed = False
        self._prev_handlers: dict[int, object] = {}
        self.rt_priority = rt_priority
        self.rt_status = "off"
        # called on the I/O thread after every frame and every receive timeout (at least
        # poll interval): work that belongs on it, e.g. taking queued commands
        self.on_poll: Callable[[], None] | None = None
        # called on the I/O thread when its socket is empty and it is about to wait for the
        # next frame: the moment work of other threads that holds the GIL (a log writer's
        # drain) delays no frame
        self.on_idle: Callable[[], None] | None = None

    # --- lifecycle ---
    def start(self, timeout_s: float = 30.0, wait_imu: bool = True) -> None:
        """Start the I/O thread and both drives (and the DMU stream). Blocks until the drives
        are enabled; raises StartupError naming the drive, the step and what to check."""
        if self._thread is not None:
            raise RuntimeError("KrangDriver.start called twice")
        with self._lock:
            self._send(self.proto.start(self.clock()))
        self._thread = threading.Thread(target=self._run, name="krang-io", daemon=True)
        self._thread.start()
        atexit.register(self.close)
        deadline = self.clock() + timeout_s
        while self.clock() < deadline:
            if self.error is not None:
                raise StartupError(f"the CAN I/O thread failed: {self.error}") from self.error
            if self.proto.startup_failed:
                self.close()
                raise StartupError("; ".join(self.proto.startup_failed))
            if self.proto.drives_ready and (not wait_imu or self.last_imu is not None):
                return
            time.sleep(0.005)
        self.close()
        what = "the drives" if not self.proto.drives_ready else "the IMU stream"
        raise StartupError(f"{what} did not come up within {timeout_s:.1f} s "
                           f"(IMU: {self.proto.imu.state.value}); check power and wiring")

    def close(self) -> None:
        """Zero both motors, Shutdown controlword, stop the thread. Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._send(self.proto.shutdown_frames(self.clock()))
            finally:
                self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=1.0)
        with contextlib.suppress(Exception):
            atexit.unregister(self.close)
        self._restore_signal_handlers()
        if self.owns_bus:
            self.bus.shutdown()

    def __enter__(self) -> KrangDriver:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def install_signal_handlers(self) -> None:
        """On SIGINT/SIGTERM: zero the motors and shut down, then the previous handler."""
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._prev_handlers[sig] = signal.signal(sig, self._on_signal)

    def _on_signal(self, signum: int, frame: FrameType | None) -> None:
        self.close()
        prev = self._prev_handlers.get(signum)
        if callable(prev):
            prev(signum, frame)
        else:
            raise SystemExit(128 + signum)

    def _restore_signal_handlers(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return
        for sig, prev in self._prev_handlers.items():
            with contextlib.suppress(Exception):
                signal.signal(sig, prev)  # type: ignore[arg-type]
        self._prev_handlers.clear()

    # --- commands and state ---
    def command(self, tau_l: float, tau_r: float) -> None:
        """Wheel torques N·m (robot signs) through the torque path: limited, NaN-checked,
        watchdog-armed. A no-op after ``close``."""
        with self._lock:
            if self._closed:
                return
            self._send(self.proto.command_torque(tau_l, tau_r, self.clock()))

    def reset_faults(self) -> None:
        """Fault reset on request: faulted or lost drives run their start-up again; torque
        commands are accepted again once every drive is enabled."""
        with self._lock:
            self._send(self.proto.reset_faults(self.clock()))

    def wheel(self, side: Side) -> WheelState:
        with self._lock:
            d = self.proto.drives[side]
            age = None if d.last_feedback is None else self.clock() - d.last_feedback
            return WheelState(d.position, d.velocity, d.current, d.statusword,
                              d.state.value if d.state else None, age)

    def status(self) -> DriverStatus:
        """Counters, both wheels, the DMU's and the torque path's state under the I/O
        thread's lock: a report never shows a latch already cleared beside a drive's state
        from before the reset enabled it (read one by one, a HIL test once saw that)."""
        with self._lock:
            tp = self.proto.torque
            return DriverStatus(self.counters(), {s: self.wheel(s) for s in Side},
                                {s: self.proto.drives[s].lost for s in Side},
                                self.proto.imu.state.value,
                                tp.tripped.name if tp and tp.tripped else None,
                                bool(tp and tp.latched),
                                tp.latched_by.name if tp and tp.latched_by else None)

    def counters(self) -> dict[str, object]:
        with self._lock:
            c = self.proto.counters()
            c["io"] = dict(self.io)
            tq, late = c.get("torque"), self.watchdog_sent_late_s
            if isinstance(tq, dict):
                tq["watchdog_sent_late_ms"] = None if late is None else late * 1e3
            return c

    # --- the I/O thread ---
    def _send(self, frames: list[Frame]) -> None:
        if len(frames) > 1 and self._send_frames is not None:
            # both currents of a torque command: one system call on each side, not two
            try:
                self._send_frames([(f.can_id, f.data) for f in frames], time.time())
            except (can.CanError, OSError) as exc:
                for _ in frames:
                    self.link.send_failed(exc)
                return
            now = time.time()
            for f in frames:
                self._sent(f, now)
            return
        for f in frames:
            try:
                self.bus.send(to_message(f))
            except (can.CanError, OSError) as exc:
                self.link.send_failed(exc)
                continue
            self._sent(f, time.time())

    def _sent(self, f: Frame, t: float) -> None:
        """``f`` went out at ``t`` s (host clock): counted, and tapped as tx."""
        self.io["tx"] += 1
        self.link.sent()
        if self.on_frame is not None:
            self._tap(Frame(f.can_id, f.data, t), "tx")

    def _tap(self, frame: Frame, direction: str) -> None:
        try:
            assert self.on_frame is not None
            self.on_frame(frame, direction)
        except Exception:
            self.io["callback_errors"] += 1

    def _dispatch(self, events: list[Event]) -> None:
        for e in events:
            if isinstance(e, ImuSample):
                self.last_imu = e
            if self.on_event is not None:
                try:
                    self.on_event(e)
                except Exception:
                    self.io["callback_errors"] += 1

    def _poll(self, now: float) -> None:
        """The protocol's timers (watchdog, liveness, start-up) at ``now``, the time the
        loop read its last frame: if handling that frame held the thread up, the frames
        queued meanwhile are taken before the timers judge (``BACKLOG_LAG_S``)."""
        with self._lock:
            t = self.proto.torque
            trips = t.counts["watchdog_trips"] if t is not None else 0
            events, out = self.proto.poll(now)
            self._send(out)
            if t is not None and t.counts["watchdog_trips"] > trips:
                assert t.watchdog_late_s is not None
                # the trip's zero frames have left once send returned: the deadline to here
                # bounds when the bus saw them, scheduling, the GIL and a held-up frame
                # before the poll included
                self.watchdog_sent_late_s = t.watchdog_late_s + self.clock() - now
        self._dispatch(events)

    def _run(self) -> None:
        self.rt_status = fifo_this_thread(self.rt_priority)
        next_poll = self.clock()
        interval = self.poll_interval_s
        lag_s = interval * BACKLOG_LAG_S / POLL_INTERVAL_S
        backlog_s = interval * POLL_BACKLOG_S / POLL_INTERVAL_S
        draining_since: float | None = None  # since when late frames have kept coming
        read = frame_reader(self.bus)  # its socket read directly where its layout is known
        try:
            while not self._stop.is_set():
                try:
                    if self.on_idle is None:
                        frame = read(interval)
                    elif (frame := read(0.0)) is None:  # empty: idle until the next frame
                        try:
                            self.on_idle()
                        except Exception:
                            self.io["callback_errors"] += 1
                        frame = read(interval)
                    self.link.received(frame is not None)
                except (can.CanError, OSError) as exc:
                    # down (ENETDOWN) or broken: report it and keep trying; the protocol's
                    # timers below still run, so lost drives trip the torque path as usual
                    time.sleep(self.link.receive_failed(exc, interval))
                    frame = None
                now = self.clock()
                late = False
                if frame is not None:
                    if frame is NOT_MODELLED:
                        self.io["not_modelled"] += 1
                    else:
                        assert isinstance(frame, Frame)
                        late = time.time() - frame.timestamp > lag_s
                        self.io["rx"] += 1
                        if self.on_frame is not None:
                            self._tap(frame, "rx")
                        with self._lock:
                            events, out = self.proto.receive(frame, now)
                            self._send(out)
                        self._dispatch(events)
                if not late:
                    draining_since = None
                elif draining_since is None:
                    draining_since = now
                if now >= next_poll and (draining_since is None
                                         or now - draining_since >= backlog_s):
                    self._poll(now)
                    next_poll = now + interval
                if self.on_poll is not None:
                    try:
                        self.on_poll()
                    except Exception:
                        self.io["callback_errors"] += 1
        except BaseException as exc:  # the thread must never die with the motors on
            self.error = exc
            with self._lock:
                self._send(self.proto.shutdown_frames(self.clock()))
            raise
