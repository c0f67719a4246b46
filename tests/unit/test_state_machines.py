"""DS402 table, drive start-up, DMU streaming: driven directly, no bus."""

from __future__ import annotations

import numpy as np
import pytest

from krang_hw import ds402
from krang_hw.canopen_codec import build_sdo_download, sdo_tx_id
from krang_hw.dmu_codec import build_half
from krang_hw.ds402 import Command, DriveState
from krang_hw.frames import Frame, ProtocolError
from krang_hw.imu_stream import STREAM_TRANSITIONS, ImuStream, StreamEvent, StreamState
from krang_hw.protocol import ProtocolConfig
from krang_hw.startup import (
    TIMER1_CYCLE,
    TIMER1_MASK,
    TIMER1_POSITION_CURRENT,
    DriveStartup,
    StartupParams,
    StartupState,
    startup_steps,
)
from krang_hw.virtual.devices import NmtState, VirtualDrive
from tests.unit.harness import PureBus


@pytest.mark.parametrize(("state", "command"), list(ds402.TRANSITIONS))
def test_every_ds402_transition(state: DriveState, command: Command) -> None:
    """Each table entry: the virtual drive, put in ``state`` and sent ``command`` as a
    controlword by SDO, ends in the table's target and reports its statusword."""
    target = ds402.TRANSITIONS[(state, command)]
    assert ds402.state_of(ds402.statusword_of(state)) == state
    d = VirtualDrive(0x20)
    d.state = state
    d.controlword = 0x00 if command == Command.FAULT_RESET else 0x80
    d.handle(build_sdo_download(0x20, 0x6040, 0, int(command), 2), 0.0)
    assert d.state == target
    assert ds402.state_of(d.statusword) == target
    assert ds402.next_state(state, command) == target


def test_unknown_transition_is_a_typed_error() -> None:
    with pytest.raises(ds402.TransitionError, match="not valid in state 'fault'"):
        ds402.next_state(DriveState.FAULT, Command.ENABLE_OPERATION)
    assert issubclass(ds402.TransitionError, ProtocolError)


def test_statusword_table_from_the_facts() -> None:
    assert ds402.state_of(0x27) == DriveState.OPERATION_ENABLED
    assert ds402.state_of(0x0427) == DriveState.OPERATION_ENABLED  # other bits ignored
    assert ds402.state_of(0x21) == DriveState.READY_TO_SWITCH_ON
    assert ds402.state_of(0x23) == DriveState.SWITCHED_ON
    assert ds402.state_of(0x40) == DriveState.SWITCH_ON_DISABLED
    assert ds402.state_of(0x08) == DriveState.FAULT
    assert ds402.state_of(0x03) == DriveState.QUICK_STOP_ACTIVE
    assert ds402.command_of(0x8F) == Command.ENABLE_OPERATION
    assert ds402.command_of(0x8F, previous=0x8F, fault=True) is None  # no new edge
    assert ds402.command_of(0x80, previous=0x06, fault=True) == Command.FAULT_RESET


def test_startup_sequence_matches_the_facts() -> None:
    names = [s.name for s in startup_steps(0x20)]
    assert names[0] == "enter pre-operational"
    assert names[1:4] == ["k_p (peak current)", "switching frequency",
                          "k_i (feedback interpolation)"]
    cw = [(s.name, s.value) for s in startup_steps(0x20) if s.index == 0x6040]
    assert [v for _, v in cw] == [0x06, 0x80] * 3 + [0x06, 0x07, 0x0F]
    i_start = names.index("start remote node")
    assert names[i_start - 1] == "controlword Fault reset"
    assert names[-1] == "statusword"
    cob = {(s.index, s.subindex): s.value for s in startup_steps(0x20)}
    assert cob[(0x1404, 1)] == 0x2E2 and cob[(0x1800, 1)] & 0x7FF == 0x2E6
    # default Timer-1 mask: position + current (the original's 0x0F overloads the bus)
    assert cob[(0x2121, 0)] == 0x0A and cob[(0x2120, 0)] == 1
    orig = {(s.index, s.subindex): s.value for s in startup_steps(0x20, tpdo_mask=0x0F)}
    assert orig[(0x2121, 0)] == 0x0F


