"""The gate in front of the torque path for commands that arrive over zenoh: bytes in, a
``TorqueRequest`` or a ``Rejection`` (with its reason) out. Pure; the daemon passes accepted
requests to the driver's torque path, which applies the limits and the watchdog.

Payload (JSON object): ``{"seq": int, "tau_l": N·m, "tau_r": N·m}``, optionally ``"t"``: the
sender's wall clock (s since the epoch) when it computed the command.

Rejected, each with its own counter: not JSON / not an object; missing keys; wrong types
(bool is not a number); non-finite torques; |τ| above ``reject_above_nm`` (a controller that
asks for that is broken; between the torque limit and it the torque path clamps); ``seq`` not
above the last accepted one (out of order or repeated); ``t`` older than ``max_age_s`` or
more than ``max_age_s`` in the future (stale, or a clock that is off). A new controller may
restart its ``seq`` after ``restart_gap_s`` without commands.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field

import orjson

__all__ = ["CommandGate", "Rejection", "TorqueRequest"]

REASONS = ("malformed", "wrong_type", "non_finite", "implausible", "out_of_order", "stale")


@dataclass(frozen=True, slots=True)
class TorqueRequest:
    seq: int
    tau_l: float  # N·m at the left wheel, robot signs
    tau_r: float
    t: float | None  # sender's wall clock, s


@dataclass(frozen=True, slots=True)
class Rejection:
    kind: str  # one of REASONS
    reason: str  # one line for the user
    seq: int | None = None
    tau: tuple[float | None, float | None] = (None, None)


def _number(v: object) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


@dataclass
class CommandGate:
    reject_above_nm: float = 120.0
    max_age_s: float = 0.05
    restart_gap_s: float = 1.0
    last_seq: int | None = None
    last_accepted_at: float = -math.inf
    counts: dict[str, int] = field(default_factory=lambda: {"accepted": 0,
                                                            **dict.fromkeys(REASONS, 0)})

    def check(self, payload: bytes, now: float) -> TorqueRequest | Rejection:
        """``now``: the host's wall clock, s since the epoch."""
        r = self._check(payload, now)
        if isinstance(r, Rejection):
            self.counts[r.kind] += 1
        else:
            self.counts["accepted"] += 1
            self.last_seq = r.seq
            self.last_accepted_at = now
        return r

    def _check(self, payload: bytes, now: float) -> TorqueRequest | Rejection:
        try:
            msg = orjson.loads(payload)  # 0.5 µs, json's 3 µs
        except orjson.JSONDecodeError:
            try:  # what orjson refuses and json reads: NaN and Infinity (non_finite below)
                msg = json.loads(payload)
            except (ValueError, UnicodeDecodeError) as exc:
                return Rejection("malformed", f"not JSON: {exc}")
        if not isinstance(msg, dict):
            return Rejection("malformed", f"not a JSON object: {type(msg).__name__}")
        missing = [k for k in ("seq", "tau_l", "tau_r") if k not in msg]
        if missing:
            return Rejection("malformed", f"missing {', '.join(missing)}")
        seq, tau_l, tau_r, t = msg["seq"], msg["tau_l"], msg["tau_r"], msg.get("t")
        if not isinstance(seq, int) or isinstance(seq, bool):
            return Rejection("wrong_type", f"seq must be an integer, got {seq!r}")
        for name, v in (("tau_l", tau_l), ("tau_r", tau_r)):
            if not _number(v):
                return Rejection("wrong_type", f"{name} must be a number (N·m), got {v!r}",
                                 seq)
        if t is not None and not _number(t):
            return Rejection("wrong_type", f"t must be a number (s), got {t!r}", seq)
        tau = (float(tau_l), float(tau_r))
        if not (math.isfinite(tau[0]) and math.isfinite(tau[1])):
            return Rejection("non_finite", f"non-finite torque {tau}", seq, tau)
        if max(abs(tau[0]), abs(tau[1])) > self.reject_above_nm:
            return Rejection("implausible", f"|tau| {max(map(abs, tau)):.4g} N·m above "
                             f"{self.reject_above_nm:g}", seq, tau)
        if (self.last_seq is not None and seq <= self.last_seq
                and now - self.last_accepted_at < self.restart_gap_s):
            return Rejection("out_of_order", f"seq {seq} not after {self.last_seq}", seq, tau)
        if t is not None:
            age = now - float(t)
            if not math.isfinite(age) or abs(age) > self.max_age_s:
                what = "old" if age > 0 else "in the future"
                return Rejection("stale", f"t is {abs(age):.3f} s {what} (max "
                                 f"{self.max_age_s:g} s)", seq, tau)
        return TorqueRequest(seq, tau[0], tau[1], None if t is None else float(t))
