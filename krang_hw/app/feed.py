"""The EKF driven by the CAN protocol's events: what the on-robot daemon runs on the running
driver's events and what replay runs on the events decoded from a log's frames.

Sans-I/O like the protocol: it takes the events of ``krang_hw.protocol.KrangProtocol``
(each with the kernel timestamp of its frame) and the torque commands as they are sent, and
reads no clock, so the same frames give bit-identical estimates online and offline.

- ``ImuSample``: while the robot stands on its stand, the last ``init_s`` seconds of
  samples are the standing data (``StandingInit``: it must stand still); ``start()``, when
  the robot leaves the stand, initializes the filter from them. From then on each sample is
  one gyro + accelerometer update at its own timestamp. The filter does not run while the
  robot is held: the Kane model assumes it is free, and a held robot that does not fall
  would be explained away as an accelerometer bias. ``auto_start`` starts as soon as the
  standing data are complete (a simulation that releases the robot then).
- ``WheelFeedback`` POSITION (rad, wheel relative to the body, robot signs): one wheel's
  encoder update at its frame's timestamp, relative to the positions at initialization.
- ``WheelFeedback`` CURRENT (A): the torque the EKF integrates when no command has been
  sent for ``command_timeout_s`` (``TorqueInput``).
- ``command(t, tau_l, tau_r)``: each torque command (N·m at the wheels), as sent; or
  ``CurrentCommandSeen`` (A, from a log's own command frames), converted the same way.
- Everything else (velocity and statusword feedback, faults, losses) is counted only.

Start: ``start="stand"`` is the above (the robot on its stand, ``start()`` when it leaves);
``"flying"`` initializes in motion from the first ``FlyingInit`` window (a log or a
restarted daemon joining a robot that balances or drives: no standstill needed);
``"auto"`` uses standing data when the first ``init_s`` are still and the wheels do not
turn, and starts flying as soon as motion is seen. ``start_kind`` says which was used.

Divergence: after an update that leaves the filter lost (``ekf_cycle.diverged``: a state
or variance not finite, the body past horizontal, rates or speed the robot cannot reach),
the filter stops and starts again in flight from the next ``FlyingInit`` window, whatever
the start mode (a robot that was balancing is not on its stand); x and ψ go on from the
last update before it, so a controller's position does not jump. ``counts["restarts"]``
counts them.

Frame timing: each measurement is dated its frame's timestamp minus the tuning's latency
for that device (``encoder_latency_s`` per drive, ``imu_latency_s``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from estimator import ekf_kernel as kern
from estimator.ekf import EkfTuning, FlyingInit, KrangEkf, StandingInit, UpdateResults
from estimator.online import TorqueInput
from estimator.params import DriveTrain, ImuParams, RobotParams
from krang_hw.amc_codec import Pdo
from krang_hw.app import feed_kernel as fk
from krang_hw.imu_stream import ImuSample
from krang_hw.protocol import CurrentCommandSeen, Event, Side, WheelFeedback

START_MODES = ("stand", "auto", "flying")
MOVING_WHEEL_RATE = 0.05  # rad/s relative to the body: above it the wheels turn
# a drive's position stamped closer than this after its previous one was not stamped when it
# arrived: a drive sending every millisecond cannot (queueing on the bus moves a frame by at
# most a few hundred µs); a host that stalled stamps the frames it then reads together. Such
# a position's time is unknown, so it is not used (counted as ``bunched``): dated with the
# burst's stamp it would pull the filter back, and the next, newer positions would then look
# like a spinning wheel. (The DMU's signals change too slowly for a late stamp to matter.)
MIN_SAMPLE_SPACING_S = 2e-4

__all__ = ["Estimate", "EstimatorFeed"]
_IDX = {Side.LEFT: 0, Side.RIGHT: 1}

Vec = NDArray[np.float64]


@dataclass(frozen=True)
class Estimate:
    """The estimate after an update: time s, state (x, ψ, φ, ẋ, ψ̇, φ̇) in m, rad, rad, m/s,
    rad/s, rad/s, their standard deviations, and where the EKF's torque came from."""

    t: float
    state: Vec
    sigma: Vec
    torque_source: str


