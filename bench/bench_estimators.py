"""Monte-Carlo accuracy of the EKF and the baselines, closed loop: each estimator feeds the
reference LQR on the plant through every scenario of the library.

    python bench/bench_estimators.py [--runs 50] [--out bench-out] [--jobs 2]

Per run: new sensor noise and biases (seed), the initial pitch perturbed by N(0, 0.5°),
1 s of standing data for initialization, and the drives' frame timing
(``krang_hw.sim.sensors.FrameTiming.drawn``: each drive's latency error N(0, 0.2 ms),
drifting by 30 µs/√s as the filter assumes (constant before 2026-12-21), each frame's
timestamp jitter 20 µs, ``SIM_JITTER_S``, the host's as on krang-drive-1;
``--exact-frames``: none, as before 2026-12-14). Reports per estimator and scenario the RMSE of
φ, φ̇, ẋ, ψ̇ and the end drift of x and ψ; for the EKF the NEES averaged over the runs
against the two-sided 95% χ² band and the mean NIS per sensor; the same for the EKF with
the plant's body mass and centre-of-mass distance 5% off the filter's; per state the mean
normalized error e²/σ²; the NIS per sensor averaged over every step. Writes
``<out>/estimators.md`` and one plot per scenario (estimate ±2σ against truth).

Targets (issue 5): φ RMSE ≤ 0.1° in every scenario and ≤ 25% of the best baseline in the
acceleration scenarios; average NEES inside the band with matched parameters; ≤ 0.2° with
the 5% mismatch.
"""

from __future__ import annotations

import argparse
import math
import pickle
import sys
import time
from dataclasses import replace
from multiprocessing import Pool
from pathlib import Path

import numpy as np
from scipy.stats import chi2

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from estimator.baselines import (
    AhrsFilter,
    BaselineStateSource,
    ComplementaryFilter,
    OriginalKrangKf,
)
from estimator.ekf import EkfTuning
from estimator.online import EkfStateSource
from estimator.params import DriveTrain, ImuParams, RobotParams
from krang_hw.sim.scenarios import SCENARIOS, run_closed_loop
from krang_hw.sim.sensors import SIM_JITTER_S, FrameTiming

ESTIMATORS = ["EKF", "EKF 5% mismatch", "original 2-state KF", "complementary", "madgwick",
              "mahony"]
FELL_RAD = math.radians(45)
DEG = 180 / math.pi


def make_source(name: str, exact_frames: bool = False):
    robot, imu, drive = RobotParams.reference(), ImuParams.reference(), DriveTrain.reference()
    if name.startswith("EKF"):
        # this simulator dates the IMU's samples exactly (no latency error: with one drawn
        # N(0, 0.115 ms), recover_tilt's φ RMSE went 0.036 -> 0.062°, docs/results.md), so
        # the published σ has no time base to carry. Its drives' frames are dated by their
        # stamps, jittered by SIM_JITTER_S, not on fitted schedules: the spread the daemon
        # takes for such frames (krang_hw.app.config, frame_schedule = false), not the
        # schedules' 3 µs (with that, accel_brake's encoder NIS was 13.5 of 2, 33 at 2 m/s)
        tn = EkfTuning(imu_latency_sigma_s=0.0)
        if not exact_frames:
            tn = replace(tn, encoder_time_sigma_s=(SIM_JITTER_S, SIM_JITTER_S))
        src = EkfStateSource(robot, imu, drive, tn)
        src.keep_log = True
        return src
    f = {"original 2-state KF": OriginalKrangKf, "complementary": ComplementaryFilter}.get(name)
    pf = f() if f is not None else AhrsFilter(name, imu)
    return BaselineStateSource(pf, robot, imu)


