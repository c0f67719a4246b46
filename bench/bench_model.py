"""Cost per call of the numeric Kane model, natively, beside a straightforward numpy
implementation of the same equations in the same run.

    python bench/bench_model.py

Targets (issue 3, this 2-core machine): accelerations ≤ 20 µs, both Jacobians ≤ 40 µs.
The baseline builds A, C q̇, G and B as numpy arrays and calls np.linalg.solve; its
Jacobians are central finite differences of that (13 evaluations).
"""

from __future__ import annotations

import math
import statistics
import sys
import timeit
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from estimator.model import RobotParams, WipModel


class NumpyBaseline:
    """The equations of docs/model.md written the obvious way with numpy arrays."""

    def __init__(self, p: RobotParams) -> None:
        self.p = p

    def accelerations(self, q: float, qd: np.ndarray, tau: np.ndarray) -> np.ndarray:
        p = self.p
        m = p.m_B
        s, c = np.sin(q), np.cos(q)
        M1 = p.MY_B * c + p.MZ_B * s
        M2 = p.MZ_B * c - p.MY_B * s
        M3 = p.YY_B * c**2 + p.ZZ_B * s**2 + 2 * p.YZ_B * s * c
        M4 = p.XY_B * c + p.XZ_B * s - p.MX_B * M1 / m
        M5 = p.XY_B * s - p.XZ_B * c + p.MX_B * M2 / m
        M8 = p.YZ_B * np.cos(2 * q) + (p.ZZ_B - p.YY_B) * s * c
        M7 = 2 * M1 * M2 / m - 2 * M8
        A = np.array([
            [m + 2 * p.m_w + 2 * p.YY_w / p.R**2, p.MX_B, -M1],
            [p.MX_B, p.m_w * p.L**2 / 2 + p.YY_w * p.L**2 / (2 * p.R**2) + 2 * p.ZZ_w
             + M2**2 / m + M3 + p.MX_B**2 / m, M4],
            [-M1, M4, (p.MY_B**2 + p.MZ_B**2) / m + p.XX_B]])
        C = np.array([
            [0, M2 * qd[1], M2 * qd[2]],
            [-0.5 * M2 * qd[1], -0.5 * M2 * qd[0] + 0.5 * M7 * qd[2],
             M5 * qd[2] + 0.5 * M7 * qd[1]],
            [0, (M8 - M1 * M2 / m) * qd[1], 0]])
        B = np.array([[1 / p.R, 1 / p.R], [-p.L / (2 * p.R), p.L / (2 * p.R)], [1, 1]])
        G = np.array([0, 0, p.g * M2])
        return np.linalg.solve(A, B @ tau + G - C @ qd)

    def dynamics(self, s: np.ndarray, tau: np.ndarray) -> np.ndarray:
        qdd = self.accelerations(self.p.kappa - s[2], s[3:6], tau)
        return np.concatenate([s[3:6], qdd])

    def jacobians(self, s: np.ndarray, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        F = np.zeros((6, 6))
        G = np.zeros((6, 2))
        for i in range(6):
            e = np.zeros(6)
            e[i] = 1e-6
            F[:, i] = (self.dynamics(s + e, tau) - self.dynamics(s - e, tau)) / 2e-6
        for i in range(2):
            e = np.zeros(2)
            e[i] = 1e-4
            G[:, i] = (self.dynamics(s, tau + e) - self.dynamics(s, tau - e)) / 2e-4
        return F, G


def per_call_us(fn, number: int) -> float:
    runs = timeit.repeat(fn, number=number, repeat=7)
    return statistics.median(runs) / number * 1e6


def main() -> None:
    p = RobotParams.reference()
    ours, base = WipModel(p), NumpyBaseline(p)
    q, qd, tau = p.kappa - 0.05, np.array([0.8, 0.4, -0.3]), np.array([12.0, -7.0])
    s = np.array([0.0, 0.0, 0.05, 0.8, 0.4, -0.3])
    # same numbers first: a bench of two different functions measures nothing
    assert np.allclose(ours.accelerations(q, qd, tau), base.accelerations(q, qd, tau),
                       rtol=1e-12)
    F_b, G_b = base.jacobians(s, tau)
    jac = ours.jacobians(s, tau)
    assert np.allclose(jac.F, F_b, rtol=1e-5, atol=1e-6) and np.allclose(jac.G, G_b, atol=1e-8)

    rows = [
        ("accelerations", per_call_us(lambda: base.accelerations(q, qd, tau), 5000),
         per_call_us(lambda: ours.accelerations(q, qd, tau), 20000), 20.0),
        ("both Jacobians (F, G)", per_call_us(lambda: base.jacobians(s, tau), 500),
         per_call_us(lambda: ours.jacobians(s, tau), 5000), 40.0),
        ("dynamics (6-state ṡ)", per_call_us(lambda: base.dynamics(s, tau), 5000),
         per_call_us(lambda: ours.dynamics(s, tau), 20000), math.nan),
    ]
    print(f"Kane model cost per call, median of 7 repeats, Python {sys.version.split()[0]}, "
          f"numpy {np.__version__}")
    print(f"{'operation':24s} {'numpy baseline':>15s} {'krang-hw':>10s} {'speed-up':>9s} "
          f"{'target':>8s}")
    for name, b, o, target in rows:
        t = f"≤{target:.0f} µs" if math.isfinite(target) else "-"
        ok = "" if not math.isfinite(target) else ("  ok" if o <= target else "  MISSED")
        print(f"{name:24s} {b:12.2f} µs {o:7.2f} µs {b / o:8.1f}x {t:>8s}{ok}")


if __name__ == "__main__":
    main()
