"""numba's per-call dispatch against its entry point (``estimator.direct``), in one run.

A numba dispatcher finds the machine code for the types of every argument on every call;
``direct`` finds it once. Both run the same machine code; this measures what the lookup
costs on the daemon's own kernels, over krang-drive-1's frames:

1. ``frame_kernel.decode`` alone (11 arguments; decoding only, on a protocol state of its
   own): µs per call, dispatcher vs entry point;
2. ``FrameEstimator.frame_code``, the daemon's per-frame estimator call, as built (the
   entry point of ``estimate_frame_held``: the frame's bytes and one object holding the
   other 12 arrays and the EKF's tuple of 17, ``frame_kernel.frame_args``), with the
   dispatcher put back, and as it was before the arrays were held (``estimate_frame``'s
   entry point with all 17 arguments unboxed per call, the bytes through
   ``np.frombuffer``): µs per frame, and a hash of every estimate, which must be the same.

    python bench/bench_dispatch.py [--frames 120000] [--log LOG]

Without ``../shared/data/krang-drive-1.log.gz`` (a checkout on its own) it records 15 s of
the virtual Krang driving and turning (``krang_hw.app.bus_recorder``) and uses that.
"""

from __future__ import annotations

import argparse
import hashlib
import itertools
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from estimator.direct import direct  # noqa: E402
from krang_hw.app import estimation  # noqa: E402
from krang_hw.app import feed_kernel as fk  # noqa: E402
from krang_hw.app import frame_kernel as frk  # noqa: E402
from krang_hw.app.config import KrangConfig  # noqa: E402
from krang_hw.frames import Frame  # noqa: E402
from krang_hw.protocol import KrangProtocol, Side  # noqa: E402
from krang_hw.startup import DriveConstants  # noqa: E402
from replay.logs import read_log  # noqa: E402

LOG = ROOT.parent / "shared" / "data" / "krang-drive-1.log.gz"


def _decode(frames: list[Frame], cfg: KrangConfig, use_direct: bool) -> float:
    proto = KrangProtocol(cfg.protocol_config())
    dt = cfg.drivetrain()
    for side in Side:
        proto.assume_constants_for(side, DriveConstants(dt.k_p, dt.switching_frequency_hz,
                                                        dt.k_i))
    ps, v = frk.ProtocolState(proto), np.zeros(9)
    routed = [(int(ps.routes[f.can_id]), f.timestamp, len(f.data),
               np.frombuffer(f.data, np.uint8)) for f in frames if ps.routes[f.can_id] >= 0]
    fn = frk.decode
    if use_direct:
        r, t, n, d = routed[0]
        fn = direct(frk.decode, r, t, n, d, ps.scales, ps.pi, ps.pf, frk.ST_MASK,
                    frk.ST_VALUE, frk.FAULT, v)
    t0 = time.perf_counter()
    for r, t, n, d in routed:
        fn(r, t, n, d, ps.scales, ps.pi, ps.pf, frk.ST_MASK, frk.ST_VALUE, frk.FAULT, v)
    return (time.perf_counter() - t0) / len(routed) * 1e6


class _Unpacked(estimation.FrameEstimator):
    """The per-frame call before ``frame_args``: every array an argument of its own."""

    def _estimate(self, route: int, t: float, data: bytes) -> int:
        ps, feed = self.ps, self.feed
        e = feed.ekf.kernel_arrays()
        args = (route, t, len(data), np.frombuffer(data, np.uint8), ps.scales, ps.pi, ps.pf,
                frk.ST_MASK, frk.ST_VALUE, frk.FAULT, e, feed.torque.ts, feed.torque.ti,
                feed.ff, feed.fc, self._v, self._out)
        if e is not self._e:
            self._fast = direct(frk.estimate_frame, *args)
            self._ok = direct(fk.ok_flag, e, feed.ff)
            self._e = e
        return int(self._fast(*args))


def _estimate(frames: list[Frame], cfg: KrangConfig, how: str) -> tuple[float, str]:
    saved = estimation.direct
    if how == "dispatcher":  # the dispatcher itself where FrameEstimator takes the entry
        estimation.direct = lambda dispatcher, *args: dispatcher  # type: ignore[assignment]
    try:
        cls = _Unpacked if how == "unpacked" else estimation.FrameEstimator
        est = cls(cfg, start="flying")
        h = hashlib.sha256()
        t0 = time.perf_counter()
        states = []
        for f in frames:
            r = est.frame_code(f)
            if r >= 0 and est.route >= frk.R_DMU and r % 4 == fk.UPDATED:
                states.append(est.feed.ekf.x[:6].tobytes())
        dt = time.perf_counter() - t0
        for s in states:
            h.update(s)
    finally:
        estimation.direct = saved
    return dt / len(frames) * 1e6, h.hexdigest()[:16]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=120_000)
    ap.add_argument("--log", default=str(LOG))
    args = ap.parse_args()
    if not Path(args.log).exists():
        import tempfile

        from krang_hw.app.bus_recorder import record, write_log
        from krang_hw.sim.scenarios import Profile

        rec = record(15.0, Profile(accel=((0.2, 1.5, 1.0),), yaw_rate=((1.0, 15.0, 0.8),)))
        args.log = str(write_log(Path(tempfile.mkdtemp()) / "drive.log", rec.lines))
    frames = [lf.frame for lf in itertools.islice(read_log(args.log), args.frames)]
    cfg = KrangConfig.default()
    for how in ("held", "unpacked"):  # kernels loaded before any timing
        _estimate(frames[:2000], cfg, how)
    print(f"{len(frames)} frames of {Path(args.log).name}:")
    d = [_decode(frames, cfg, u) for u in (False, True, False, True)]
    print(f"  frame_kernel.decode      dispatcher {min(d[0::2]):6.2f} µs per call   "
          f"entry point {min(d[1::2]):6.2f} µs")
    hows = ("dispatcher", "unpacked", "held")
    runs = {how: [_estimate(frames, cfg, how) for _ in range(2)] for how in hows}
    hashes = {h for rs in runs.values() for _, h in rs}
    best = {how: min(r[0] for r in rs) for how, rs in runs.items()}
    print(f"  FrameEstimator per frame dispatcher {best['dispatcher']:6.2f} µs   entry point, "
          f"arrays unpacked {best['unpacked']:6.2f} µs   entry point, arrays held (the "
          f"daemon's) {best['held']:6.2f} µs")
    print(f"  estimates {'identical' if len(hashes) == 1 else 'DIFFERENT'}: {sorted(hashes)}")


if __name__ == "__main__":
    main()
