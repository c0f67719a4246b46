"""The command gate (bytes in, request or rejection out) and the message encoders."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from krang_hw.app import messages
from krang_hw.app.commands import CommandGate, Rejection, TorqueRequest

NOW = 1_800_000_000.0


def _cmd(**kw: object) -> bytes:
    msg = {"seq": 1, "tau_l": 1.0, "tau_r": -1.0, **kw}
    return json.dumps(msg).encode()


def test_a_good_command_passes_with_its_values() -> None:
    g = CommandGate()
    r = g.check(_cmd(seq=3, tau_l=2.5, tau_r=-0.5, t=NOW - 0.01), NOW)
    assert r == TorqueRequest(3, 2.5, -0.5, NOW - 0.01)
    assert g.counts["accepted"] == 1


@pytest.mark.parametrize(("payload", "kind"), [
    (b"\xff\xfe garbage", "malformed"),
    (b"[1, 2, 3]", "malformed"),
    (b'{"seq": 1, "tau_l": 1.0}', "malformed"),
    (_cmd(tau_l="1.0"), "wrong_type"),
    (_cmd(tau_l=True), "wrong_type"),
    (_cmd(seq=1.5), "wrong_type"),
    (_cmd(t="now"), "wrong_type"),
    (b'{"seq": 1, "tau_l": NaN, "tau_r": 0}', "non_finite"),
    (b'{"seq": 1, "tau_l": 0, "tau_r": Infinity}', "non_finite"),
    (_cmd(tau_r=1e30), "implausible"),
    (_cmd(t=NOW - 0.2), "stale"),
    (_cmd(t=NOW + 0.2), "stale"),
])
def test_bad_commands_are_rejected_with_their_reason(payload: bytes, kind: str) -> None:
    g = CommandGate()
    r = g.check(payload, NOW)
    assert isinstance(r, Rejection) and r.kind == kind and r.reason
    assert g.counts[kind] == 1 and g.counts["accepted"] == 0


def test_out_of_order_and_repeated_seq_are_rejected_a_new_controller_may_restart() -> None:
    g = CommandGate(restart_gap_s=1.0)
    assert isinstance(g.check(_cmd(seq=5), NOW), TorqueRequest)
    for seq in (5, 4):
        r = g.check(_cmd(seq=seq), NOW + 0.01)
        assert isinstance(r, Rejection) and r.kind == "out_of_order"
    assert isinstance(g.check(_cmd(seq=6), NOW + 0.02), TorqueRequest)
    # 1 s without commands: a restarted controller counting from 0 is accepted
    assert isinstance(g.check(_cmd(seq=0), NOW + 1.5), TorqueRequest)


@settings(deadline=None)
@given(st.binary(max_size=200))
def test_any_bytes_give_a_request_within_bounds_or_a_rejection(payload: bytes) -> None:
    r = CommandGate().check(payload, NOW)
    if isinstance(r, TorqueRequest):
        assert math.isfinite(r.tau_l) and math.isfinite(r.tau_r)
        assert max(abs(r.tau_l), abs(r.tau_r)) <= 120.0


@settings(deadline=None)
@given(st.dictionaries(st.sampled_from(["seq", "tau_l", "tau_r", "t"]),
                       st.one_of(st.none(), st.booleans(), st.integers(), st.text(max_size=5),
                                 st.floats(allow_nan=True, allow_infinity=True),
                                 st.lists(st.integers(), max_size=2))))
def test_any_json_object_never_raises(msg: dict[str, object]) -> None:
    payload = json.dumps(msg).encode()
    r = CommandGate().check(payload, NOW)
    assert isinstance(r, (TorqueRequest, Rejection))


finite = st.floats(allow_nan=False, allow_infinity=False)
maybe = st.one_of(finite, st.just(math.nan), st.just(math.inf))


def _reference(msg: dict) -> object:
    """What the message must read back as: the standard library's JSON of it, non-finite
    numbers as null, every float the same double."""
    return json.loads(json.dumps(messages._finite(msg), allow_nan=False))


@settings(deadline=None)
@given(finite, st.integers(0, 0x7FF), st.binary(max_size=8), st.integers(0, 2**40))
def test_fast_can_frame_encoding_is_the_schema_encoding(t: float, cid: int, data: bytes,
                                                        seq: int) -> None:
    fast = messages.encode_can_frame(t, cid, data, seq)
    assert fast == messages.encode(messages.can_frame(t, cid, data, seq))
    assert json.loads(fast) == _reference(messages.can_frame(t, cid, data, seq))
    assert json.loads(fast)["t"] == t  # the same double back


@settings(deadline=None)
@given(finite, st.sampled_from(["left", "right"]), st.one_of(st.none(), maybe),
       st.integers(0, 0xFFFF))
def test_fast_wheel_encoding_is_the_schema_encoding(t: float, side: str, v: float | None,
                                                    sw: int) -> None:
    fast = messages.encode_wheel(t, side, "position", v, sw)
    assert fast == messages.encode(messages.wheel(t, side, "position", v, sw))
    assert json.loads(fast) == _reference(messages.wheel(t, side, "position", v, sw))


@settings(deadline=None)
@given(finite, st.integers(0, 255), st.tuples(maybe, maybe, maybe),
       st.tuples(maybe, maybe, maybe))
def test_fast_imu_encoding_is_the_schema_encoding(t: float, seq: int, g: tuple, a: tuple) -> None:
    fast = messages.encode_imu(t, seq, g, a)
    assert fast == messages.encode(messages.imu(t, seq, g, a))
    assert json.loads(fast) == _reference(messages.imu(t, seq, g, a))


@settings(deadline=None)
@given(finite, st.lists(maybe, min_size=6, max_size=6), st.lists(finite, min_size=6,
                                                                   max_size=6), st.booleans())
def test_fast_state_encoding_is_the_schema_encoding(t: float, x: list, s: list, ok: bool) -> None:
    msg = messages.state(t, np.array(x), np.array(s), "commanded", ok, 123)
    fast = messages.encode_state(msg)
    assert fast == messages.encode(msg)
    assert json.loads(fast) == _reference(msg)
    back = json.loads(fast)
    assert all(back[k] == v or (v != v and back[k] is None) or (math.isinf(v) and back[k]
               is None) for k, v in msg.items())


def test_state_fields_are_the_replay_csv_columns_and_schemas_are_json() -> None:
    from replay.engine import STATE_COLUMNS

    props = messages.SCHEMAS["state"]["properties"]
    assert set(STATE_COLUMNS) <= set(props)
    for topic, schema in messages.SCHEMAS.items():
        assert schema["type"] == "object" and schema["title"].startswith("krang."), topic
        json.dumps(schema)