def test_bus_budget_of_the_tpdo_masks() -> None:
    """docs/krang-hardware.md's frame length with worst-case stuffing: all four TPDOs of both
    drives, the DMU pair and two commands each ms need 1,260 bit times per ms (126%); the
    default mask (position + current) 880 (88%)."""
    from krang_hw.bus_timing import frame_bits_worst, krang_budget

    assert [frame_bits_worst(n) for n in (2, 4, 6, 8)] == [75, 95, 115, 135]
    full = krang_budget(0x0F, 1, 1000.0, 1000.0)
    assert full.bits_per_s == 1_260_000 and full.verdict == "refuse"
    default = krang_budget(0x0A, 1, 1000.0, 1000.0)
    assert default.bits_per_s == 880_000 and default.verdict == "ok"
    assert krang_budget(0x0A, 1, 1000.0, 1000.0, bitrate=950_000).verdict == "warn"


def test_startup_against_virtual_drives() -> None:
    bus = PureBus()
    bus.start()
    assert bus.proto.drives_ready
    c = bus.proto.constants(next(iter(bus.proto.drives)))
    assert (c.k_p, c.k_s, c.k_i) == (600, 20000.0, 1)
    assert bus.left.state == DriveState.OPERATION_ENABLED and bus.left.mode == 4


def test_startup_takes_a_couple_tries() -> None:
    """The drive refuses 'enable operation' twice; the third attempt succeeds."""
    bus = PureBus()
    bus.left.refuse_enable = 2
    bus.start()
    assert bus.proto.drives_ready
    left = bus.proto.drives[next(iter(bus.proto.drives))].startup
    assert left.attempt == 3
    assert "is not 'operation enabled'" in left.history[0]


def test_startup_with_late_answers() -> None:
    """SDO answers 150 ms late: past the 100 ms timeout, each request is answered on its
    retry; start-up completes."""
    bus = PureBus()
    bus.right.sdo_delay_s = 0.15
    bus.start(max_s=60.0)
    assert bus.proto.drives_ready, bus.proto.startup_failed


def test_startup_reports_a_drive_that_never_answers() -> None:
    cfg = ProtocolConfig(startup=StartupParams(attempts=3))
    bus = PureBus(cfg)
    bus.right.silent = True
    bus.start()
    errors = bus.proto.startup_failed
    assert len(errors) == 1
    msg = errors[0]
    assert "right drive (node 0x21) did not start after 3 attempt(s)" in msg
    assert "step 2/32 'k_p (peak current)'" in msg  # the first step that needs an answer
    assert "no answer after 3 tries of 100 ms" in msg
    assert "bitrate" in msg  # says what to check


def test_startup_abort_fails_the_attempt() -> None:
    s = DriveStartup(0x20, "left", StartupParams(attempts=1))
    s.start(0.0)
    s.handle(Frame(sdo_tx_id(0x20), bytes([0x80, 0xD8, 0x20, 0x0C, 0, 0, 2, 6])), 0.001)
    assert s.state == StartupState.FAILED
    assert "0x06020000" in (s.error or "")


def test_startup_rejects_answers_for_other_objects() -> None:
    s = DriveStartup(0x20, "left")
    s.start(0.0)
    with pytest.raises(ProtocolError, match="while waiting for 0x20D8:0C"):
        s.handle(Frame(sdo_tx_id(0x20), bytes([0x60, 0x40, 0x60, 0, 0, 0, 0, 0])), 0.001)
    assert s.state == StartupState.RUNNING


