"""Frames in, estimates out: the one path from CAN frames to the EKF, shared by the daemon
and replay, so that the same frames in the same order give bit-identical estimates.

A listening ``KrangProtocol`` (it starts nothing and sends nothing; the drives' constants
are given, read at start-up by the daemon's driver or taken from the configuration) decodes
every frame, received and sent alike: the host's own current commands become
``CurrentCommandSeen`` events, the EKF's torque input. ``EstimatorFeed`` turns the events into
EKF updates on the frames' own timestamps. Nothing here reads a clock: a host clock that
stepped back is undone from the stamps alone (``frame_clock.FrameClock``).

The 1 kHz frames (feedback TPDOs, DMU halves, current commands) take the compiled path
(``frame_kernel.estimate_frame``: decode and feed in one call, as replay's batched loop);
the protocol's state then lives in ``ps``'s arrays, and ``proto`` copies it back first.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from estimator import ekf_kernel as kern
from estimator.direct import direct
from estimator.ekf import UpdateResults
from estimator.ekf_cycle import SOURCES
from krang_hw.app import feed_kernel as fk
from krang_hw.app import frame_kernel as frk
from krang_hw.app import messages
from krang_hw.app.config import KrangConfig
from krang_hw.app.feed import Estimate, EstimatorFeed
from krang_hw.app.feed_kernel import OK_EVERY_S
from krang_hw.app.frame_clock import FrameClock
from krang_hw.app.frame_schedule import FrameSchedule
from krang_hw.frames import Frame
from krang_hw.imu_stream import ImuSample
from krang_hw.protocol import Event, KrangProtocol, Side
from krang_hw.startup import DriveConstants

__all__ = ["OK_EVERY_S", "FrameEstimator", "Step"]


@dataclass(frozen=True, slots=True)
class Step:
    """What one frame did: its decoded events, the EKF updates it caused (one per updating
    event), and whether one was an IMU update (a new estimate to publish)."""

    events: list[Event]
    updates: list[UpdateResults]
    imu_update: bool
    started: bool  # the EKF initialized on this frame


class FrameEstimator:
    """``constants``: per drive, or one for both (a log without its start-up)."""

    def __init__(self, config: KrangConfig, start: str = "stand",
                 constants: DriveConstants | dict[Side, DriveConstants] | None = None) -> None:
        self.config = config
        proto = KrangProtocol(config.protocol_config())
        if constants is None:
            dt = config.drivetrain()
            constants = DriveConstants(dt.k_p, dt.switching_frequency_hz, dt.k_i)
        if isinstance(constants, DriveConstants):
            constants = {Side.LEFT: constants, Side.RIGHT: constants}
        self.constants = constants
        for side, c in constants.items():
            proto.assume_constants_for(side, c)
        self.ps = frk.ProtocolState(proto)  # the protocol's state while frames are compiled
        self.feed: EstimatorFeed = config.estimator_feed(start=start)
        # the frames' stamps → the estimator's time; the host's own frames do not keep it
        # ... and the sensors' frames (the drives' positions, the DMU's) on their devices'
        # schedules, without the stamps' jitter
        sensor_routes = (frk.R_POSITION, frk.R_POSITION + 8, frk.R_DMU, frk.R_DMU + 1)
        sensors = np.flatnonzero(np.isin(self.ps.routes, sensor_routes)).tolist()
        self.clock = FrameClock(proto.own_ids,
                                FrameSchedule(sensors if config.frame_schedule else ()))
        self.t = 0.0  # the last frame's on it (frame_code)
        self.frames = 0
        self._v = np.zeros(9)
        self._out = np.empty(kern.OUT_SIZE)
        self.route = frk.R_PYTHON  # the last compiled frame's route (frame_code)
        self.step = Step([], [], False, False)  # the last Python-decoded frame's (frame_code)
        self._e: tuple | None = None  # the EKF's arrays the entry points below were found for
        self._fast: Callable[..., Any] = frk.estimate_frame_held
        self._held: Any = None  # frame_kernel.frame_args of the EKF's arrays self._e
        self._row = np.zeros(frk.ROW_SIZE)
        self._state_row: Callable[..., Any] = frk.state_row
        self._ok: Callable[..., Any] = fk.ok_flag
        # the compiled path loaded now (compiled, the first time on a machine), not on the
        # first frame: there, a compile held the GIL for seconds while the drives ran, and
        # their liveness trip latched the torque path (a fresh clone's test_daemon). A DMU
        # route with no data: decode returns at once, nothing changes.
        self._estimate(frk.R_DMU, 0.0, b"")

    @property
    def proto(self) -> KrangProtocol:
        """The listening protocol, its state as of the last frame."""
        self.ps.store()
        return self.ps.proto

    def frame(self, f: Frame, t: float | None = None) -> Step:
        """One frame; ``t``: its time for the estimator when the caller has put its stamp
        through ``clock`` already (the batched replay), else ``clock.time(f.timestamp)``."""
        r = self.frame_code(f, t)
        if r == -1:
            return self.step
        if r == -2:
            return Step([], [], False, False)
        return self._compiled_step(self.route, self.t, r % 4)

    def frame_code(self, f: Frame, t: float | None = None) -> int:
        """``frame`` without building its Step (the daemon's path: 7,000 frames a second):
        for a frame of the compiled path ``estimate_frame``'s result ``4 · code + r``, its
        route in ``route`` and its event's values in ``values`` (``frame_kernel.event_of``
        makes the event of them); -2 for a frame without an event; -1 for a frame Python
        decoded, its Step in ``step``. An event of a filter that does not run yet (r
        PRE_INIT) has gone to its initialization already. ``t`` as for ``frame``."""
        if t is None:
            t = self.clock.time(f.timestamp, f.can_id)
        self.t = t  # s: this frame's time for the estimator (its stamp, but after a step)
        self.frames += 1
        ps, cid, n = self.ps, f.can_id, len(f.data)
        route = int(ps.routes[cid]) if cid < frk.N_IDS and n <= 8 else frk.R_PYTHON
        if route != frk.R_PYTHON:
            r = self._estimate(route, t, f.data)
            if r >= 0:
                self.route = route
                if r % 4 == fk.PRE_INIT:
                    self.feed.before_init(frk.event_of(route, t, self._v))  # type: ignore[arg-type]
                return r
            if r == -2:
                return r
        if t != f.timestamp:  # after a clock step: the events dated by the estimator's time
            f = Frame(f.can_id, f.data, t)
        ps.store()
        events, _ = ps.proto.receive(f, t)
        ps.load()
        self.step = self._events(events)
        return -1

    @property
    def values(self) -> np.ndarray:
        """The values of the last compiled frame's event (``frame_kernel.decode``'s ``v``)."""
        return self._v

    def _estimate(self, route: int, t: float, data: bytes) -> int:
        """``frame_kernel.estimate_frame`` on this estimator's state: its result. Called
        through its entry point (``estimator.direct``: the dispatcher's type lookup was 1.3
        of the 7.8 µs per frame) with its arrays held in one object
        (``frame_kernel.frame_args``), both found again whenever the EKF's arrays are not
        those of the last frame (the protocol state's, the torque input's and the feed's
        are allocated once, with their owners)."""
        feed = self.feed
        e = feed.ekf.kernel_arrays()
        if e is not self._e:
            ps = self.ps
            held = frk.frame_args(ps.scales, ps.pi, ps.pf, frk.ST_MASK, frk.ST_VALUE,
                                  frk.FAULT, e, feed.torque.ts, feed.torque.ti, feed.ff,
                                  feed.fc, self._v, self._out)
            if isinstance(held, tuple):  # numba's JIT disabled: the plain function
                self._fast = lambda r, t, n, d, a: frk.estimate_frame(
                    r, t, n, np.frombuffer(d, np.uint8), *a)
            else:
                self._fast = direct(frk.estimate_frame_held, route, t, len(data), data, held)
                self._state_row = direct(frk.state_row, held, self._row)
            self._held = held
            self._ok = direct(fk.ok_flag, e, feed.ff)
            self._e = e
        return int(self._fast(route, t, len(data), data, self._held))

    def _compiled_step(self, route: int, t: float, r: int) -> Step:
        """The Step of a frame ``estimate_frame`` decoded (result ``r``)."""
        ev = frk.event_of(route, t, self._v)
        feed = self.feed
        if r == fk.PRE_INIT:  # it went to the initialization (frame_code)
            return Step([ev], [], False, feed.initialized)
        if r != fk.UPDATED:
            return Step([ev], [], False, False)
        imu = route >= frk.R_DMU
        lat = feed.ff[fk.FF_LAT_IMU] if imu else feed.ff[fk.FF_LAT_ENC + route // 8]
        u = feed.last_update = UpdateResults(t - lat, self._out.copy())
        return Step([ev], [u], imu, False)

    def _events(self, events: list[Event]) -> Step:
        feed = self.feed
        updates: list[UpdateResults] = []
        imu_update = started = False
        for ev in events:
            was = feed.initialized
            if feed.on_event(ev):
                if feed.last_update is not None:
                    updates.append(feed.last_update)
                imu_update |= isinstance(ev, ImuSample)
            elif not was and feed.initialized:
                started = True
        return Step(events, updates, imu_update, started)

    def start(self) -> Estimate | None:
        """Leave the stand now (stand mode): the EKF starts from the standing data. None
        when they are not complete yet (``feed.ready``)."""
        if self.feed.initialized or not self.feed.ready:
            return None
        return self.feed.start()

    def estimate(self) -> Estimate | None:
        return self.feed.estimate()

    def state_message(self, stamp_ns: int) -> dict[str, Any] | None:
        """``messages.state`` of ``estimate()`` and ``ok()`` (None before the filter runs),
        its numbers from one compiled call (``frame_kernel.state_row``): the same values,
        10.0 → 3.2 µs a state. The objects' path where the held arrays are not the EKF's
        (none compiled yet, JIT disabled, arrays replaced since the last compiled frame)."""
        held = self._held
        if (held is None or isinstance(held, tuple)  # no frame compiled yet, or no JIT
                or self.feed.ekf.kernel_arrays() is not self._e):  # arrays replaced since
            e = self.estimate()
            if e is None:
                return None
            return messages.state(e.t, e.state, e.sigma, e.torque_source, self.ok(),
                                  stamp_ns)
        if not self._state_row(held, self._row):
            return None
        v = self._row.tolist()
        return messages.state(v[frk.ROW_T], v[frk.ROW_X:frk.ROW_SIGMA],
                              v[frk.ROW_SIGMA:frk.ROW_OK], SOURCES[int(v[frk.ROW_SOURCE])],
                              v[frk.ROW_OK] != 0.0, stamp_ns)

    def ok(self) -> bool:
        """The filter's health flag, held per ``OK_EVERY_S`` of the frames' time
        (``feed_kernel.ok_flag``)."""
        e = self.feed.ekf.kernel_arrays()
        if e is not self._e:
            return bool(fk.ok_flag(e, self.feed.ff))
        return bool(self._ok(e, self.feed.ff))
