"""Cost of encoding the daemon's messages as JSON, natively, in one run: the standard
library's ``json.dumps`` (the baseline), hand-written JSON text (what the daemon used
before), msgspec, and the project's encoder (``krang_hw.app.messages``: orjson). Each
from the message's fields, the dict built included; every output is checked to read back
to the same values.

    python bench/bench_messages.py

The daemon encodes every CAN frame (7,000/s), every sensor sample (about 4,000/s) and every
state (1,000/s) for the log and zenoh: at those rates 1 µs a message is 1.2% of a core.
"""

from __future__ import annotations

import json
import math
import sys
import timeit
from pathlib import Path

import msgspec
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from krang_hw.app import messages as M

T, CID, DATA, SEQ = 1700000000.123456, 0x2E3, bytes.fromhex("27004a000000"), 123456
X, SIG = np.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.6]), np.full(6, 1e-3)
GYRO, ACC = (0.01, -0.002, 0.0003), (0.12, -9.79, 0.4)


def _num(v: float | None) -> str:
    return repr(v) if v is not None and math.isfinite(v) else "null"


def text_can_frame() -> bytes:
    return f'{{"t":{T!r},"id":{CID},"data":"{DATA.hex()}","seq":{SEQ}}}'.encode()


def text_state() -> bytes:
    msg = M.state(1.0, X, SIG, "commanded", True, 5)
    parts = [f'"t":{msg["t"]!r},"stamp_ns":{msg["stamp_ns"]}']
    parts += [f'"{n}":{_num(msg[n])}' for n in M.STATE_FIELDS + M.SIGMA_FIELDS]
    parts.append(f'"torque_source":"{msg["torque_source"]}","ok":'
                 f'{"true" if msg["ok"] else "false"}')
    return ("{" + ",".join(parts) + "}").encode()


def text_imu() -> bytes:
    g, a = GYRO, ACC
    return (f'{{"t":{T!r},"seq":{SEQ},"gyro":[{_num(g[0])},{_num(g[1])},{_num(g[2])}],'
            f'"accel":[{_num(a[0])},{_num(a[1])},{_num(a[2])}]}}').encode()


def main() -> None:
    enc = msgspec.json.Encoder()
    cases = {
        "CAN frame": (lambda: json.dumps(M.can_frame(T, CID, DATA, SEQ),
                                         separators=(",", ":")).encode(),
                      text_can_frame,
                      lambda: enc.encode(M.can_frame(T, CID, DATA, SEQ)),
                      lambda: M.encode_can_frame(T, CID, DATA, SEQ)),
        "IMU sample": (lambda: json.dumps(M.imu(T, SEQ, GYRO, ACC),
                                          separators=(",", ":")).encode(),
                       text_imu,
                       lambda: enc.encode(M.imu(T, SEQ, GYRO, ACC)),
                       lambda: M.encode_imu(T, SEQ, GYRO, ACC)),
        "state": (lambda: json.dumps(M.state(1.0, X, SIG, "commanded", True, 5),
                                     separators=(",", ":")).encode(),
                  text_state,
                  lambda: enc.encode(M.state(1.0, X, SIG, "commanded", True, 5)),
                  lambda: M.encode_state(M.state(1.0, X, SIG, "commanded", True, 5))),
    }
    print("JSON encoding per message, µs (best of 5 × 20,000), dict built included")
    print(f"  {'message':11s} {'json.dumps':>11s} {'hand-written':>13s} {'msgspec':>8s} "
          f"{'project (orjson)':>17s}")
    for name, fns in cases.items():
        outs = [json.loads(f()) for f in fns]
        if any(o != outs[0] for o in outs):
            raise SystemExit(f"{name}: the encoders disagree: {outs}")
        us = [min(timeit.repeat(f, number=20_000, repeat=5)) / 20_000 * 1e6 for f in fns]
        print(f"  {name:11s} {us[0]:11.2f} {us[1]:13.2f} {us[2]:8.2f} {us[3]:17.2f}")


if __name__ == "__main__":
    main()