# x, ψ and the encoders' c and ζ: the states an offset of the pose against the encoders moves
_POSE_OFFSETS = (0, 1, 15, 20)


@dataclass(frozen=True)
class _EncodersBefore:
    """What the encoders' model of a filter that a gap stopped said, before it is forgotten:
    the zero (rad), c, ζ (rad), the latency errors δ (s), the wheel rates ω₀ the zero was
    taken at (rad/s), the slips' offsets (rad), and the covariance of x and ψ (m², m·rad,
    rad²)."""

    zero: tuple[float, float]
    c: float
    zeta: float
    delta: tuple[float, float]
    omega0: tuple[float, float]
    offset: tuple[float, float]
    pose_cov: tuple[float, float, float]  # P[0,0], P[0,1], P[1,1]

    @classmethod
    def of(cls, ekf: KrangEkf, ff: NDArray[np.float64]) -> _EncodersBefore:
        x, zr = ekf.x, ekf.zero_rates
        off = ekf.encoder_offset
        return cls((float(ff[fk.FF_ZERO]), float(ff[fk.FF_ZERO + 1])), float(x[15]),
                   float(x[20]), (float(x[18]), float(x[19])), zr, (off[0], off[1]),
                   (float(ekf.P[0, 0]), float(ekf.P[0, 1]), float(ekf.P[1, 1])))


