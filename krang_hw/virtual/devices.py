"""Simulated AMC drive and DMU speaking Krang's real protocol, as pure objects (frames and
timestamps in, frames out). ``krang_hw.app.virtual_krang`` wires them to a python-can bus and
the plant simulator.

Fault injection: ``fault()`` (the drive's fault bit), ``silent`` (answers nothing, sends
nothing), ``sdo_delay_s`` (late SDO answers), ``frame_delay_s`` (every frame delayed),
and for the DMU ``drop_every`` (injectable gaps).
"""

from __future__ import annotations

import enum
import heapq
import math
from dataclasses import dataclass, field

from krang_hw.amc_codec import CONTROLWORD_CURRENT_MODE, Pdo, build_feedback, parse_current_command
from krang_hw.canopen_codec import (
    NMT_ID,
    NmtCommand,
    build_sdo_abort,
    build_sdo_download_ack,
    build_sdo_upload_reply,
    parse_nmt,
    parse_sdo_request,
    sdo_rx_id,
)
from krang_hw.dmu_codec import ACCEL_ID, RATE_ID, build_half, is_toggle
from krang_hw.ds402 import (
    Command,
    DriveState,
    TransitionError,
    command_of,
    next_state,
    statusword_of,
)
from krang_hw.frames import Frame, ProtocolError
from krang_hw.scaling import DriveScaling, ImuScaling

__all__ = ["TIMER_TOLERANCE_S", "NmtState", "VirtualDmu", "VirtualDrive"]

# s: a device's timer is due this close before its time. The plant's clock and a timer sum
# their steps with different roundings: a drive's 2-ms timer compared exactly, 1e-16 s
# "early", fired a plant step late from then on, and its frames' sampling grid jumped by
# 1 ms every few seconds
TIMER_TOLERANCE_S = 1e-9

ABORT_NO_OBJECT = 0x06020000
ABORT_READ_ONLY = 0x06010002
ABORT_LENGTH = 0x06070010
PDO_DISABLED = 1 << 31


class NmtState(enum.Enum):
    PRE_OPERATIONAL = "pre-operational"
    OPERATIONAL = "operational"
    STOPPED = "stopped"


@dataclass
class _Obj:
    value: int
    size: int
    writable: bool