@pytest.mark.parametrize(("state", "event"), list(STREAM_TRANSITIONS))
def test_every_stream_transition(state: StreamState, event: StreamEvent) -> None:
    """Drive the stream into ``state`` for real, apply ``event`` for real."""
    s = ImuStream()
    t = 0.0

    def data(seq: int = 1) -> None:
        s.handle(build_half(0x40, 0, 0, 0, 0, seq), t)

    route = {
        StreamState.IDLE: [],
        StreamState.LISTENING: ["start"],
        StreamState.TOGGLED: ["start", "silent"],
        StreamState.STREAMING: ["start", "data"],
        StreamState.STALLED: ["start", "data", "stall"],
        StreamState.FAILED: ["start", "silent", "t", "t", "t"],
    }[state]
    for step in route:
        if step == "start":
            s.start(t)
        elif step == "data":
            data()
        else:
            t += 0.25
            s.poll(t)
    assert s.state == state
    if event == StreamEvent.START:
        s.start(t)
    elif event == StreamEvent.DATA:
        data(7)
    else:
        if event == StreamEvent.TOGGLES_EXHAUSTED:
            s.toggles = s.params.max_toggles
        t += 0.25
        s.poll(t)
    assert s.state == STREAM_TRANSITIONS[(state, event)]


def test_listen_first_then_toggle() -> None:
    s = ImuStream()
    assert s.start(0.0) == []
    assert s.poll(0.1) == []  # still listening
    out = s.poll(0.21)
    assert [f.data for f in out] == [b"\x0f"] and s.state == StreamState.TOGGLED
    # already streaming: never toggled
    s2 = ImuStream()
    s2.start(0.0)
    s2.handle(build_half(0x40, 0, 0, 0, 0, 1), 0.05)
    assert s2.poll(0.06) == [] and s2.toggles == 0 and s2.state == StreamState.STREAMING
    s2.poll(0.3)
    assert s2.toggles == 0 and s2.state == StreamState.STALLED  # a stall never toggles


def test_pairing_gaps_duplicates_unpaired_status() -> None:
    s = ImuStream()
    s.start(0.0)
    t = 0.0

    def feed(kind: int, seq: int, status: int = 0, x: int = 125):
        return s.handle(Frame(kind, build_half(kind, x, 0, 0, status, seq).data, t), t)

    assert feed(0x40, 1) is None
    sample = feed(0x50, 1)
    assert sample is not None and sample.seq == 1
    assert sample.gyro[0] == pytest.approx(0.017453292519943295)  # 125 LSB = 1 °/s
    assert sample.accel[0] == pytest.approx(125 * 0.0003 * 9.80665)
    feed(0x40, 1)  # a duplicate half of sample 1
    assert s.duplicates == 1
    feed(0x40, 2)
    feed(0x40, 3)  # rate of 2 without its accel: discarded
    assert s.unpaired == 1
    assert feed(0x50, 3) is not None
    assert s.gaps == 1  # sample 2 never completed
    feed(0x40, 4, status=0x11)
    assert feed(0x50, 4).status_rate == 0x11 and s.bad_status == 1
    feed(0x40, 10)
    feed(0x50, 10)
    assert s.gaps == 1 + 5
    assert s.counters()["samples"] == 4


@pytest.mark.parametrize("period_ms", [1, 2, 3])
def test_the_virtual_drives_timer_keeps_its_grid(period_ms: int) -> None:
    """Timer 1 every ``period_ms`` on a plant clock that sums 1-ms steps: one position TPDO
    every period_ms steps for 20 s. With the timer's own sum compared exactly, a 2-ms timer
    fired a step late whenever the two sums' roundings put the plant 1e-16 s early, and its
    frames' grid jumped by 1 ms every few seconds (a drive's timer does not)."""
    d = VirtualDrive(0x20)
    d.nmt = NmtState.OPERATIONAL
    d.od[(TIMER1_CYCLE, 0)].value = period_ms
    d.od[(TIMER1_MASK, 0)].value = TIMER1_POSITION_CURRENT
    d.od[(0x1802, 1)].value = 0x2A0  # the position TPDO enabled
    t, steps = 0.0, []
    for k in range(1, 20_001):
        t += 1e-3
        d.tick(t)
        steps += [k for f in d.due(t) if f.can_id == 0x2A0]
    assert len(steps) > 20_000 // period_ms - 2
    assert set(np.diff(steps)) == {period_ms}
