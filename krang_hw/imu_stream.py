"""The DMU's streaming state and sample pairing, as a pure state machine.

Streaming is toggled by frame 0x90 [0x0F], so the original driver listened first and only
toggled when the stream was silent; so does this. A sample is the pair of 0x40 (rate) and
0x50 (acceleration) frames with the same sequence number; unpaired halves are discarded
and counted, as are gaps in the sequence, duplicates and non-zero status bytes.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

from krang_hw.dmu_codec import ACCEL_ID, RATE_ID, DmuHalf, build_toggle, parse_half
from krang_hw.frames import Frame, fast_init
from krang_hw.scaling import ImuScaling

__all__ = [
    "STREAM_TRANSITIONS",
    "ImuSample",
    "ImuStream",
    "ImuStreamParams",
    "StreamEvent",
    "StreamState",
]


class StreamState(enum.Enum):
    IDLE = "idle"
    LISTENING = "listening"  # waiting to see whether the DMU already streams
    TOGGLED = "toggled"  # sent 0x90, waiting for the stream to start
    STREAMING = "streaming"
    STALLED = "stalled"  # was streaming, nothing for stall_s
    FAILED = "failed"  # toggled max_toggles times without a stream


class StreamEvent(enum.Enum):
    START = "start"
    DATA = "data"
    SILENT = "listen window ended silent"
    TOGGLE_TIMEOUT = "toggle window ended silent"
    TOGGLES_EXHAUSTED = "toggled too often"
    STALL = "no data for the stall time"


T, E = StreamState, StreamEvent
STREAM_TRANSITIONS: dict[tuple[StreamState, StreamEvent], StreamState] = {
    (T.IDLE, E.START): T.LISTENING,
    (T.LISTENING, E.DATA): T.STREAMING,
    (T.LISTENING, E.SILENT): T.TOGGLED,
    (T.TOGGLED, E.DATA): T.STREAMING,
    (T.TOGGLED, E.TOGGLE_TIMEOUT): T.TOGGLED,  # toggle again
    (T.TOGGLED, E.TOGGLES_EXHAUSTED): T.FAILED,
    (T.STREAMING, E.DATA): T.STREAMING,
    (T.STREAMING, E.STALL): T.STALLED,
    (T.STALLED, E.DATA): T.STREAMING,
    (T.FAILED, E.DATA): T.STREAMING,
}
del T, E


@dataclass(frozen=True)
class ImuStreamParams:
    listen_s: float = 0.2  # how long to listen before toggling
    toggle_wait_s: float = 0.2  # how long to wait for the stream after a toggle
    max_toggles: int = 3
    stall_s: float = 0.05  # 50 samples at 1 kHz; as the drives' liveness (protocol.py)


@fast_init
@dataclass(frozen=True, slots=True)
class ImuSample:
    """One paired DMU sample in sensor axes: rad/s and m/s²; ``t`` is the kernel receive
    time of the frame that completed the pair."""

    t: float
    seq: int
    gyro: tuple[float, float, float]
    accel: tuple[float, float, float]
    status_rate: int
    status_accel: int


@dataclass
class ImuStream:
    params: ImuStreamParams = field(default_factory=ImuStreamParams)
    scaling: ImuScaling = field(default_factory=ImuScaling)

    def __post_init__(self) -> None:
        self.state = StreamState.IDLE
        self.toggles = 0
        self.last_data_t: float | None = None
        self.samples = 0
        self.gaps = 0  # samples missing from the sequence
        self.duplicates = 0
        self.unpaired = 0  # halves discarded without a partner
        self.bad_status = 0  # samples with a non-zero status byte
        self.stalls = 0
        self._deadline = 0.0
        self._pending: dict[int, DmuHalf] = {}
        self._last_seq: int | None = None
        self._g = self.scaling.gyro.factor
        self._a = self.scaling.accel.factor

    def _go(self, event: StreamEvent) -> None:
        self.state = STREAM_TRANSITIONS[(self.state, event)]

    def start(self, now: float) -> list[Frame]:
        self._go(StreamEvent.START)
        self._deadline = now + self.params.listen_s
        return []

    def poll(self, now: float) -> list[Frame]:
        """Timeouts of the listen/toggle windows and stall detection; returns frames to
        send (the toggle)."""
        st = self.state
        if st == StreamState.LISTENING and now >= self._deadline:
            self._go(StreamEvent.SILENT)
            return self._toggle(now)
        if st == StreamState.TOGGLED and now >= self._deadline:
            if self.toggles >= self.params.max_toggles:
                self._go(StreamEvent.TOGGLES_EXHAUSTED)
                return []
            self._go(StreamEvent.TOGGLE_TIMEOUT)
            return self._toggle(now)
        if (st == StreamState.STREAMING and self.last_data_t is not None
                and now - self.last_data_t > self.params.stall_s):
            self._go(StreamEvent.STALL)
            self.stalls += 1
        return []

    def _toggle(self, now: float) -> list[Frame]:
        self.toggles += 1
        self._deadline = now + self.params.toggle_wait_s
        return [build_toggle()]

    def handle(self, frame: Frame, now: float) -> ImuSample | None:
        """A 0x40 or 0x50 frame received at ``now`` (monotonic, for liveness); returns the
        sample it completes, if any. Raises ProtocolError for a malformed frame (the caller
        counts it)."""
        half = parse_half(frame)
        # (STREAMING, DATA) stays STREAMING: no table lookup (enum hashing) per frame
        if self.state is not StreamState.STREAMING and self.state != StreamState.IDLE:
            self._go(StreamEvent.DATA)
        self.last_data_t = now
        other_kind = ACCEL_ID if half.kind == RATE_ID else RATE_ID
        if self._last_seq is not None and half.seq == self._last_seq:
            self.duplicates += 1  # a half of a sample already emitted
            return None
        stale = self._pending.pop(half.kind, None)
        if stale is not None:
            self.unpaired += 1  # a second half of the same kind before its partner
        partner = self._pending.get(other_kind)
        if partner is None:
            self._pending[half.kind] = half
            return None
        if partner.seq != half.seq:
            # the partner belongs to another sample: it can no longer be paired
            del self._pending[other_kind]
            self.unpaired += 1
            self._pending[half.kind] = half
            return None
        del self._pending[other_kind]
        rate, acc = (half, partner) if half.kind == RATE_ID else (partner, half)
        if self._last_seq is not None:
            step = (half.seq - self._last_seq) % 256
            self.gaps += step - 1
        self._last_seq = half.seq
        self.samples += 1
        if rate.status or acc.status:
            self.bad_status += 1
        g, a = self._g, self._a
        return ImuSample(frame.timestamp, half.seq, (rate.x * g, rate.y * g, rate.z * g),
                         (acc.x * a, acc.y * a, acc.z * a), rate.status, acc.status)

    def counters(self) -> dict[str, int]:
        return {"samples": self.samples, "gaps": self.gaps, "duplicates": self.duplicates,
                "unpaired": self.unpaired, "bad_status": self.bad_status,
                "stalls": self.stalls, "toggles": self.toggles}
