"""Every payload the daemon publishes (zenoh) and logs (MCAP), defined once: its builder, its
JSON schema (Foxglove shows the MCAP channels with it, unchanged), and the one encoder.

Topics: zenoh key ``<prefix>/<name>``, MCAP channel ``/<name>``:

=================  =====================================================================
state              every estimator step at the IMU rate (``state``)
sensors/wheels     each decoded drive feedback (``wheel``)
sensors/imu        each DMU sample (``imu``)
health             10 Hz counters, rates, load, latency (``health``: a free-form object)
cmd/torque         MCAP only: every torque command received, accepted or rejected
cmd/start          MCAP only: when the EKF left the stand (replay applies it there too)
cmd/reset          MCAP only: fault resets requested
can/rx, can/tx     MCAP only: every raw frame with its timestamp and a sequence number
=================  =====================================================================

Units: SI, angles in rad; ``t`` is the frame clock (s since the epoch, the kernel's
receive stamp), ``stamp_ns`` the host's wall clock when the message was made.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import orjson

__all__ = ["SCHEMAS", "STATE_FIELDS", "can_frame", "encode", "imu", "state", "wheel"]

STATE_FIELDS = ("x", "psi", "phi", "xdot", "psidot", "phidot")
SIGMA_FIELDS = tuple(f"sigma_{n}" for n in STATE_FIELDS)
UNITS = {"x": "m", "psi": "rad", "phi": "rad", "xdot": "m/s", "psidot": "rad/s",
         "phidot": "rad/s"}

_NUM = {"type": "number"}
_INT = {"type": "integer"}
_STR = {"type": "string"}
_BOOL = {"type": "boolean"}
_VEC3 = {"type": "array", "items": _NUM, "minItems": 3, "maxItems": 3}


def _obj(title: str, description: str, props: dict[str, Any]) -> dict[str, Any]:
    return {"title": title, "description": description, "type": "object",
            "properties": props}


SCHEMAS: dict[str, dict[str, Any]] = {
    "state": _obj("krang.State", "EKF estimate: " + ", ".join(
        f"{n} {u}" for n, u in UNITS.items()) + "; sigma_* their standard deviations; t s "
        "(frame clock), stamp_ns host wall clock", {
        "t": _NUM, "stamp_ns": _INT, **{n: _NUM for n in STATE_FIELDS},
        **{n: _NUM for n in SIGMA_FIELDS}, "torque_source": _STR, "ok": _BOOL}),
    "sensors/wheels": _obj("krang.Wheel", "one drive feedback TPDO in robot signs: "
                           "quantity position rad (wheel relative to the body), velocity "
                           "rad/s, current A, or statusword (value null)", {
        "t": _NUM, "side": _STR, "quantity": _STR, "value": {"type": ["number", "null"]},
        "statusword": _INT}),
    "sensors/imu": _obj("krang.Imu", "one DMU sample in sensor axes: gyro rad/s, accel "
                        "m/s² (specific force)", {
        "t": _NUM, "seq": _INT, "gyro": _VEC3, "accel": _VEC3}),
    "health": _obj("krang.Health", "daemon health: frame rates per COB-ID, bus load %, "
                   "counters of protocol, torque path, commands, EKF and log, drive "
                   "states, latency percentiles (s)", {"t": _NUM, "ok": _BOOL}),
    "cmd/torque": _obj("krang.TorqueCommand", "a torque command received on zenoh: "
                       "tau_l, tau_r N·m as requested, accepted or rejected with reason", {
        "stamp_ns": _INT, "seq": {"type": ["integer", "null"]},
        "tau_l": {"type": ["number", "null"]}, "tau_r": {"type": ["number", "null"]},
        "accepted": _BOOL, "reason": _STR, "age_s": {"type": ["number", "null"]}}),
    "cmd/start": _obj("krang.Start", "the EKF left the stand: after frame after_seq, at "
                      "t s (frame clock)", {
        "stamp_ns": _INT, "t": _NUM, "after_seq": _INT, "kind": _STR}),
    "sim/truth": _obj("krang.Truth", "--sim only: the simulated plant's true state when "
                      "an estimate was published: t s host wall clock, t_sim s plant time", {
        "t": _NUM, "t_sim": _NUM, **{n: _NUM for n in STATE_FIELDS}}),
    "cmd/reset": _obj("krang.Reset", "a fault reset was requested", {"stamp_ns": _INT}),
    "estimator/clock": _obj("krang.ClockStep", "the host's wall clock stepped forward by "
                            "step_s s before frame seq: the estimator dates that frame and "
                            "the later ones step_s earlier (replay does the same)", {
        "stamp_ns": _INT, "seq": _INT, "step_s": _NUM}),
    "can/rx": _obj("krang.CanFrame", "a received CAN frame: t s (kernel stamp), id "
                   "(11-bit), data hex, seq: its place in the daemon's one frame order", {
        "t": _NUM, "id": _INT, "data": _STR, "seq": _INT}),
    "can/tx": _obj("krang.CanFrame", "a sent CAN frame: t s (host clock at send), id, data "
                   "hex, seq", {"t": _NUM, "id": _INT, "data": _STR, "seq": _INT}),
}


def state(t: float, x: np.ndarray | list[float], sigma: np.ndarray | list[float],
          torque_source: str, ok: bool, stamp_ns: int) -> dict[str, Any]:
    """``x`` and ``sigma``: (x, ψ, φ, ẋ, ψ̇, φ̇) in m, rad, rad, m/s, rad/s, rad/s (arrays
    or lists of floats)."""
    msg: dict[str, Any] = {"t": t, "stamp_ns": stamp_ns}
    xs = x.tolist() if isinstance(x, np.ndarray) else x
    ss = sigma.tolist() if isinstance(sigma, np.ndarray) else sigma
    for i, n in enumerate(STATE_FIELDS):
        msg[n] = xs[i]
    for i, n in enumerate(SIGMA_FIELDS):
        msg[n] = ss[i]
    msg["torque_source"] = torque_source
    msg["ok"] = ok
    return msg


def wheel(t: float, side: str, quantity: str, value: float | None,
          statusword: int) -> dict[str, Any]:
    return {"t": t, "side": side, "quantity": quantity, "value": value,
            "statusword": statusword}


def imu(t: float, seq: int, gyro: tuple[float, float, float],
        accel: tuple[float, float, float]) -> dict[str, Any]:
    return {"t": t, "seq": seq, "gyro": list(gyro), "accel": list(accel)}


def can_frame(t: float, can_id: int, data: bytes, seq: int) -> dict[str, Any]:
    return {"t": t, "id": can_id, "data": data.hex(), "seq": seq}


# --- encoding: orjson (bench/bench_messages.py: 0.38 µs a CAN frame, 0.50 µs an IMU sample,
# 1.8 µs a state, dict included, against 0.64 / 1.65 / 5.6 µs for hand-written JSON text,
# 0.32 / 0.73 / 1.9 µs for msgspec and 3.0 / 4.2 / 6.9 µs for json.dumps). Floats are
# written in their shortest round-trip form, so they read back to the same double (a
# replay compares them bit for bit); NaN and inf become null.
_OPTS = orjson.OPT_NON_STR_KEYS | orjson.OPT_SERIALIZE_NUMPY


def encode_can_frame(t: float, can_id: int, data: bytes, seq: int) -> bytes:
    """``encode(can_frame(...))``."""
    return orjson.dumps({"t": t, "id": can_id, "data": data.hex(), "seq": seq}, option=_OPTS)


def encode_wheel(t: float, side: str, quantity: str, value: float | None,
                 statusword: int) -> bytes:
    """``encode(wheel(...))``."""
    return orjson.dumps({"t": t, "side": side, "quantity": quantity, "value": value,
                         "statusword": statusword}, option=_OPTS)


def encode_imu(t: float, seq: int, gyro: tuple[float, float, float],
               accel: tuple[float, float, float]) -> bytes:
    """``encode(imu(...))``."""
    return orjson.dumps({"t": t, "seq": seq, "gyro": gyro, "accel": accel}, option=_OPTS)


def encode_state(msg: dict[str, Any]) -> bytes:
    """``encode(msg)`` for a ``state`` message."""
    return orjson.dumps(msg, option=_OPTS)


def _finite(v: Any) -> Any:
    """NaN and inf as null (JSON has neither); numpy values as plain ones."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {str(k): _finite(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_finite(x) for x in v]
    if isinstance(v, np.generic):
        return _finite(v.item())
    if isinstance(v, np.ndarray):
        return _finite(v.tolist())
    return v


def encode(msg: dict[str, Any]) -> bytes:
    """Compact JSON (orjson, above): floats that read back to the same double, non-finite
    numbers as null, numpy values as plain ones; anything else JSON has no type for as its
    ``str``."""
    try:
        return orjson.dumps(msg, option=_OPTS)
    except TypeError:
        return orjson.dumps(_finite(msg), option=_OPTS, default=str)