def one_run(job: tuple[str, str, int, bool]) -> dict:
    name, scen, seed, exact_frames = job
    rng = np.random.default_rng(10_000 + seed)
    # the same drives for every estimator of a seed
    timing = None if exact_frames else FrameTiming.drawn(np.random.default_rng(20_000 + seed))
    sc = SCENARIOS[scen]
    sc = replace(sc, phi0=sc.phi0 + math.radians(0.5) * rng.standard_normal())
    robot = RobotParams.reference()
    plant_robot = robot.scaled(mass=1.05, com=1.05) if "mismatch" in name else robot
    src = make_source(name, exact_frames)
    log = run_closed_loop(sc, robot=robot, plant_robot=plant_robot, seed=seed,
                          estimator=src, init_s=1.0, encoder_timing=timing).arrays()
    tr, est = log["truth"], log["est"]
    err = est - tr
    fell = bool(np.abs(tr[:, 2]).max() > FELL_RAD or not np.all(np.isfinite(est)))
    out = {"name": name, "scenario": scen, "seed": seed, "fell": fell,
           "rmse": np.sqrt(np.mean(err**2, axis=0)), "end": np.abs(err[-1, :2])}
    if name.startswith("EKF"):
        X = np.array(src.log_x)
        e = X[:, :6] - tr[:, :6]
        Pm = np.array(src.log_cov)  # the published covariance, with the time base's error
        out["nees"] = np.einsum("ti,ti->t", e, np.linalg.solve(Pm, e[:, :, None])[:, :, 0])
        out["sigma"] = np.sqrt(np.einsum("tii->ti", Pm))
        nis = np.array(src.log_nis)  # per step: encoders, gyro, accel
        out["nis"] = {k: float(np.mean(nis[:, i])) for i, k in
                      enumerate(("encoders", "gyro", "accel"))}
        # per state: mean of e_i² / P_ii (1 when that state's σ is right)
        out["nees_diag"] = np.mean(e**2 / np.einsum("tii->ti", Pm), axis=0)
        out["sensor_counts"] = src.ekf.sensor_counts
        if seed == 0:
            out["trace"] = {"t": log["t"], "truth": tr, "est": est, "sigma": out["sigma"]}
    return out


