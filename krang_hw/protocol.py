"""Everything Krang's bus says, routed and accounted for, as one pure object.

``KrangProtocol`` owns the two drives' start-up machines and feedback, the DMU stream and
the torque path. ``receive(frame, now)`` returns typed events; ``poll(now)`` returns frames
to send (start-up requests, DMU toggle, watchdog zeros). ``now`` is the caller's monotonic
clock; frame timestamps (kernel receive time) stay on the data they carry.

Every received frame lands in exactly one ``frames`` counter, so the counters account for
all traffic: drive_feedback, sdo_response, imu, own_tx (our own or another master's
requests), unknown_in_range (an ID inside our COB-ID ranges that nobody sends), foreign
(other IDs), malformed (wrong DLC or values; also counted by reason in ``malformed``).
Nothing in here raises on bad input.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

from krang_hw.amc_codec import Pdo, build_current_command, parse_current_command, unpack_feedback
from krang_hw.canopen_codec import NMT_ID, build_sdo_download, sdo_rx_id, sdo_tx_id
from krang_hw.dmu_codec import ACCEL_ID, RATE_ID, TOGGLE_ID
from krang_hw.ds402 import DriveState, state_of
from krang_hw.frames import Frame, ProtocolError, fast_init
from krang_hw.imu_stream import ImuSample, ImuStream, ImuStreamParams, StreamState
from krang_hw.scaling import DriveScaling
from krang_hw.startup import DriveConstants, DriveStartup, StartupParams, StartupState
from krang_hw.torque import TorqueLimits, TorquePath, TripReason

__all__ = [
    "CurrentCommandSeen",
    "DriveFault",
    "DriveLost",
    "ImuLost",
    "KrangProtocol",
    "ProtocolConfig",
    "Side",
    "WheelFeedback",
]


class Side(enum.Enum):
    LEFT = "left"
    RIGHT = "right"


@fast_init
@dataclass(frozen=True, slots=True)
class WheelFeedback:
    """One feedback TPDO of one wheel, decoded to SI in robot signs. ``value`` is rad
    (POSITION), rad/s (VELOCITY), A (CURRENT) or None (STATUSWORD)."""

    side: Side
    pdo: Pdo
    t: float
    value: float | None
    statusword: int


@fast_init
@dataclass(frozen=True, slots=True)
class DriveFault:
    side: Side
    t: float
    statusword: int


@fast_init
@dataclass(frozen=True, slots=True)
class DriveLost:
    side: Side
    age_s: float


@fast_init
@dataclass(frozen=True, slots=True)
class ImuLost:
    age_s: float


@fast_init
@dataclass(frozen=True, slots=True)
class CurrentCommandSeen:
    """A current command (RPDO 0x2E2/0x2E9) seen on the bus: in a log, the host's own
    commands; online, another master's. ``current`` A in robot signs (the mirror undone),
    at the frame's timestamp ``t`` s."""

    side: Side
    t: float
    current: float
    controlword: int


Event = WheelFeedback | ImuSample | DriveFault | DriveLost | ImuLost | CurrentCommandSeen


@dataclass(frozen=True)
class ProtocolConfig:
    left_node: int = 0x20
    right_node: int = 0x21
    startup: StartupParams = field(default_factory=StartupParams)
    imu: ImuStreamParams = field(default_factory=ImuStreamParams)
    limits: TorqueLimits = field(default_factory=TorqueLimits)
    # feedback older than this: the drive is lost. 50 ms, the watchdog: a Python host on a
    # busy machine misses 20 ms now and then (measured in krang demo on 2 cores)
    drive_timeout_s: float = 0.05
    zero_on_imu_loss: bool = True
    counts_per_rev: int = 4000
    gear_ratio: float = 15.0
    torque_constant: float = 0.0847


