"""``krang demo``: the scenario library run closed loop on the reference robot's plant, the
reference LQR fed by the EKF (or by the truth, ``--truth``), with a summary table, one CSV per
scenario and a plot.

Until the on-robot daemon exists this is the most complete thing the project runs end to
end: Kane model → RK4 plant with drive train and pushes → sensor models (encoders, DMU with
noise and biases) → EKF → controller.
"""

from __future__ import annotations

import csv
import math
import sys
import time
from pathlib import Path

import numpy as np

from krang_hw.sim.scenarios import SCENARIOS, run_closed_loop

__all__ = ["run_demo"]


def _plot(results: dict[str, dict[str, np.ndarray]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(results), 3, figsize=(14, 2.6 * len(results)), squeeze=False)
    for row, (name, log) in zip(axes, results.items(), strict=True):
        t, tr, ref, cur = log["t"], log["truth"], log["ref"], log["currents"]
        row[0].plot(t, np.degrees(tr[:, 2]), label="φ")
        row[0].plot(t, np.degrees(ref[:, 2]), "--", label="φ ref")
        if not np.array_equal(log["est"], tr):
            row[0].plot(t, np.degrees(log["est"][:, 2]), ":", label="φ EKF")
        row[0].set_ylabel(f"{name}\npitch φ [°]")
        row[1].plot(t, tr[:, 3], label="ẋ [m/s]")
        row[1].plot(t, ref[:, 3], "--", label="ẋ ref")
        row[1].plot(t, tr[:, 4], label="ψ̇ [rad/s]")
        row[1].plot(t, ref[:, 4], ":", label="ψ̇ ref")
        row[2].plot(t, cur[:, 0], label="i_L")
        row[2].plot(t, cur[:, 1], label="i_R")
        row[2].set_ylabel("current [A]")
        for ax in row:
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7, loc="upper right")
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    fig.suptitle("Krang reference robot, closed loop: reference LQR fed by the EKF")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def run_demo(out_dir: str | Path = "demo-out", duration_s: float | None = None,
             show_progress: bool = True, use_ekf: bool = True) -> int:
    """Run every scenario; write ``<out>/<scenario>.csv`` and ``<out>/demo.png``.
    Returns a process exit status: 0 when every scenario stayed balanced."""
    from tqdm import tqdm

    from estimator.online import EkfStateSource
    from estimator.params import DriveTrain, ImuParams, RobotParams

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    results = {}
    rows = []
    for name, sc in SCENARIOS.items():
        t0 = time.perf_counter()

        def bar(it, name=name):
            return tqdm(it, desc=f"{name:13s}", unit="step", leave=False, mininterval=0.3,
                        disable=not show_progress)

        src = (EkfStateSource(RobotParams.reference(), ImuParams.reference(),
                              DriveTrain.reference()) if use_ekf else None)
        log = run_closed_loop(sc, duration=duration_s, progress=bar, estimator=src,
                              init_s=1.0 if use_ekf else 0.0).arrays()
        wall = time.perf_counter() - t0
        results[name] = log
        tr, ref = log["truth"], log["ref"]
        with (out / f"{name}.csv").open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["t_s", "x_m", "psi_rad", "phi_rad", "xd_mps", "psid_radps", "phid_radps",
                        "i_L_A", "i_R_A"])
            for k in range(len(log["t"])):
                w.writerow([f"{log['t'][k]:.4f}", *(f"{v:.6g}" for v in tr[k]),
                            *(f"{v:.4f}" for v in log["currents"][k])])
        balanced = bool(np.abs(tr[:, 2]).max() < math.radians(45))
        phi_rmse = math.degrees(float(np.sqrt(np.mean((log["est"][:, 2] - tr[:, 2]) ** 2))))
        rows.append((name, sc.description, phi_rmse, math.degrees(np.abs(tr[:, 2]).max()),
                     float(np.abs(log["currents"]).max()), float(tr[-1, 0]), float(tr[-1, 1]),
                     math.degrees(float(np.abs(tr[:, 2] - ref[:, 2]).max())), wall, balanced))
    _plot(results, out / "demo.png")
    fed = "EKF" if use_ekf else "truth"
    print(f"reference LQR fed by the {fed}; φ RMSE = estimate vs truth")
    print(f"{'scenario':13s} {'φ RMSE°':>8s} {'max|φ|°':>8s} {'max|i|A':>8s} {'x_end m':>8s} "
          f"{'ψ_end rad':>9s} {'max|φ-ref|°':>11s} {'wall s':>7s}  result")
    for name, _, rmse, phi, cur, x, psi, err, wall, ok in rows:
        print(f"{name:13s} {rmse:8.4f} {phi:8.2f} {cur:8.1f} {x:8.2f} {psi:9.2f} {err:11.2f} "
              f"{wall:7.2f}  {'balanced' if ok else 'FELL'}")
    print(f"\nwrote {out}/demo.png and one CSV per scenario in {out}/")
    sys.stdout.flush()
    return 0 if all(r[-1] for r in rows) else 1
