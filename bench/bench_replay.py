"""Replay speed: a 10-minute 1 kHz candump log (decode + estimator + writing the CSV) as a
multiple of real time, beside the straightforward loop, in one run.

- project:  ``krang replay LOG --csv OUT -q`` as a user runs it, process start included;
- baseline: python-can's ``LogReader``, the protocol object per frame
  (``FrameEstimator.frame``: decode, feed, one EKF update per updating frame) and the
  ``csv`` module writing a row per IMU update, in this process.

The log is the virtual Krang driving and turning for ``--minutes`` (the recorder of
``krang_hw.app.bus_recorder``: real-bus frame timing, all frames of the default
configuration, about 8,000 frames/s), written once to ``--out`` and reused.

    python bench/bench_replay.py [--minutes 10] [--out bench-out]

Target (the replay issue): ≥ 20× real time.
"""

from __future__ import annotations

import argparse
import csv
import gzip
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import can  # noqa: E402

from krang_hw.app.bus_recorder import record  # noqa: E402
from krang_hw.app.config import KrangConfig  # noqa: E402
from krang_hw.app.estimation import FrameEstimator  # noqa: E402
from krang_hw.driver import from_message  # noqa: E402
from krang_hw.sim.scenarios import Profile  # noqa: E402


def course(seconds: float) -> Profile:
    """Speed up and slow down every 20 s (between 0 and 1.5 m/s), turn left and right."""
    accel, yaw = [], []
    for k in range(int(seconds // 20)):
        t0 = 20.0 * k
        accel += [(t0 + 1.0, 2.0, 0.75), (t0 + 11.0, 2.0, -0.75)]
        yaw += [(t0 + 4.0, 4.0, 0.8 if k % 2 == 0 else -0.8)]
    return Profile(accel=tuple(accel), yaw_rate=tuple(yaw))


def make_log(path: Path, minutes: float) -> Path:
    if path.exists():
        return path
    seconds = 60.0 * minutes
    t0 = time.perf_counter()
    print(f"recording {minutes:g} min of the virtual Krang driving ...", flush=True)
    rec = record(seconds, course(seconds), seed=11)
    with gzip.open(path, "wt") as f:
        f.write("\n".join(rec.lines) + "\n")
    print(f"  {len(rec.lines)} frames in {time.perf_counter() - t0:.0f} s -> {path}")
    return path


def baseline(log: Path, out: Path) -> float:
    t0 = time.perf_counter()
    est = FrameEstimator(KrangConfig.default(), start="flying")
    with out.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["t", "x", "psi", "phi", "xdot", "psidot", "phidot"])
        for msg in can.LogReader(str(log)):
            f = from_message(msg)
            if f is None:
                continue
            if est.frame(f).imu_update:
                e = est.estimate()
                if e is not None:
                    w.writerow([e.t, *e.state.tolist()])
    return time.perf_counter() - t0


def project(log: Path, out: Path) -> float:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "krang_hw.cli", "replay", str(log), "--csv",
                    str(out), "-q"], check=True, stdout=subprocess.DEVNULL,
                   stderr=subprocess.DEVNULL)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--out", default="bench-out")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    log = make_log(out / f"replay-{args.minutes:g}min.log.gz", args.minutes)
    seconds = 60.0 * args.minutes
    tb = baseline(log, out / "replay-baseline.csv")
    tp = project(log, out / "replay-project.csv")
    print(f"replay of {args.minutes:g} min of 1 kHz log (decode + estimator + CSV)")
    print(f"  straightforward loop (python-can LogReader, per frame)  {tb:7.1f} s  "
          f"{seconds / tb:5.1f}x real time")
    print(f"  krang replay (process start included)                  {tp:7.1f} s  "
          f"{seconds / tp:5.1f}x real time   (target >= 20x)")


if __name__ == "__main__":
    main()
