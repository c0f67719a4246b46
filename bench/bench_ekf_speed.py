"""Cost of one 1 kHz estimator cycle (predict + encoder update + IMU update), natively,
beside a straightforward filterpy EKF with finite-difference Jacobians in the same run.

    python bench/bench_ekf_speed.py

Both filters have the same 21 states, noise and measurement models and call the same
compiled model code for f(x) and h(x); the baseline uses filterpy's own ``update`` (inverse
of S, no Joseph form) three times per cycle and central finite differences for F and every
H, where ours uses the analytic Jacobians, one batched Joseph update and the compiled cycle.
Targets: median ≤ 60 µs and ≥ 3× faster than the baseline (issue 5); median ≤ 40 µs
(issue 11, with the real-bus states and rules).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from filterpy.kalman import ExtendedKalmanFilter

from estimator.ekf import N_STATE, KrangEkf
from estimator.params import ImuParams, RobotParams

CYCLES = 3000
WARMUP = 300


class FiniteDifferenceEkf:
    """The obvious implementation: filterpy's EKF, our models, numerical Jacobians."""

    def __init__(self, ours: KrangEkf) -> None:
        self.m = ours  # borrowed for its models (evaluated at arbitrary states)
        self.f = ExtendedKalmanFilter(dim_x=N_STATE, dim_z=3)
        self.f.x = ours.x.reshape(-1, 1).copy()
        self.f.P = ours.P.copy()

    def _propagate(self, x: np.ndarray, dt: float) -> np.ndarray:
        m = self.m
        m.x = x.copy()
        m._linearize()
        m._predict_step(dt)
        return m.x.copy()

    def _h(self, x: np.ndarray, sensor: str) -> np.ndarray:
        m = self.m
        m.x = x.copy()
        m._linearize()
        return m.measurement_model(sensor)[0]

    def _jac(self, fn, x: np.ndarray) -> np.ndarray:
        cols = []
        for i in range(N_STATE):
            e = np.zeros(N_STATE)
            e[i] = 1e-6 * max(1.0, abs(x[i]))
            cols.append((fn(x + e) - fn(x - e)) / (2 * e[i]))
        return np.array(cols).T

    def cycle(self, dt: float, z: dict[str, np.ndarray]) -> None:
        f = self.f
        x = f.x.ravel()
        F = self._jac(lambda v: self._propagate(v, dt), x)
        P_saved = self.m.P.copy()
        f.x = self._propagate(x, dt).reshape(-1, 1)
        self.m.P = P_saved
        f.P = F @ f.P @ F.T + self.m.Q
        for sensor, value in z.items():
            R = self.m.measurement_model(sensor)[2]

            def hx(v: np.ndarray, s: str = sensor) -> np.ndarray:
                return self._h(v.ravel(), s).reshape(-1, 1)

            def H(v: np.ndarray, s: str = sensor) -> np.ndarray:
                return self._jac(lambda w: self._h(w, s), v.ravel())

            f.update(np.asarray(value).reshape(-1, 1), H, hx, R=R)


def measurements() -> dict[str, np.ndarray]:
    return {"encoders": np.array([1e-4, -1e-4]), "gyro": np.array([1e-3, -2e-3, 5e-4]),
            "accel": np.array([6.80, 6.81, 9.40])}


def time_ours() -> np.ndarray:
    ekf = KrangEkf(RobotParams.reference(), ImuParams.reference())
    ekf.initialize(0.0, 0.01, np.zeros(3))
    z = measurements()
    out = []
    t = 0.0
    for _ in range(CYCLES):
        t += 1e-3
        t0 = time.perf_counter()
        ekf.set_torque(t - 1e-3, (5.0, 5.0))
        ekf.update(t, **z)
        out.append(time.perf_counter() - t0)
    return np.array(out[WARMUP:]) * 1e6


def time_baseline() -> np.ndarray:
    ours = KrangEkf(RobotParams.reference(), ImuParams.reference())
    ours.initialize(0.0, 0.01, np.zeros(3))
    ours.tau = np.array([5.0, 5.0])
    b = FiniteDifferenceEkf(ours)
    z = measurements()
    out = []
    for _ in range(CYCLES // 10):
        t0 = time.perf_counter()
        b.cycle(1e-3, z)
        out.append(time.perf_counter() - t0)
    return np.array(out[WARMUP // 10:]) * 1e6


def main() -> None:
    t0 = time.perf_counter()
    KrangEkf(RobotParams.reference(), ImuParams.reference())  # loads the compiled kernels
    load_s = time.perf_counter() - t0
    ours, base = time_ours(), time_baseline()
    print(f"One 1 kHz cycle (predict + encoders + gyro + accelerometer), {N_STATE} states, "
          f"numpy {np.__version__}")
    print(f"  {'filter':44s} {'median':>9s} {'p99':>9s}")
    print(f"  {'filterpy EKF, finite-difference Jacobians':44s} {np.median(base):7.0f} µs "
          f"{np.percentile(base, 99):7.0f} µs")
    print(f"  {'krang-hw KrangEkf (analytic, Joseph, batched)':44s} {np.median(ours):7.0f} µs "
          f"{np.percentile(ours, 99):7.0f} µs")
    print(f"  first KrangEkf of the process (loads the compiled kernels): {load_s:.2f} s")
    speedup = np.median(base) / np.median(ours)
    print(f"  speed-up {speedup:.1f}x (target ≥ 3x: {'ok' if speedup >= 3 else 'MISSED'}); "
          f"median target ≤ 60 µs (issue 5): {'ok' if np.median(ours) <= 60 else 'MISSED'}, "
          f"≤ 40 µs (issue 11): {'ok' if np.median(ours) <= 40 else 'MISSED'}")


if __name__ == "__main__":
    main()
