"""Frame codecs: golden bytes from the hardware facts, round trips and saturation
(hypothesis), every DLC 0-8."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from krang_hw import amc_codec, canopen_codec, dmu_codec
from krang_hw.amc_codec import Pdo, pdo_id
from krang_hw.canopen_codec import NmtCommand
from krang_hw.frames import Frame, ProtocolError
from krang_hw.scaling import DriveScaling, ImuScaling

REF = DriveScaling(k_p=600, k_s=20000.0, k_i=1)
RIGHT = DriveScaling(k_p=600, k_s=20000.0, k_i=1, sign=-1)


def test_pdo_ids_from_the_facts() -> None:
    # "the left drive (0x20) uses 0x2E0-0x2E6 and the right drive (0x21) 0x2E7-0x2ED"
    assert [pdo_id(0x20, k) for k in Pdo] == list(range(0x2E0, 0x2E7))
    assert [pdo_id(0x21, k) for k in Pdo] == list(range(0x2E7, 0x2EE))


def test_golden_current_command() -> None:
    # 10 A with k_p = 600 (60 A peak): counts = 10 * 2^15 / 60 = 5461.33 -> 5461 = 0x1555
    counts, sat = REF.encode_current(10.0)
    assert (counts, sat) == (5461, False)
    f = amc_codec.build_current_command(0x20, counts)
    assert f.can_id == 0x2E2
    assert f.data == bytes([0x8F, 0x00, 0x55, 0x15])
    # the right drive is mirrored: +10 A in robot signs is -5461 on the bus
    assert RIGHT.encode_current(10.0) == (-5461, False)
    assert amc_codec.build_current_command(0x21, -5461).data == bytes([0x8F, 0, 0xAB, 0xEA])


def test_golden_feedback() -> None:
    # position TPDO: statusword 0x0027, then i32 counts 60000 (one wheel turn)
    data = bytes([0x27, 0x00]) + (60000).to_bytes(4, "little", signed=True)
    fb = amc_codec.parse_feedback(Pdo.POSITION, data)
    assert (fb.statusword, fb.raw) == (0x27, 60000)
    assert REF.decode_position(fb.raw) == pytest.approx(2 * math.pi)
    assert RIGHT.decode_position(fb.raw) == pytest.approx(-2 * math.pi)
    # velocity: counts/s = v * k_i * k_s / 2^17, 2^17 DS1 = 20000 counts/s
    assert REF.decode_velocity(2**17) == pytest.approx(20000 * 2 * math.pi / 60000)
    # current DC1: amps = c * k_p / 2^13 / 10 -> 8192 counts = 60 A
    assert REF.decode_current(8192) == pytest.approx(60.0)
    fb = amc_codec.parse_feedback(Pdo.CURRENT, bytes([0x27, 0, 0x00, 0x20]))
    assert fb.raw == 8192
    assert amc_codec.parse_feedback(Pdo.STATUSWORD, bytes([0x08, 0x00])).statusword == 0x08


def test_golden_sdo_and_nmt() -> None:
    assert canopen_codec.build_nmt(NmtCommand.ENTER_PRE_OPERATIONAL, 0x20) == \
        Frame(0x000, bytes([0x80, 0x20]))
    assert canopen_codec.build_nmt(NmtCommand.START_REMOTE_NODE, 0x21).data == bytes([1, 0x21])
    up = canopen_codec.build_sdo_upload(0x20, 0x20D8, 0x0C)
    assert (up.can_id, up.data) == (0x620, bytes([0x40, 0xD8, 0x20, 0x0C, 0, 0, 0, 0]))
    dn = canopen_codec.build_sdo_download(0x21, 0x6040, 0, 0x06, 2)
    assert (dn.can_id, dn.data) == (0x621, bytes([0x2B, 0x40, 0x60, 0, 0x06, 0, 0, 0]))
    dn4 = canopen_codec.build_sdo_download(0x20, 0x1404, 1, 0x2E2, 4)
    assert dn4.data == bytes([0x23, 0x04, 0x14, 0x01, 0xE2, 0x02, 0, 0])
    # the answer with k_p = 600 (0x0258), 2 bytes
    r = canopen_codec.parse_sdo_response(
        Frame(0x5A0, bytes([0x4B, 0xD8, 0x20, 0x0C, 0x58, 0x02, 0, 0])))
    assert isinstance(r, canopen_codec.SdoUploadData) and r.unsigned() == 600
    ab = canopen_codec.parse_sdo_response(canopen_codec.build_sdo_abort(0x20, 0x1234, 5,
                                                                        0x06020000))
    assert isinstance(ab, canopen_codec.SdoAbortFrame) and "does not exist" in ab.meaning
    assert canopen_codec.build_sdo_abort(0x20, 0x1234, 5, 0x06020000).data == \
        bytes([0x80, 0x34, 0x12, 5, 0, 0, 2, 6])


def test_golden_dmu() -> None:
    # 0x40: i16 x, y, z, u8 status, u8 seq
    f = Frame(0x40, bytes([0x7D, 0x00, 0x83, 0xFF, 0x00, 0x00, 0x00, 0x2A]), 1.5)
    h = dmu_codec.parse_half(f)
    assert (h.x, h.y, h.z, h.status, h.seq, h.timestamp) == (125, -125, 0, 0, 42, 1.5)
    sc = ImuScaling()
    assert sc.gyro.decode(125) == pytest.approx(math.radians(1.0))  # 125 * 0.008 = 1 °/s
    assert sc.accel.decode(3333) == pytest.approx(0.9999 * 9.80665)
    assert dmu_codec.build_toggle() == Frame(0x90, bytes([0x0F]))


@given(st.floats(-1e3, 1e3, allow_nan=False), st.sampled_from([REF, RIGHT]))
def test_current_round_trip_and_saturation(amps: float, sc: DriveScaling) -> None:
    counts, sat = sc.encode_current(amps)
    assert -(2**15) <= counts <= 2**15 - 1
    back = sc.sign * sc.current_command.decode(counts)
    if not sat:
        assert abs(back - amps) <= sc.current_command.factor / 2 + 1e-12
    else:
        assert abs(amps) >= sc.peak_current - sc.current_command.factor
        assert abs(back) <= sc.peak_current


@given(st.integers(-(2**31), 2**31 - 1), st.integers(0, 0xFFFF),
       st.sampled_from([Pdo.POSITION, Pdo.VELOCITY]))
def test_feedback_i32_round_trip(raw: int, sw: int, pdo: Pdo) -> None:
    f = amc_codec.build_feedback(0x20, pdo, sw, raw)
    fb = amc_codec.parse_feedback(pdo, f.data)
    assert (fb.statusword, fb.raw) == (sw, raw)


@given(st.integers(-(2**15), 2**15 - 1), st.integers(-(2**15), 2**15 - 1),
       st.integers(-(2**15), 2**15 - 1), st.integers(0, 255), st.integers(0, 255),
       st.sampled_from([0x40, 0x50]))
def test_dmu_round_trip(x: int, y: int, z: int, status: int, seq: int, kind: int) -> None:
    h = dmu_codec.parse_half(dmu_codec.build_half(kind, x, y, z, status, seq))
    assert (h.kind, h.x, h.y, h.z, h.status, h.seq) == (kind, x, y, z, status, seq)


@given(st.integers(0, 0xFFFF), st.integers(0, 0xFF), st.integers(0, 0xFFFFFFFF),
       st.sampled_from([1, 2, 4]))
def test_sdo_download_round_trip(index: int, sub: int, value: int, size: int) -> None:
    f = canopen_codec.build_sdo_download(0x20, index, sub, value, size)
    req = canopen_codec.parse_sdo_request(f)
    assert (req.index, req.subindex) == (index, sub)
    assert req.data is not None and len(req.data) == size
    assert int.from_bytes(req.data, "little") == value & ((1 << (8 * size)) - 1)
    r = canopen_codec.parse_sdo_response(
        canopen_codec.build_sdo_upload_reply(0x20, index, sub, value, size))
    assert isinstance(r, canopen_codec.SdoUploadData)
    assert r.unsigned() == value & ((1 << (8 * size)) - 1)


# parser, DLCs it accepts (shorter or other lengths must raise ProtocolError)
DLC_CASES = [
    ("position", lambda d: amc_codec.parse_feedback(Pdo.POSITION, d), range(6, 9)),
    ("velocity", lambda d: amc_codec.parse_feedback(Pdo.VELOCITY, d), range(6, 9)),
    ("current", lambda d: amc_codec.parse_feedback(Pdo.CURRENT, d), range(4, 9)),
    ("statusword", lambda d: amc_codec.parse_feedback(Pdo.STATUSWORD, d), range(2, 9)),
    ("current command", lambda d: amc_codec.parse_current_command(Frame(0x2E2, d)), [4]),
    ("dmu rate", lambda d: dmu_codec.parse_half(Frame(0x40, d)), [8]),
    ("dmu accel", lambda d: dmu_codec.parse_half(Frame(0x50, d)), [8]),
    ("sdo response", lambda d: canopen_codec.parse_sdo_response(Frame(0x5A0, d)), [8]),
    ("sdo request", lambda d: canopen_codec.parse_sdo_request(Frame(0x620, d)), [8]),
    ("nmt", lambda d: canopen_codec.parse_nmt(Frame(0x000, d)), [2]),
]


@pytest.mark.parametrize("dlc", range(9))
@pytest.mark.parametrize(("name", "parse", "accepted"), DLC_CASES, ids=[c[0] for c in DLC_CASES])
def test_every_dlc(name: str, parse, accepted, dlc: int) -> None:
    # a valid first byte for the command-specifier frames (SDO ack / upload, NMT start)
    first = {"sdo response": 0x60, "sdo request": 0x40, "nmt": 0x01}.get(name, 0x27)
    data = bytes([first, *range(1, dlc)])[:dlc]
    if dlc in accepted:
        parse(data)
    else:
        with pytest.raises(ProtocolError):
            parse(data)


def test_frame_validates() -> None:
    with pytest.raises(ValueError, match="11-bit"):
        Frame(0x800, b"")
    with pytest.raises(ValueError, match="at most 8"):
        Frame(0x1, bytes(9))
    assert str(Frame(0x2E2, b"\x8f\x00")) == "2E2#8F00"


def test_fast_init_keeps_the_dataclass_contract() -> None:
    """``frames.fast_init``'s ``__init__``: the same signature and defaults, the same
    validation (``__post_init__``), still frozen, equal and hashable as before."""
    import dataclasses
    import inspect

    from krang_hw.frames import fast_init
    from krang_hw.protocol import Side, WheelFeedback

    assert str(inspect.signature(Frame.__init__)) == "(self, can_id, data, timestamp=0.0)"
    f = Frame(can_id=0x181, data=b"\x01")
    assert (f.can_id, f.data, f.timestamp) == (0x181, b"\x01", 0.0)
    assert f == Frame(0x181, b"\x01", 0.0) and hash(f) == hash(Frame(0x181, b"\x01"))
    with pytest.raises(dataclasses.FrozenInstanceError):
        f.can_id = 1  # type: ignore[misc]
    w = WheelFeedback(Side.LEFT, Pdo.POSITION, 1.5, -2.0, 0x627)
    assert dataclasses.astuple(w) == (Side.LEFT, Pdo.POSITION, 1.5, -2.0, 0x627)
    assert dataclasses.replace(w, t=2.0).t == 2.0

    @dataclasses.dataclass(frozen=True, slots=True)
    class WithFactory:
        xs: list[int] = dataclasses.field(default_factory=list)

    with pytest.raises(TypeError, match="default factory"):
        fast_init(WithFactory)


def test_state_of_by_its_bits_is_the_table_walk() -> None:
    from krang_hw import ds402

    assert all(ds402.state_of(sw) == ds402._state_by_table(sw) for sw in range(1 << 16))


@given(st.integers(-(2**31), 2**31 - 1), st.integers(0, 0xFFFF),
       st.sampled_from([Pdo.POSITION, Pdo.VELOCITY, Pdo.CURRENT]))
def test_the_protocols_feedback_values_are_the_scalings_decode(raw: int, sw: int,
                                                             pdo: Pdo) -> None:
    """KrangProtocol decodes with a factor per TPDO (sign · signal factor): the same bits
    as DriveScaling.decode_*, both sides."""
    from krang_hw.protocol import KrangProtocol, Side, WheelFeedback
    from krang_hw.startup import DriveConstants

    if pdo == Pdo.CURRENT:
        raw = max(-(2**15), min(2**15 - 1, raw))
    p = KrangProtocol()
    p.assume_constants(DriveConstants(600, 20000.0, 1))
    for side in Side:
        d = p.drives[side]
        layout = amc_codec._LAYOUT[pdo]
        evs, _ = p.receive(Frame(pdo_id(d.node, pdo), layout.pack(sw, raw), 1.0), 1.0)
        ev = evs[0]  # (a fault statusword adds a DriveFault)
        assert isinstance(ev, WheelFeedback)
        sc = d.scaling
        assert sc is not None
        want = {Pdo.POSITION: sc.decode_position, Pdo.VELOCITY: sc.decode_velocity,
                Pdo.CURRENT: sc.decode_current}[pdo](raw)
        assert ev.value is not None and ev.value.hex() == want.hex()
        assert ev.statusword == sw
