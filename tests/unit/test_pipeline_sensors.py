"""The daemon's pipeline encodes ``/sensors/*`` from the compiled decoder's values
(``FrameEstimator.frame_code``, no event objects): the messages must be those the
protocol's own events give, byte for byte, and the states those of ``FrameEstimator.frame``."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from krang_hw.amc_codec import Pdo
from krang_hw.app import messages
from krang_hw.app.config import KrangConfig
from krang_hw.app.daemon import Pipeline
from krang_hw.app.estimation import FrameEstimator
from krang_hw.frames import Frame
from krang_hw.imu_stream import ImuSample
from krang_hw.protocol import WheelFeedback
from replay.logs import read_log
from tests.unit.drive_log import DRIVE_AND_TURN, record, write_log

_QUANTITY = {Pdo.POSITION: "position", Pdo.VELOCITY: "velocity", Pdo.CURRENT: "current",
             Pdo.STATUSWORD: "statusword"}


class _Log:
    """What McapLog.write gets, kept in order."""

    def __init__(self) -> None:
        self.records: list[tuple[str, bytes]] = []

    def write(self, topic: str, t_ns: int, msg: Any) -> bool:
        if topic.startswith("sensors/"):
            self.records.append((topic, msg))
        return True

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        pass


@pytest.mark.parametrize("clock_back", [False, True])
def test_sensor_messages_and_states_match_the_event_path(clock_back: bool,
                                                        tmp_path: Path) -> None:
    """Also with the host's clock stepped back 0.3 s at 1 s: the sensors and the states
    go on on the estimator's clock (frame_clock), none lost."""
    rec = record(2.0, DRIVE_AND_TURN, seed=2)
    log = write_log(tmp_path / "drive.log", rec.lines)
    frames = [lf.frame for lf in read_log(log)]
    if clock_back:
        t0 = frames[0].timestamp
        frames = [Frame(f.can_id, f.data, f.timestamp - 0.3) if f.timestamp - t0 >= 1.0
                  else f for f in frames]
    cfg = KrangConfig.default()

    sink = _Log()
    states: list[bytes] = []
    pipe = Pipeline(cfg, sink, lambda name, data, t=None: states.append(data)
                    if name == "state" else None)  # type: ignore[arg-type]
    pipe.est = FrameEstimator(cfg, start="flying")
    for f in frames:
        pipe.frame(f, "rx")

    ref = FrameEstimator(cfg, start="flying")
    expected: list[tuple[str, bytes]] = []
    ref_states: list[tuple[float, ...]] = []
    for f in frames:
        step = ref.frame(f)
        for ev in step.events:
            if isinstance(ev, WheelFeedback):
                expected.append(("sensors/wheels", messages.encode_wheel(
                    ev.t, ev.side.value, _QUANTITY[ev.pdo], ev.value, ev.statusword)))
            elif isinstance(ev, ImuSample):
                expected.append(("sensors/imu", messages.encode_imu(ev.t, ev.seq, ev.gyro,
                                                                    ev.accel)))
        if step.imu_update:
            e = ref.estimate()
            assert e is not None
            ref_states.append((e.t, *e.state.tolist(), *e.sigma.tolist(), e.torque_source,
                               ref.ok()))

    assert len(expected) > 5_000
    assert {t for t, _ in expected} == {"sensors/wheels", "sensors/imu"}
    assert sink.records == expected
    got = [json.loads(s) for s in states]
    # the states' numbers of one compiled call (FrameEstimator.state_message): the same
    assert [(g["t"], *(g[k] for k in (*messages.STATE_FIELDS, *messages.SIGMA_FIELDS)),
             g["torque_source"], g["ok"]) for g in got] == ref_states
    assert {g["torque_source"] for g in got} == {"commanded"} and any(g["ok"] for g in got)
    t = [g["t"] for g in got]
    assert bool(np.all(np.diff(t) > 0)) and len(got) > 1_800  # 1.8 s at 1 kHz
    assert len(pipe.est.clock.steps) == (1 if clock_back else 0)