class EstimatorFeed:
    """Events in, estimates out. ``on_event`` returns True when the filter was updated."""

    def __init__(self, robot: RobotParams, imu: ImuParams, drivetrain: DriveTrain,
                 tuning: EkfTuning | None = None, init_s: float = 1.0,
                 command_timeout_s: float = 0.1, auto_start: bool = False,
                 start: str = "stand", flying_window_s: float = 0.02) -> None:
        if start not in START_MODES:
            raise ValueError(f"start must be one of {START_MODES}, got {start!r}")
        self.auto_start = auto_start
        self.start_mode = start
        self.start_kind: str | None = None  # "standing" or "flying" once started
        self.imu_params = imu
        self.ekf = KrangEkf(robot, imu, tuning)
        tn = self.ekf.tuning
        self.init = StandingInit(imu, robot, duration_s=init_s)
        self.flying = FlyingInit(window_s=flying_window_s)
        self.last_update: UpdateResults | None = None  # of the newest on_event that updated
        self.torque = TorqueInput(self.ekf, drivetrain.wheel_torque_per_amp(),
                                  command_timeout_s)
        # the state the compiled rules (feed_kernel.feed_event) keep: latencies, the
        # encoders' zero, the last positions, currents and commands, counts
        self.ff, self.fc = fk.new_state(
            (float(tn.encoder_latency_s[0]), float(tn.encoder_latency_s[1])),
            tn.imu_latency_s, MIN_SAMPLE_SPACING_S, tn.stale_s,
            tn.restart_after_gap_s)
        self._v = np.zeros(6)
        self._out = np.empty(kern.OUT_SIZE)
        self._restarts_seen = 0  # fc[C_RESTARTS] when last restarted
        self._restarting = False  # diverged: the next start is a flying one
        self._pose_zero_rates = (0.0, 0.0)  # the first start's, kept through a restart
        self._gaps_seen = 0  # fc[C_GAP_RESTARTS] when last restarted
        # a restart after a gap: the encoders' model before it (their angles still say the
        # pose); None after a divergence
        self._before: _EncodersBefore | None = None
        fk.warm_up(self.ekf.kernel_arrays(), self.torque.ts, self.torque.ti, self.ff, self.fc)

    @property
    def counts(self) -> dict[str, int]:
        """Events by what became of them (feed_kernel.COUNTS)."""
        return {n: int(c) for n, c in zip(fk.COUNTS, self.fc, strict=True)}

    def _position(self, side: Side) -> float | None:
        v = float(self.ff[fk.FF_POSITION + _IDX[side]])
        return None if math.isnan(v) else v

    @property
    def initialized(self) -> bool:
        return self.ekf.t is not None

    @property
    def restarting(self) -> bool:
        """The filter diverged and waits for its start in flight."""
        return self._restarting

    @property
    def ready(self) -> bool:
        """Standing data complete (``init_s`` of still IMU samples, both wheels' positions):
        ``start()`` may be called."""
        return (not self._restarting and self._position(Side.LEFT) is not None
                and self._position(Side.RIGHT) is not None and self.init.ready)

    def start(self, t: float | None = None) -> Estimate:
        """The robot leaves its stand at ``t`` s (default: the last standing sample's time,
        on the frames' clock): initialize the filter from the standing data."""
        if self.initialized:
            raise RuntimeError("EstimatorFeed.start: already started")
        if self._restarting:
            raise RuntimeError("EstimatorFeed.start: the filter diverged and restarts in "
                               "flight, not from standing data")
        if not self.ready:
            raise RuntimeError(
                f"EstimatorFeed.start: standing data incomplete (need {self.init.duration_s} s "
                f"of still IMU samples and both wheels' positions; have "
                f"{self.init.span_s():.2f} s, restarts for motion: {self.init.restarts})")
        left, right = self._position(Side.LEFT), self._position(Side.RIGHT)
        assert left is not None and right is not None
        self.ekf.initialize_standing(self.init.last_t() if t is None else t, self.init)
        self.ff[fk.FF_ZERO], self.ff[fk.FF_ZERO + 1] = left, right
        self.start_kind = "standing"
        est = self.estimate()
        assert est is not None
        return est

    def start_flying(self) -> Estimate:
        """Initialize in motion now, from the newest window of the sensors
        (``KrangEkf.initialize_flying``); the encoders' zero is the wheels' angles
        extrapolated to that instant."""
        if self.initialized:
            raise RuntimeError("EstimatorFeed.start_flying: already started")
        if not self.flying.ready:
            raise RuntimeError("EstimatorFeed.start_flying: need two IMU samples and two "
                               "angles of each wheel first")
        t = self.flying.last_t()
        self.ekf.initialize_flying(t, self.flying, self.imu_params)
        zero = self.flying.angles_at(t)
        self.ff[fk.FF_ZERO], self.ff[fk.FF_ZERO + 1] = float(zero[0]), float(zero[1])
        if self._restarting:
            self._restarting = False
            self.ekf.pose_zero_rates = self._pose_zero_rates  # x and ψ go on in its frame
            if self._before is not None:
                self._go_on_from_encoders(self._before)
            else:
                self._go_on_from_kept()
        self.start_kind = "flying"
        est = self.estimate()
        assert est is not None
        return est

    def _go_on_from_kept(self) -> None:
        """x and ψ of a restart: those of the last update before the divergence, carried
        to the new start at their rates then (not 0: the robot drove on during the new
        start's window). The encoders' zero moves with them, so that their readings say the
        same pose (each encoder reads BR x ± BL ψ + φ + c relative to its zero, c = -φ at
        the start)."""
        ekf, ff = self.ekf, self.ff
        assert ekf.t is not None
        dt = ekf.t - ff[fk.FF_KEPT_T] if math.isfinite(ff[fk.FF_KEPT_T]) else 0.0
        x0 = float(ff[fk.FF_KEPT] + ff[fk.FF_KEPT + 2] * dt)
        psi0 = float(ff[fk.FF_KEPT + 1] + ff[fk.FF_KEPT + 3] * dt)
        ekf.x[0], ekf.x[1] = x0, psi0
        br, bl = ekf.wheel_geometry()
        self.ff[fk.FF_ZERO] -= br * x0 - bl * psi0
        self.ff[fk.FF_ZERO + 1] -= br * x0 + bl * psi0

    def _go_on_from_encoders(self, before: _EncodersBefore) -> None:
        """x and ψ of a restart after a gap: what the encoders rolled through it. Each
        encoder's reading against the zero from before the gap is the old model's
        BR x ± BL (ψ + ζ) + φ + c - (ω - ω₀) δ + its slips' offset (``ekf_kernel.
        _wheel_row``), with that model's c, ζ, δ, ω₀ and offsets and the new start's φ and
        wheel rates ω. Across 0.5 s of krang-drive-1 cut out, the kept rates put x 5.2 cm
        and ψ 12° off."""
        ekf, ff = self.ekf, self.ff
        br, bl = ekf.wheel_geometry()
        omega = ekf.zero_rates  # the new start's, where its zero was taken
        rel = [float(ff[fk.FF_ZERO + i]) - before.zero[i] - before.offset[i]
               + (omega[i] - before.omega0[i]) * before.delta[i] for i in (0, 1)]
        x0 = (0.5 * (rel[0] + rel[1]) - float(ekf.x[2]) - before.c) / br
        psi0 = 0.5 * (rel[1] - rel[0]) / bl - before.zeta
        ekf.x[0], ekf.x[1] = x0, psi0
        # Offsets of the pose against the encoders, which read BR x + c and ψ + ζ and so
        # cannot see them: of x against c (δc = -BR δx) and of ψ against ζ (δζ = -δψ), so
        # that the first encoder updates do not take them away. x took the new start's φ
        # error with it (σ_φ / BR); and a restart knows x and ψ no better than the filter
        # before the gap did, whose zero, ζ and δ it carries on from (the 150-ms gaps of
        # krang-drive-1 left ψ 4e-4 rad off with the new start's σ of 2e-5)
        xx, xp, pp = before.pose_cov
        xx += float(ekf.P[2, 2]) / (br * br)
        j = np.array([[1.0, 0.0], [0.0, 1.0], [-br, 0.0], [0.0, -1.0]])
        idx = np.ix_(_POSE_OFFSETS, _POSE_OFFSETS)
        ekf.P[idx] += j @ np.array([[xx, xp], [xp, pp]]) @ j.T
        ff[fk.FF_ZERO] -= br * x0 - bl * psi0
        ff[fk.FF_ZERO + 1] -= br * x0 + bl * psi0

    def _diverged(self) -> None:
        """feed_event stopped a diverged filter (or one that a gap stopped): forget this
        start and restart in flight."""
        gap = int(self.fc[fk.C_GAP_RESTARTS]) != self._gaps_seen
        self._gaps_seen = int(self.fc[fk.C_GAP_RESTARTS])
        self._before = _EncodersBefore.of(self.ekf, self.ff) if gap else None
        self._restarts_seen = int(self.fc[fk.C_RESTARTS])
        self._pose_zero_rates = self.ekf.pose_zero_rates
        self.ekf.forget()
        self.flying = FlyingInit(window_s=self.flying.window_s)
        self.start_kind = None
        self._restarting = True

    def _maybe_start(self, t: float) -> None:
        """Before initialization, after each sample: start as the start mode says (in
        flight after a divergence)."""
        mode = self.start_mode
        if mode == "flying" or self._restarting:
            if self.flying.ready:
                self.start_flying()
            return
        if mode == "auto" and self.flying.ready:
            moving = (self.init.restarts > 0
                      or float(np.max(np.abs(self.flying.wheel_rates()))) > MOVING_WHEEL_RATE)
            if moving:
                self.start_flying()
                return
        if (self.auto_start or mode == "auto") and self.ready:
            self.start(t)

    def command(self, t: float, tau_l: float, tau_r: float) -> None:
        """A torque command (N·m per wheel) sent at ``t`` s."""
        self.fc[fk.C_COMMANDS] += 1
        self.torque.commanded(t, (tau_l, tau_r))

    def on_event(self, ev: Event) -> bool:
        """One protocol event; True when it updated the filter (``last_update``)."""
        v = self._v
        if isinstance(ev, ImuSample):
            v[0], v[1], v[2] = ev.gyro
            v[3], v[4], v[5] = ev.accel
            code = self._compiled(fk.EV_IMU, 0, ev.t)
            if code == fk.PRE_INIT:
                return self.before_init(ev)
            if code == fk.UPDATED:
                self.last_update = UpdateResults(ev.t - self.ff[fk.FF_LAT_IMU], self._out)
            return code == fk.UPDATED
        kind, side = fk.EV_OTHER, 0
        if isinstance(ev, WheelFeedback) and ev.value is not None:
            if ev.pdo == Pdo.POSITION:
                kind = fk.EV_POSITION
            elif ev.pdo == Pdo.CURRENT:
                kind = fk.EV_CURRENT
            side, v[0] = _IDX[ev.side], ev.value
        elif isinstance(ev, CurrentCommandSeen):
            kind, side, v[0] = fk.EV_COMMAND, _IDX[ev.side], ev.current
        if kind == fk.EV_OTHER:  # counted only (feed_event's rule, without the call)
            self.fc[fk.C_OTHER] += 1
            return False
        t = ev.t
        code = self._compiled(kind, side, t)
        if code == fk.PRE_INIT:
            if kind == fk.EV_POSITION and v[0] != ev.value:  # a jump taken out
                ev = dataclasses.replace(ev, value=float(v[0]))  # type: ignore[type-var]
            return self.before_init(ev)
        if code == fk.UPDATED:
            self.last_update = UpdateResults(t - self.ff[fk.FF_LAT_ENC + side], self._out)
        return code == fk.UPDATED

    def _compiled(self, kind: int, side: int, t: float) -> int:
        self._out = np.empty(kern.OUT_SIZE)
        return int(fk.feed_event(self.ekf.kernel_arrays(), self.torque.ts, self.torque.ti,
                                 self.ff, self.fc, kind, side, t, self._v, self._out))

    def before_init(self, ev: ImuSample | WheelFeedback) -> bool:
        """The rest of ``on_event`` for an IMU sample or a position that
        ``feed_kernel.feed_event`` returned PRE_INIT for (the filter does not run yet):
        into the standing and flying initialization, which may start the filter. Returns
        False (no update)."""
        if self.fc[fk.C_RESTARTS] != self._restarts_seen:
            self._diverged()
        if isinstance(ev, ImuSample):
            return self._imu_before_init(ev)
        return self._position_before_init(ev)

    def _imu_before_init(self, ev: ImuSample) -> bool:
        t = ev.t - self.ff[fk.FF_LAT_IMU]
        self.init.add(t, ev.gyro, ev.accel)
        self.flying.add_imu(t, ev.gyro, ev.accel)
        self.fc[fk.C_BEFORE_INIT] += 1
        self._maybe_start(t)
        return False

    def _position_before_init(self, ev: WheelFeedback) -> bool:
        assert ev.value is not None  # not bunched, and kept (feed_event)
        side = _IDX[ev.side]
        t = ev.t - self.ff[fk.FF_LAT_ENC + side]
        self.flying.add_wheel(side, t, ev.value)
        self.fc[fk.C_BEFORE_INIT] += 1
        if self.start_mode != "stand" or self._restarting:
            self._maybe_start(t)
        return False

    def estimate(self) -> Estimate | None:
        """The current estimate, or None before initialization."""
        ekf = self.ekf
        if ekf.t is None:
            return None
        return Estimate(ekf.t, ekf.state, ekf.reported_sigma(), self.torque.source)
