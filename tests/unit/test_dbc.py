"""krang_hw/krang.dbc, loaded by cantools, decodes every frame kind to the same values as the
project's codecs (SI, robot signs), and is what the generator writes today."""

from __future__ import annotations

import math
from pathlib import Path

import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from krang_hw.amc_codec import Pdo, build_current_command, build_feedback, pdo_id
from krang_hw.dbc import krang_dbc
from krang_hw.dmu_codec import ACCEL_ID, RATE_ID, build_half
from krang_hw.imu_stream import ImuStream
from krang_hw.protocol import KrangProtocol, Side, WheelFeedback
from krang_hw.startup import DriveConstants

DBC = Path(__file__).resolve().parents[2] / "krang_hw" / "krang.dbc"
DB = cantools.database.load_file(str(DBC))
SIDES = {Side.LEFT: (0x20, "L"), Side.RIGHT: (0x21, "R")}


def test_the_shipped_dbc_is_the_generated_one() -> None:
    assert DBC.read_text() == krang_dbc(), "regenerate: python -m krang_hw.dbc > krang_hw/krang.dbc"


def _proto() -> KrangProtocol:
    p = KrangProtocol()
    p.assume_constants(DriveConstants(600, 20000.0, 1))
    return p


@settings(deadline=None, max_examples=60)
@given(st.sampled_from(list(SIDES)), st.sampled_from([Pdo.POSITION, Pdo.VELOCITY, Pdo.CURRENT]),
       st.integers(-(2**15), 2**15 - 1), st.integers(0, 0xFFFF))
def test_feedback_decodes_as_the_codecs(side: Side, pdo: Pdo, raw: int, sw: int) -> None:
    node, s = SIDES[side]
    frame = build_feedback(node, pdo, sw, raw)
    (ev,) = [e for e in _proto().receive(frame, 0.0)[0] if isinstance(e, WheelFeedback)]
    got = DB.decode_message(frame.can_id, frame.data)
    name = {Pdo.POSITION: "Position", Pdo.VELOCITY: "Velocity", Pdo.CURRENT: "Current"}[pdo]
    assert got[f"{name}_{s}"] == pytest.approx(ev.value, rel=1e-12, abs=1e-12)
    assert got[f"Statusword_{name[0]}_{s}"] == ev.statusword == sw


@settings(deadline=None, max_examples=40)
@given(st.sampled_from(list(SIDES)), st.integers(-(2**15), 2**15 - 1))
def test_current_commands_decode_as_the_codecs(side: Side, counts: int) -> None:
    node, s = SIDES[side]
    frame = build_current_command(node, counts)
    p = _proto()
    (seen,) = p.receive(frame, 0.0)[0]
    got = DB.decode_message(frame.can_id, frame.data)
    assert got[f"CurrentCmd_{s}"] == pytest.approx(seen.current, rel=1e-12, abs=1e-12)
    assert got[f"Controlword_{s}"] == 0x8F


@settings(deadline=None, max_examples=40)
@given(st.tuples(*[st.integers(-(2**15), 2**15 - 1)] * 6), st.integers(0, 255))
def test_dmu_frames_decode_as_the_codecs(raw: tuple[int, ...], seq: int) -> None:
    stream = ImuStream()
    stream.state = stream.state.STREAMING
    rate, accel = build_half(RATE_ID, *raw[:3], 0, seq), build_half(ACCEL_ID, *raw[3:], 0, seq)
    stream.handle(rate, 0.0)
    sample = stream.handle(accel, 0.0)
    assert sample is not None
    r, a = DB.decode_message(RATE_ID, rate.data), DB.decode_message(ACCEL_ID, accel.data)
    for i, ax in enumerate("XYZ"):
        assert r[f"Rate_{ax}"] == pytest.approx(sample.gyro[i], rel=1e-12, abs=1e-15)
        assert a[f"Accel_{ax}"] == pytest.approx(sample.accel[i], rel=1e-12, abs=1e-15)
    assert r["Rate_Seq"] == a["Accel_Seq"] == seq


def test_every_frame_kind_is_described() -> None:
    ids = {m.frame_id for m in DB.messages}
    for node, _ in SIDES.values():
        assert {pdo_id(node, p) for p in (Pdo.CURRENT_COMMAND, Pdo.POSITION, Pdo.VELOCITY,
                                          Pdo.CURRENT, Pdo.STATUSWORD)} <= ids
    assert {RATE_ID, ACCEL_ID, 0x90} <= ids
    assert math.isclose(DB.get_message_by_name("Position_R").get_signal_by_name(
        "Position_R").scale, -2 * math.pi / 60000)