@dataclass
class _Drive:
    side: Side
    node: int
    startup: DriveStartup
    scaling: DriveScaling | None = None
    last_feedback: float | None = None  # monotonic
    state: DriveState | None = None
    statusword: int | None = None
    position: float | None = None
    velocity: float | None = None
    current: float | None = None
    lost: bool = False
    # rad, rad/s or A per raw unit of each feedback TPDO, robot signs: ``scaling``'s (sign ·
    # signal factor; ±1 is exact, so the same bits as its decode_* methods)
    factors: dict[Pdo, float] = field(default_factory=dict)


class KrangProtocol:
    def __init__(self, config: ProtocolConfig | None = None) -> None:
        self.config = cfg = config or ProtocolConfig()
        self.drives = {
            Side.LEFT: _Drive(Side.LEFT, cfg.left_node,
                              DriveStartup(cfg.left_node, "left", cfg.startup)),
            Side.RIGHT: _Drive(Side.RIGHT, cfg.right_node,
                               DriveStartup(cfg.right_node, "right", cfg.startup)),
        }
        self.imu = ImuStream(cfg.imu)
        self.torque: TorquePath | None = None
        self.frames = dict.fromkeys(("drive_feedback", "sdo_response", "imu", "own_tx",
                                     "unknown_in_range", "foreign", "malformed"), 0)
        self.malformed: dict[str, int] = {}
        self.frames_total = 0  # = sum(self.frames.values()) always
        self._resetting: set[Side] = set()
        self.events = {"drive_faults": 0, "drives_lost": 0, "imu_lost": 0}
        self._imu_lost_reported = False
        self._own = {NMT_ID, TOGGLE_ID}
        self._routes: dict[int, tuple[_Drive, Pdo | None]] = {}
        self._commands: dict[int, _Drive] = {}
        self._in_range: set[int] = set()
        for d in self.drives.values():
            self._own.add(sdo_rx_id(d.node))
            for k in Pdo:
                cob = 0x200 + 7 * d.node + int(k)
                if k == Pdo.CURRENT_COMMAND:
                    self._commands[cob] = d
                if k in (Pdo.POSITION_COMMAND, Pdo.VELOCITY_COMMAND, Pdo.CURRENT_COMMAND):
                    self._own.add(cob)
                else:
                    self._routes[cob] = (d, k)
            self._routes[sdo_tx_id(d.node)] = (d, None)
            # the drives' whole PDO and SDO blocks count as "ours"
            self._in_range.update(range(0x200 + 7 * d.node, 0x200 + 7 * d.node + 7))
            self._in_range.update((0x180 + d.node, 0x280 + d.node, 0x380 + d.node,
                                   0x480 + d.node, 0x700 + d.node, 0x080 + d.node))
        self._in_range.update((RATE_ID, ACCEL_ID))

    @property
    def own_ids(self) -> frozenset[int]:
        """The IDs of the frames this host sends (commands, SDO requests, NMT, the DMU's
        toggle): the rest come from the devices."""
        return frozenset(self._own)

    # --- start-up ---
    def start(self, now: float) -> list[Frame]:
        """Begin both drives' start-up and the DMU's listen window."""
        out: list[Frame] = []
        for d in self.drives.values():
            out += d.startup.start(now)
        out += self.imu.start(now)
        return out

    @property
    def drives_ready(self) -> bool:
        return all(d.startup.state == StartupState.DONE for d in self.drives.values())

    @property
    def startup_failed(self) -> list[str]:
        return [d.startup.error or "" for d in self.drives.values()
                if d.startup.state == StartupState.FAILED]

    def constants(self, side: Side) -> DriveConstants | None:
        return self.drives[side].startup.constants

    def assume_constants(self, constants: DriveConstants) -> list[Side]:
        """Join a stream mid-way (a log without its start-up, a restarted listener): decode
        the drives that have no constants yet with these (k_p, k_s, k_i: from the
        configuration), as if their start-up had read them. Returns the sides assumed."""
        return [side for side in self.drives if self.assume_constants_for(side, constants)]

    def assume_constants_for(self, side: Side, constants: DriveConstants) -> bool:
        """As ``assume_constants``, for one drive (each drive read its own at start-up).
        False when that drive already has constants."""
        d = self.drives[side]
        if d.scaling is not None:
            return False
        self._on_drive_ready(d, constants)
        return True

    def reset_faults(self, now: float) -> list[Frame]:
        """Fault reset on request: every drive in fault (or lost) runs the start-up again
        (its controlword steps include the fault reset); when all are enabled again the
        torque path's latch is cleared. Until then the motors stay at zero."""
        out: list[Frame] = []
        for d in self.drives.values():
            if d.state == DriveState.FAULT or d.lost:
                self._resetting.add(d.side)
                out += d.startup.start(now)
        return out

    def _on_startup_done(self, d: _Drive) -> None:
        sw = d.startup.statusword
        if sw is not None:  # read back just now: newer than the last TPDO's statusword
            d.statusword, d.state = sw, state_of(sw)
        if d.scaling is None:
            self._on_drive_ready(d)
        if d.side in self._resetting:
            self._resetting.discard(d.side)
            d.lost = False
            if not self._resetting and self.torque is not None:
                self.torque.clear()

    def _on_drive_ready(self, d: _Drive, constants: DriveConstants | None = None) -> None:
        c = constants or d.startup.constants
        assert c is not None
        cfg = self.config
        d.scaling = DriveScaling(c.k_p, c.k_s, c.k_i, sign=1 if d.side == Side.LEFT else -1,
                                 counts_per_rev=cfg.counts_per_rev, gear_ratio=cfg.gear_ratio,
                                 torque_constant=cfg.torque_constant)
        sc = d.scaling
        d.factors = {Pdo.POSITION: sc.sign * sc.position.factor,
                     Pdo.VELOCITY: sc.sign * sc.velocity.factor,
                     Pdo.CURRENT: sc.sign * sc.current_feedback.factor}
        left, right = self.drives[Side.LEFT], self.drives[Side.RIGHT]
        if left.scaling is not None and right.scaling is not None and self.torque is None:
            self.torque = TorquePath(left.node, right.node, left.scaling, right.scaling,
                                     cfg.limits)

    # --- receive ---
    def receive(self, frame: Frame, now: float) -> tuple[list[Event], list[Frame]]:
        """Route one received frame. Returns (events, frames to send)."""
        self.frames_total += 1
        try:
            return self._receive(frame, now)
        except (ProtocolError, ValueError) as exc:
            self.frames["malformed"] += 1
            key = f"0x{frame.can_id:03X} {type(exc).__name__}"
            self.malformed[key] = self.malformed.get(key, 0) + 1
            return [], []

    def _receive(self, frame: Frame, now: float) -> tuple[list[Event], list[Frame]]:
        cid = frame.can_id
        route = self._routes.get(cid)
        if route is not None:
            d, pdo = route
            if pdo is None:
                was_done = d.startup.state == StartupState.DONE
                out = d.startup.handle(frame, now)
                self.frames["sdo_response"] += 1
                if not was_done and d.startup.state == StartupState.DONE:
                    self._on_startup_done(d)
                return [], out
            return self._feedback(d, pdo, frame, now)
        if cid in (RATE_ID, ACCEL_ID):
            sample = self.imu.handle(frame, now)
            self.frames["imu"] += 1
            self._imu_lost_reported = False
            return ([sample] if sample is not None else []), []
        if cid in self._own:
            cmd = self._commands.get(cid)
            if cmd is not None and cmd.scaling is not None:
                cw, counts = parse_current_command(frame)  # raises before it is counted
                self.frames["own_tx"] += 1
                return [CurrentCommandSeen(cmd.side, frame.timestamp,
                                           cmd.scaling.decode_current_command(counts), cw)], []
            self.frames["own_tx"] += 1
        elif cid in self._in_range:
            self.frames["unknown_in_range"] += 1
        else:
            self.frames["foreign"] += 1
        return [], []

    def _feedback(self, d: _Drive, pdo: Pdo, frame: Frame,
                  now: float) -> tuple[list[Event], list[Frame]]:
        sw, raw = unpack_feedback(pdo, frame.data)
        factor = d.factors.get(pdo)  # none before the drive's constants are known
        value = None if raw is None or factor is None else raw * factor
        self.frames["drive_feedback"] += 1
        d.last_feedback = now
        d.lost = False
        d.statusword = sw
        prev, d.state = d.state, state_of(sw)
        if pdo == Pdo.POSITION:
            d.position = value
        elif pdo == Pdo.VELOCITY:
            d.velocity = value
        elif pdo == Pdo.CURRENT:
            d.current = value
        events: list[Event] = [WheelFeedback(d.side, pdo, frame.timestamp, value, sw)]
        if d.state != DriveState.FAULT or prev == DriveState.FAULT:
            return events, []
        out: list[Frame] = []
        self.events["drive_faults"] += 1
        events.append(DriveFault(d.side, frame.timestamp, sw))
        if self.torque is not None:
            out += self.torque.trip(TripReason.DRIVE_FAULT, now)
        return events, out

    # --- time ---
    def poll(self, now: float) -> tuple[list[Event], list[Frame]]:
        """Timeouts: start-up retries, DMU toggling and stalls, drive and IMU liveness, the
        torque watchdog. Call every few ms."""
        events: list[Event] = []
        out: list[Frame] = []
        for d in self.drives.values():
            was_done = d.startup.state == StartupState.DONE
            out += d.startup.poll(now)
            if not was_done and d.startup.state == StartupState.DONE:
                self._on_startup_done(d)
            if (d.scaling is not None and d.last_feedback is not None and not d.lost
                    and now - d.last_feedback > self.config.drive_timeout_s):
                d.lost = True
                self.events["drives_lost"] += 1
                events.append(DriveLost(d.side, now - d.last_feedback))
                if self.torque is not None:
                    out += self.torque.trip(TripReason.DRIVE_LOST, now)
        out += self.imu.poll(now)
        if self.imu.state == StreamState.STALLED and not self._imu_lost_reported:
            self._imu_lost_reported = True
            self.events["imu_lost"] += 1
            events.append(ImuLost(self.imu.params.stall_s))
            if self.config.zero_on_imu_loss and self.torque is not None:
                out += self.torque.trip(TripReason.IMU_LOST, now)
        if self.torque is not None:
            out += self.torque.poll(now)
        return events, out

    # --- commands ---
    def command_torque(self, tau_l: float, tau_r: float, now: float) -> list[Frame]:
        """Wheel torques N·m through the torque path. Before both drives are up nothing is
        sent (there is no scaling to encode with), and the attempt is counted."""
        if self.torque is None:
            self.malformed["torque before start-up"] = (
                self.malformed.get("torque before start-up", 0) + 1)
            return []
        return self.torque.command(tau_l, tau_r, now)

    def shutdown_frames(self, now: float) -> list[Frame]:
        """Zero current to both drives, then controlword Shutdown by SDO (no answer awaited).
        Safe to call at any time, also before start-up finished."""
        out: list[Frame] = []
        if self.torque is not None:
            out += self.torque.trip(TripReason.SHUTDOWN, now)
        else:
            out += [build_current_command(d.node, 0) for d in self.drives.values()]
        out += [build_sdo_download(d.node, 0x6040, 0, 0x06, 2) for d in self.drives.values()]
        return out

    def counters(self) -> dict[str, object]:
        c: dict[str, object] = {"frames": dict(self.frames), "malformed": dict(self.malformed),
                                "events": dict(self.events), "imu": self.imu.counters()}
        if self.torque is not None:
            t = self.torque

            def ms(s: float | None) -> float | None:
                return None if s is None else s * 1e3

            c["torque"] = {**t.counts, "watchdog_late_max_ms": ms(t.watchdog_late_max_s),
                           "watchdog_late_ms": ms(t.watchdog_late_s),
                           "watchdog_poll_gap_ms": ms(t.watchdog_poll_gap_s)}
        return c