def plot_trace(scen: str, tr: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(12, 6), sharex=True)
    labels = [(2, "φ [°]", DEG), (5, "φ̇ [°/s]", DEG), (3, "ẋ [m/s]", 1.0), (4, "ψ̇ [rad/s]", 1.0)]
    for ax, (i, lab, k) in zip(axes.ravel(), labels, strict=True):
        t = tr["t"]
        ax.plot(t, tr["truth"][:, i] * k, "k", lw=1, label="truth")
        ax.plot(t, tr["est"][:, i] * k, "C0", lw=1, label="EKF")
        ax.fill_between(t, (tr["est"][:, i] - 2 * tr["sigma"][:, i]) * k,
                        (tr["est"][:, i] + 2 * tr["sigma"][:, i]) * k, color="C0", alpha=0.25,
                        label="±2σ")
        ax.set_ylabel(lab)
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    inset = axes[0, 0].inset_axes([0.55, 0.1, 0.4, 0.35])
    inset.plot(tr["t"], (tr["est"][:, 2] - tr["truth"][:, 2]) * DEG, "C3", lw=0.8)
    inset.fill_between(tr["t"], -2 * tr["sigma"][:, 2] * DEG, 2 * tr["sigma"][:, 2] * DEG,
                       color="C0", alpha=0.25)
    inset.set_title("φ error [°] and ±2σ", fontsize=7)
    inset.tick_params(labelsize=6)
    for ax in axes[1]:
        ax.set_xlabel("t [s]")
    fig.suptitle(f"EKF on the Kane model, closed loop: {scen} (seed 0)")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=50)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--out", default="bench-out")
    ap.add_argument("--estimators", default=",".join(ESTIMATORS))
    ap.add_argument("--scenarios", default=",".join(SCENARIOS))
    ap.add_argument("--exact-frames", action="store_true",
                    help="encoders without frame latency error and jitter")
    ap.add_argument("--report-only", action="store_true",
                    help="only tabulate the runs already in <out>/runs")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    names = args.estimators.split(",")
    scens = args.scenarios.split(",")
    # seeds outermost: an interrupted run still has every estimator and scenario
    jobs = [(n, s, k, args.exact_frames) for k in range(args.runs) for s in scens
            for n in names]
    cache = out / "runs"
    cache.mkdir(exist_ok=True)
    t0 = time.time()
    from tqdm import tqdm

    def path_of(job: tuple[str, str, int, bool]) -> Path:
        exact = "-exact" if job[3] else ""
        return cache / (f"{job[0].replace(' ', '_').replace('%', 'pct')}-{job[1]}-{job[2]}"
                        f"{exact}.pkl")

    todo = [] if args.report_only else [j for j in jobs if not path_of(j).exists()]
    with Pool(args.jobs) as pool:
        for res in tqdm(pool.imap_unordered(one_run, todo, chunksize=1), total=len(todo),
                        desc="Monte Carlo runs", mininterval=5.0):
            res.pop("trace_keep", None)
            path_of((res["name"], res["scenario"], res["seed"], args.exact_frames)
                    ).write_bytes(pickle.dumps(res))
    results = [pickle.loads(path_of(j).read_bytes()) for j in jobs if path_of(j).exists()]
    wall = time.time() - t0
    n_runs = min(sum(1 for r in results if r["name"] == n and r["scenario"] == s)
                 for n in names for s in scens)
    lines = [f"# Estimator accuracy, {n_runs} closed-loop runs per scenario "
             f"({wall / 60:.1f} min on {args.jobs} processes)", "",
             "RMSE over each run (after the 1 s standing initialization), averaged over runs; "
             "end drift = |error| of x and ψ at the end.", "",
             "| estimator | scenario | φ RMSE ° | φ̇ RMSE °/s | ẋ RMSE m/s | ψ̇ RMSE rad/s "
             "| x drift m | ψ drift rad | fell |", "|---|---|---|---|---|---|---|---|---|"]
    table: dict[tuple[str, str], np.ndarray] = {}
    for n in names:
        for s in scens:
            rs = [r for r in results if r["name"] == n and r["scenario"] == s]
            rm = np.mean([r["rmse"] for r in rs], axis=0)
            end = np.mean([r["end"] for r in rs], axis=0)
            fell = sum(r["fell"] for r in rs)
            table[(n, s)] = rm
            lines.append(f"| {n} | {s} | {rm[2] * DEG:.4f} | {rm[5] * DEG:.3f} | {rm[3]:.4f} | "
                         f"{rm[4]:.4f} | {end[0]:.4f} | {end[1]:.4f} | {fell}/{len(rs)} |")
    lines += ["", "## EKF consistency", "",
              "NEES of (x, ψ, φ, ẋ, ψ̇, φ̇) averaged over the runs at each step; the two-sided "
              "95% band for the average of N runs is [χ²₀.₀₂₅(6N)/N, χ²₀.₉₇₅(6N)/N].", "",
              "| estimator | scenario | mean ANEES | band | steps inside band | mean NIS enc/gyro/"
              "accel (dof 2/3/3) | e²/σ² x, ψ, φ, ẋ, ψ̇, φ̇ |", "|---|---|---|---|---|---|---|"]
    for n in [n for n in names if n.startswith("EKF")]:
        for s in scens:
            rs = [r for r in results if r["name"] == n and r["scenario"] == s]
            N = len(rs)
            L = min(len(r["nees"]) for r in rs)
            anees = np.mean([r["nees"][:L] for r in rs], axis=0)
            lo, hi = chi2.ppf(0.025, 6 * N) / N, chi2.ppf(0.975, 6 * N) / N
            inside = np.mean((anees >= lo) & (anees <= hi))
            nis = {k: np.mean([r["nis"][k] for r in rs]) for k in ("encoders", "gyro", "accel")}
            diag = np.mean([r["nees_diag"] for r in rs], axis=0)
            lines.append(f"| {n} | {s} | {anees.mean():.2f} | [{lo:.2f}, {hi:.2f}] | "
                         f"{inside * 100:.0f}% | {nis['encoders']:.2f} / {nis['gyro']:.2f} / "
                         f"{nis['accel']:.2f} | {', '.join(f'{d:.2f}' for d in diag)} |")
    lines += ["", "## Targets", ""]
    base = [n for n in names if not n.startswith("EKF")]
    for s in scens:
        if ("EKF", s) not in table:
            continue
        phi = table[("EKF", s)][2] * DEG
        best = min((table[(b, s)][2] * DEG for b in base), default=math.nan)
        mism = table.get(("EKF 5% mismatch", s), np.full(6, np.nan))[2] * DEG
        lines.append(f"- {s}: EKF φ RMSE {phi:.4f}° (≤ 0.1°: {'ok' if phi <= 0.1 else 'MISSED'}"
                     f"), best baseline {best:.4f}° (ratio {phi / best:.2f}), 5% mismatch "
                     f"{mism:.4f}° (≤ 0.2°: {'ok' if mism <= 0.2 else 'MISSED'})")
    text = "\n".join(lines) + "\n"
    (out / "estimators.md").write_text(text)
    print(text)
    for r in results:
        if "trace" in r and r["name"] == "EKF":
            plot_trace(r["scenario"], r["trace"], out / f"ekf_{r['scenario']}.png")
    print(f"wrote {out}/estimators.md and {out}/ekf_<scenario>.png")


if __name__ == "__main__":
    main()