@dataclass
class VirtualDrive:
    """An AMC drive: SDO server, NMT, the controlword state machine, Timer-1 TPDOs and the
    current command. Values in and out are in robot signs; ``sign`` mirrors the right drive
    on the bus, as the real one is mounted."""

    node_id: int
    k_p: int = 600
    k_s_raw: int = 20 * 65536  # 0x20D8.24: 20 kHz as value / 65536 kHz
    k_i: int = 1
    sign: int = 1
    sdo_delay_s: float = 0.0
    frame_delay_s: float = 0.0
    silent: bool = False
    # start-up can need "a couple tries": refuse 'enable operation' this many times
    refuse_enable: int = 0

    def __post_init__(self) -> None:
        self.scaling = DriveScaling(self.k_p, self.k_s_raw / 65536 * 1000, self.k_i, self.sign)
        self.nmt = NmtState.PRE_OPERATIONAL
        self.state = DriveState.SWITCH_ON_DISABLED
        self.controlword = 0
        self.mode = 0
        self.command_counts = 0
        self.position = 0.0  # rad at the wheel, robot signs
        self.velocity = 0.0
        self.invalid_commands = 0
        self.rx_frames = 0
        self._queue: list[tuple[float, int, Frame]] = []
        self._seq = 0
        self._next_tpdo = 0.0
        od: dict[tuple[int, int], _Obj] = {
            (0x20D8, 0x0C): _Obj(self.k_p, 2, False),
            (0x20D8, 0x24): _Obj(self.k_s_raw, 4, False),
            (0x2032, 0x08): _Obj(self.k_i, 2, False),
            (0x2120, 0x00): _Obj(0, 4, True),
            (0x2121, 0x00): _Obj(0, 4, True),
            (0x6040, 0x00): _Obj(0, 2, True),
            (0x6041, 0x00): _Obj(0, 2, False),
            (0x6060, 0x00): _Obj(0, 1, True),
        }
        for comm in (0x1402, 0x1403, 0x1404, 0x1800, 0x1802, 0x1803, 0x1804):
            od[(comm, 1)] = _Obj(PDO_DISABLED, 4, True)
            od[(comm, 2)] = _Obj(0xFF, 1, True)
        self.od = od

    # --- state seen from outside ---
    @property
    def statusword(self) -> int:
        return statusword_of(self.state)

    @property
    def current(self) -> float:
        """Motor current the drive delivers, A, robot signs (0 unless operation enabled)."""
        if self.state != DriveState.OPERATION_ENABLED or self.nmt != NmtState.OPERATIONAL:
            return 0.0
        return self.sign * self.scaling.current_command.decode(self.command_counts)

    def fault(self) -> None:
        """Raise the fault bit: current off until a fault reset and re-enable."""
        self.state = DriveState.FAULT
        self.command_counts = 0

    def set_motion(self, position_rad: float, velocity_rad_s: float) -> None:
        """Encoder truth: wheel angle and rate relative to the body, robot signs."""
        self.position, self.velocity = position_rad, velocity_rad_s

    # --- frames in ---
    def handle(self, frame: Frame, now: float) -> None:
        """Consume one frame from the bus; answers are queued (see ``due``)."""
        if self.silent:
            return
        cid = frame.can_id
        try:
            if cid == NMT_ID:
                self._nmt(frame)
            elif cid == sdo_rx_id(self.node_id):
                self.rx_frames += 1
                self._sdo(frame, now)
            elif cid == 0x200 + 7 * self.node_id + Pdo.CURRENT_COMMAND:
                self.rx_frames += 1
                self._rpdo_current(frame)
        except ProtocolError:
            self.invalid_commands += 1

    def _nmt(self, frame: Frame) -> None:
        cmd, node = parse_nmt(frame)
        if node not in (0, self.node_id):
            return
        if cmd == NmtCommand.START_REMOTE_NODE:
            self.nmt = NmtState.OPERATIONAL
        elif cmd == NmtCommand.ENTER_PRE_OPERATIONAL:
            self.nmt = NmtState.PRE_OPERATIONAL
        elif cmd == NmtCommand.STOP_REMOTE_NODE:
            self.nmt = NmtState.STOPPED
        else:  # resets
            self.nmt = NmtState.PRE_OPERATIONAL
            self.state = DriveState.SWITCH_ON_DISABLED

    def _apply_controlword(self, cw: int) -> None:
        cmd = command_of(cw, self.controlword, fault=self.state == DriveState.FAULT)
        self.controlword = cw
        if cmd is None:
            return
        if cmd == Command.ENABLE_OPERATION and self.refuse_enable > 0 \
                and self.state == DriveState.SWITCHED_ON:
            self.refuse_enable -= 1
            return
        try:
            self.state = next_state(self.state, cmd)
        except TransitionError:
            self.invalid_commands += 1

    def _sdo(self, frame: Frame, now: float) -> None:
        req = parse_sdo_request(frame)
        key = (req.index, req.subindex)
        obj = self.od.get(key)
        if obj is None:
            reply = build_sdo_abort(self.node_id, req.index, req.subindex, ABORT_NO_OBJECT)
        elif req.data is None:
            value = self.statusword if key == (0x6041, 0) else obj.value
            reply = build_sdo_upload_reply(self.node_id, req.index, req.subindex, value,
                                           obj.size)
        elif not obj.writable:
            reply = build_sdo_abort(self.node_id, req.index, req.subindex, ABORT_READ_ONLY)
        elif len(req.data) != obj.size:
            reply = build_sdo_abort(self.node_id, req.index, req.subindex, ABORT_LENGTH)
        else:
            obj.value = int.from_bytes(req.data, "little", signed=key == (0x6060, 0))
            if key == (0x6040, 0):
                self._apply_controlword(obj.value)
            elif key == (0x6060, 0):
                self.mode = obj.value
            reply = build_sdo_download_ack(self.node_id, req.index, req.subindex)
        self._send(reply, now + self.sdo_delay_s)

    def _rpdo_current(self, frame: Frame) -> None:
        if self.nmt != NmtState.OPERATIONAL:
            return
        if self.od[(0x1404, 1)].value & PDO_DISABLED:
            return
        cw, counts = parse_current_command(frame)
        if cw != self.controlword:
            self._apply_controlword(cw)
        if self.state == DriveState.OPERATION_ENABLED and cw == CONTROLWORD_CURRENT_MODE:
            self.command_counts = counts
        else:
            self.command_counts = 0

    # --- frames out ---
    def _send(self, frame: Frame, when: float) -> None:
        self._seq += 1
        heapq.heappush(self._queue, (when + self.frame_delay_s, self._seq, frame))

    def tick(self, now: float) -> None:
        """Timer 1: queue the configured TPDOs when their cycle is due."""
        if self.silent or self.nmt != NmtState.OPERATIONAL:
            return
        period_s = self.od[(0x2120, 0)].value / 1000.0
        mask = self.od[(0x2121, 0)].value
        if period_s <= 0 or now + TIMER_TOLERANCE_S < self._next_tpdo:
            return
        self._next_tpdo = (max(now, self._next_tpdo + period_s) if self._next_tpdo
                           else now + period_s)
        sc = self.scaling
        sw = self.statusword
        raw = {Pdo.POSITION: sc.encode_position(self.position)[0],
               Pdo.VELOCITY: sc.encode_velocity(self.velocity)[0],
               Pdo.CURRENT: sc.encode_current_feedback(self.current)[0]}
        for bit, (comm, pdo) in enumerate(((0x1800, Pdo.STATUSWORD), (0x1802, Pdo.POSITION),
                                           (0x1803, Pdo.VELOCITY), (0x1804, Pdo.CURRENT))):
            cob = self.od[(comm, 1)].value
            if not mask & (1 << bit) or cob & PDO_DISABLED:
                continue
            f = build_feedback(self.node_id, pdo, sw, raw.get(pdo))
            self._send(Frame(cob & 0x7FF, f.data), now)

    def due(self, now: float) -> list[Frame]:
        """Frames whose (possibly delayed) send time has come."""
        out = []
        while self._queue and self._queue[0][0] <= now:
            out.append(heapq.heappop(self._queue)[2])
        return out


