"""What dating the sensors' frames on their devices' schedules costs, per frame, in one run.

The daemon puts every frame through ``FrameClock.time`` (the host clock's steps undone);
with the schedules (``[estimator] frame_schedule``, the default) the drives' position
TPDOs and the DMU's pair also go through ``FrameSchedule``. Here both, on the same
10 IDs at 1 kHz each with 20 µs of stamp jitter (the reference bus: 10,000 frames/s at
most, 7,000 with the default Timer-1 mask), and how far each dates the tracked frames from
their sampling instants.

    python bench/bench_frame_schedule.py [--seconds 20]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from krang_hw.app.frame_clock import FrameClock
from krang_hw.app.frame_schedule import FrameSchedule

IDS = (0x40, 0x50, 0x2E3, 0x2E4, 0x2E5, 0x2EA, 0x2EB, 0x2EC, 0x2E2, 0x2E9)
TRACKED = (0x40, 0x50, 0x2E3, 0x2EA)
OWN = (0x2E2, 0x2E9)  # the host's commands


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="s of bus traffic")
    args = ap.parse_args()
    n = int(args.seconds * 1000)
    rng = np.random.default_rng(0)
    sample = 1.765e9 + 1e-3 * np.repeat(np.arange(n), len(IDS))
    cid = np.tile(np.array(IDS), n)
    stamp = sample + 4e-4 + rng.normal(0.0, 20e-6, sample.size)
    stamps, ids = stamp.tolist(), cid.tolist()
    tracked = np.isin(cid, TRACKED)
    print(f"{len(stamps)} frames, {len(IDS)} IDs at 1 kHz, 20 µs of stamp jitter")
    for name, sched in (("stamps (baseline)", FrameSchedule()),
                        ("on the schedules", FrameSchedule(TRACKED))):
        clock = FrameClock(OWN, sched)
        t0 = time.perf_counter()
        out = [clock.time(a, b) for a, b in zip(stamps, ids, strict=True)]
        per = (time.perf_counter() - t0) / len(stamps)
        late = (np.array(out) - sample)[tracked][4000:] - 4e-4
        print(f"  {name:18s} {per * 1e6:5.2f} µs per frame ({per * 7000 * 100:.2f} % of a core "
              f"at 7,000 frames/s); tracked frames off their sampling instant by σ "
              f"{np.std(late) * 1e6:5.2f} µs")


if __name__ == "__main__":
    main()