@dataclass
class VirtualDmu:
    """The DMU: 0x90 [0x0F] toggles streaming; each ``tick`` while streaming emits the
    0x40/0x50 pair with a sequence number. ``drop_every`` > 0 skips every n-th sample
    (a gap in the sequence); ``drop_half_every`` drops every n-th acceleration half."""

    streaming: bool = False
    drop_every: int = 0
    drop_half_every: int = 0
    silent: bool = False
    scaling: ImuScaling = field(default_factory=ImuScaling)

    def __post_init__(self) -> None:
        self.seq = 0
        self.toggles = 0
        self._n = 0

    def handle(self, frame: Frame) -> None:
        if is_toggle(frame):
            self.toggles += 1
            self.streaming = not self.streaming

    def tick(self, gyro: tuple[float, float, float], accel: tuple[float, float, float],
             status: int = 0) -> list[Frame]:
        """One sample (rad/s, m/s² in sensor axes) if streaming."""
        if not self.streaming or self.silent:
            return []
        self._n += 1
        self.seq = (self.seq + 1) & 0xFF
        if self.drop_every and self._n % self.drop_every == 0:
            return []
        g, a = self.scaling.gyro, self.scaling.accel
        gr = [g.encode(v)[0] if math.isfinite(v) else 0 for v in gyro]
        ar = [a.encode(v)[0] if math.isfinite(v) else 0 for v in accel]
        out = [build_half(RATE_ID, *gr, status, self.seq)]
        if not (self.drop_half_every and self._n % self.drop_half_every == 0):
            out.append(build_half(ACCEL_ID, *ar, status, self.seq))
        return out
