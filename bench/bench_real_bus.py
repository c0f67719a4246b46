"""Monte Carlo of the estimator on a real bus: the virtual Krang driving in closed loop,
recorded as candump logs with real-bus frame timing (each frame ready 0.15/0.3 ms after its
sampling instant per drive, queued by CAN-ID priority on the 1 Mbit/s bus, stamped with
20 µs of host jitter: ``krang_hw.app.bus_recorder``, the bus of docs/krang-hardware.md;
``--ready-spread S`` adds a random 0–S s to each frame's ready time, a stress the
documented bus does not have), then replayed
through the daemon's own path (``replay.engine.Replay``: protocol → EstimatorFeed → EKF,
flying start) and compared with the truth.

Scenarios (random per run, seeded):

- ``quiet``       driving at up to 1.5 m/s and turning at up to ±1.2 rad/s, nothing else;
- ``shove``       the same with one shove of 50–100 N for 0.1–0.3 s, any horizontal
                  direction, at 4–8 s;
- ``turn``        driving at up to 1 m/s and turning at ±1.5 rad/s;
- ``flying``      driving at up to 2 m/s and turning at up to ±1.5 rad/s; the log cut at a
                  random 3–6 s, the replay starts on the cut's first frame;
- ``flying_shove`` the ``flying`` start, then a shove as in ``shove`` 1–2 s after the cut
                  (a filter not yet converged: krang-drive-1's case of docs/estimator.md,
                  "The parameters hold through a shove");
- ``slip``        the ``quiet`` drive with one wheel slipping (its encoder 20–50% fast for
                  0.2–0.5 s at 4–8 s);

and the closed-loop library's five (``krang_hw.sim.scenarios``: balance_push, accel_brake,
spin, circle, recover_tilt) as they are, now with the real bus's timing; each with the DMU
at 1 kHz, 500 Hz and 200 Hz (``@500``, ``@200``; its rate is not documented, and at 500 Hz
every other drive frame queues behind its pair). Per scenario: φ, ẋ, x RMSE (after the
first 0.5 s of the replay; x relative to where the filter started), the mean 6-state NEES,
per sensor the mean NIS and the fraction of gated updates, recoveries, push alarms and
slips; for shoves x and ẋ errors 0.5 s after the shove ends (the x error the shove added);
for flying starts φ and ẋ errors 1 s after the first frame.

    python bench/bench_real_bus.py --runs 10 --out bench-out
"""

from __future__ import annotations

import argparse
import ast
import math
import multiprocessing as mp
import pickle
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from estimator.ekf import chi2_quantile  # noqa: E402
from estimator.params import RobotParams, TorqueDisturbance  # noqa: E402
from krang_hw.app.bus_recorder import T0, BusTiming, Slip, record, truth_at, write_log  # noqa: E402
from krang_hw.app.config import KrangConfig  # noqa: E402
from krang_hw.sim.plant import Push  # noqa: E402
from krang_hw.sim.scenarios import SCENARIOS as LIBRARY  # noqa: E402
from krang_hw.sim.scenarios import Profile  # noqa: E402
from replay.engine import Replay  # noqa: E402
from replay.logs import read_log  # noqa: E402
from replay.timing import identify_timing, with_timing  # noqa: E402

DEG = math.pi / 180.0
SCENARIOS = ("quiet", "shove", "turn", "flying", "flying_shove", "slip", *LIBRARY)
# each scenario's random stream, as when its runs in docs/results.md were drawn (slip's since
# 2026-12-14, flying_shove's on 2026-12-18: the two share one, each uses it its own way)
_RNG_KEY = {"quiet": 0, "shove": 1, "turn": 2, "flying": 3, "flying_shove": 4, "slip": 4}
RATES = (1000.0, 500.0, 200.0)  # Hz, the DMU's: not documented
DURATION = 12.0
SETTLED_S = 2.0  # s after the start: the settled part's NIS (the turning target's second count)
SENSORS = ("gyro", "accel", "encoder_left", "encoder_right")


def _drive(rng: np.random.Generator, v_max: float, r_max: float, r_min: float = 0.0
           ) -> tuple[Profile, float, float]:
    v = float(rng.uniform(0.3, v_max))
    r = float(rng.uniform(r_min, r_max)) * float(rng.choice((-1.0, 1.0)))
    # up to speed over 1.5 s from 0.5 s; the turn from 1.5 s
    return Profile(accel=((0.5, 1.5, v / 1.5),), yaw_rate=((1.5, 60.0, r),)), v, r


def plan(scen: str, seed: int) -> dict:
    p: dict = {"pushes": (), "slip": None, "cut": 0.0, "duration": DURATION, "phi0": 0.0}
    if scen in LIBRARY:  # the closed-loop library's, unchanged (its noise seeds differ)
        sc = LIBRARY[scen]
        p.update(profile=sc.profile, pushes=sc.pushes, duration=sc.duration, phi0=sc.phi0,
                 v=0.0, r=0.0)
        return p
    rng = np.random.default_rng([seed, _RNG_KEY[scen]])
    if scen in ("quiet", "shove", "slip"):
        p["profile"], p["v"], p["r"] = _drive(rng, 1.5, 1.2)
    elif scen == "turn":
        p["profile"], p["v"], p["r"] = _drive(rng, 1.0, 1.5, 1.5)
    else:
        p["profile"], p["v"], p["r"] = _drive(rng, 2.0, 1.5)
        p["cut"] = float(rng.uniform(3.0, 6.0))
        p["duration"] = p["cut"] + 4.0
    if scen in ("shove", "flying_shove"):
        f, d, a = rng.uniform(50, 100), rng.uniform(0.1, 0.3), rng.uniform(0, 2 * math.pi)
        at = rng.uniform(4, 8) if scen == "shove" else p["cut"] + rng.uniform(1.0, 2.0)
        p["pushes"] = (Push(float(at), float(d),
                            (float(f * math.cos(a)), float(f * math.sin(a)), 0.0)),)
        p["shove"] = (float(f), float(d), math.degrees(float(a)))
    if scen == "slip":
        p["slip"] = Slip(float(rng.uniform(4, 8)), float(rng.uniform(0.2, 0.5)),
                         float(rng.uniform(0.2, 0.5)), str(rng.choice(("left", "right"))))
    return p


def _replay(log: Path, cfg: KrangConfig, truth: np.ndarray, p: dict) -> dict:
    rep = Replay(cfg, start="flying")
    t, est, cov = [], [], []

    def on_row(row) -> None:
        t.append(row.t_frame)
        est.append(row.state)
        cov.append(rep.feed.ekf.reported_covariance())

    # each sensor's NIS from SETTLED_S after the start on too: the flying start's first
    # seconds, while it learns the drives' latencies, are below 1 (a covariance that says how
    # little is known), and they alone take a 12-s run's whole mean out of its band
    settled: dict[str, list[float]] = {n: [0.0, 0.0] for n in SENSORS}

    def on_update(sensor: str, t_abs: float, y: object, s: object, nis: float,
                  accepted: bool) -> None:
        if t_abs - T0 >= p["cut"] + SETTLED_S:
            settled[sensor][0] += nis
            settled[sensor][1] += 1

    rep.on_update = on_update
    rep.run(read_log(log), t_from=p["cut"], on_row=on_row)
    t_a, est_a, cov_a = np.array(t), np.array(est), np.array(cov)
    err = est_a - truth_at(truth, t_a)
    err[:, :2] -= err[0, :2]  # x and ψ: relative to where the filter started
    t_rel = t_a - T0
    keep = t_rel >= p["cut"] + 0.5
    nees = np.einsum("ni,nij,nj->n", err[keep], np.linalg.inv(cov_a[keep]), err[keep])
    sig = np.sqrt(np.diagonal(cov_a[keep], axis1=1, axis2=2))
    s = rep.summary()
    out = {"fell": bool(np.max(np.abs(truth_at(truth, t_a)[:, 2])) > 0.5),
           "phi_rmse": float(np.sqrt(np.mean(err[keep, 2] ** 2))),
           "xd_rmse": float(np.sqrt(np.mean(err[keep, 3] ** 2))),
           "x_rmse": float(np.sqrt(np.mean(err[keep, 0] ** 2))),
           "nees": float(np.mean(nees)),
           "e2s2": np.mean((err[keep] / sig) ** 2, axis=0).tolist(),
           "sensors": {n: s["sensors"][n] for n in SENSORS if n in s["sensors"]},
           "push_alarms": s["push_alarms"], "slips": dict(rep.feed.ekf.slips),
           "settled_nis": {n: (v[0] / v[1], int(v[1])) for n, v in settled.items() if v[1]}}
    if p["pushes"]:
        push = p["pushes"][0]
        i0 = int(np.searchsorted(t_rel, push.t_start))
        i1 = min(len(t_rel) - 1, int(np.searchsorted(t_rel, push.t_start + push.duration + 0.5)))
        out["after_x"] = float(abs(err[i1, 0] - err[i0, 0]))
        out["after_xd"] = float(abs(err[i1, 3]))
    if p["cut"]:
        i1 = int(np.searchsorted(t_rel, p["cut"] + 1.0))
        out["fly_phi"] = float(abs(err[i1, 2]))
        out["fly_xd"] = float(abs(err[i1, 3]))
    return out


def _toml(v: bool | float | list) -> str:
    """An override's value as TOML."""
    return str(v).lower() if isinstance(v, bool) else repr(v)


def one_run(job: tuple[str, float, int, dict, bool, float, dict]) -> dict:
    """One log, replayed with the configured frame timing (what the daemon does online)
    and, with ``identify``, with the timing identified from the log (`krang replay
    --timing identify`). ``overrides``: [estimator] keys changed from the defaults;
    ``plant``: the simulated robot's differences from the reference (``disturbance``:
    (abs N·m, rel[, correlation time s[, common fraction]]) of its wheel-torque
    disturbance; ``heavier``: its body's mass and moments scaled by that factor, the model
    left as it is)."""
    scen, rate, seed, overrides, identify, spread, plant = job
    p = plan(scen, seed)
    dist: TorqueDisturbance | str = "reference"
    if "disturbance" in plant:  # the values left out: the reference's
        ref = TorqueDisturbance.reference()
        given = list(plant["disturbance"])
        abs_nm, rel, corr, common = given + [ref.corr_s, ref.torque_common_sigma][len(given) - 2:]
        dist = TorqueDisturbance(torque_abs_sigma=abs_nm, torque_rel_sigma=rel, corr_s=corr,
                                 torque_common_sigma=common)
    robot = (RobotParams.reference().scaled(mass=plant["heavier"]) if "heavier" in plant
             else None)
    rec = record(p["duration"], p["profile"], p["pushes"], seed=seed, imu_rate_hz=rate,
                 timing=BusTiming(ready_spread_s=spread), slip=p["slip"],
                 initial_pitch=p["phi0"], disturbance=dist, plant_robot=robot)
    # as a file's [estimator] would set them: the keys that follow frame_schedule do
    cfg = KrangConfig.loads("[estimator]\n" + "".join(
        f"{k} = {_toml(v)}\n" for k, v in overrides.items()))
    identified, fit = None, None
    with tempfile.TemporaryDirectory() as d:
        log = write_log(Path(d) / "run.log", rec.lines)
        online = _replay(log, cfg, rec.truth, p)
        if identify:
            frames = (lf for lf in read_log(log) if lf.frame.timestamp - T0 >= p["cut"])
            fit = identify_timing(frames, cfg)
            identified = _replay(log, with_timing(cfg, fit), rec.truth, p)
    return {"scenario": scen, "rate": rate, "seed": seed, "v": p["v"], "r": p["r"],
            "shove": p.get("shove"), "online": online, "identified": identified,
            "timing": None if fit is None else (fit.latency_s, fit.sigma_s)}


def _fmt_table(results: list[dict]) -> list[str]:
    lines = ["| scenario | runs | φ RMSE ° (mean / max) | ẋ RMSE cm/s | x RMSE cm | NEES (6) "
             "| mean NIS gyro / accel / enc L / enc R (dof 3/3/1/1) "
             "| e²/σ² x, ψ, φ, ẋ, ψ̇, φ̇ | gated % max per sensor | recoveries | push alarms | slips "
             "| fell |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    rates = sorted({r["rate"] for r in results}, reverse=True)
    for scen in SCENARIOS:
        for rate in rates:
            rs = [r for r in results if r["scenario"] == scen and r["rate"] == rate]
            if not rs:
                continue
            name = scen if rate == 1000.0 else f"{scen}@{rate:g}"
            phi = [r["phi_rmse"] / DEG for r in rs]
            nis = [np.mean([r["sensors"][n]["mean_nis"] for r in rs]) for n in SENSORS]
            gated = max(100 * r["sensors"][n]["gated_fraction"] for r in rs for n in SENSORS)
            rec = sum(sum(r["sensors"][n]["recoveries"] for n in SENSORS) for r in rs)
            lines.append(
                f"| {name} | {len(rs)} | {np.mean(phi):.4f} / {np.max(phi):.4f} "
                f"| {100 * np.mean([r['xd_rmse'] for r in rs]):.2f} "
                f"| {100 * np.mean([r['x_rmse'] for r in rs]):.2f} "
                f"| {np.mean([r['nees'] for r in rs]):.2f} "
                f"| {' / '.join(f'{v:.2f}' for v in nis)} "
                f"| {', '.join(f'{v:.1f}' for v in np.mean([r['e2s2'] for r in rs], axis=0))} "
                f"| {gated:.2f} | {rec} "
                f"| {sum(r['push_alarms'] for r in rs)} "
                f"| {sum(sum(r['slips'].values()) for r in rs)} "
                f"| {sum(r['fell'] for r in rs)} |")
    return lines


def _fmt_targets(results: list[dict]) -> list[str]:
    out = ["", "| target | measured (worst run) |", "|---|---|"]
    gated = max((100 * r["sensors"][n]["gated_fraction"], r["scenario"], n)
                for r in results for n in SENSORS)
    out.append(f"| no sensor gated in > 1% of its updates | {gated[0]:.2f}% ({gated[1]}, "
               f"{gated[2]}) |")
    sh = [r for r in results if "after_x" in r]
    if sh:
        out.append(f"| shove: x within 1 cm 0.5 s after | "
                   f"{100 * max(r['after_x'] for r in sh):.2f} cm |")
        out.append(f"| shove: ẋ within 2 cm/s 0.5 s after | "
                   f"{100 * max(r['after_xd'] for r in sh):.2f} cm/s |")
        out.append(f"| shove runs: φ RMSE ≤ 0.1° | "
                   f"{max(r['phi_rmse'] for r in sh) / DEG:.4f}° |")
    fl = [r for r in results if "fly_phi" in r]
    if fl:
        out.append(f"| flying start: φ within 0.2° 1 s after | "
                   f"{max(r['fly_phi'] for r in fl) / DEG:.4f}° |")
        out.append(f"| flying start: ẋ within 2 cm/s 1 s after | "
                   f"{100 * max(r['fly_xd'] for r in fl):.2f} cm/s |")
    for rate in sorted({r["rate"] for r in results if r["rate"] < 1000.0}, reverse=True):
        w = max((r for r in results if r["rate"] == rate), key=lambda r: r["phi_rmse"])
        out.append(f"| DMU at {rate:g} Hz: φ RMSE ≤ 0.1° | {w['phi_rmse'] / DEG:.4f}° "
                   f"({w['scenario']}) |")
    tu = [r for r in results if r["scenario"] == "turn"]
    for n in SENSORS:
        inside = sum(r["sensors"][n]["nis_band_95"][0] <= r["sensors"][n]["mean_nis"]
                     <= r["sensors"][n]["nis_band_95"][1] for r in tu)
        if tu:
            dof = tu[0]["sensors"][n]["dof"]
            st = [r["settled_nis"][n] for r in tu if n in r["settled_nis"]]
            # the band of the settled part's own count: χ²(dof·k)/k, as the summary's
            calm = sum(chi2_quantile(0.025, k * dof) / k <= m <= chi2_quantile(0.975, k * dof) / k
                       for m, k in st)
            out.append(f"| turning at 1.5 rad/s: {n} mean NIS in its 95% band | "
                       f"{inside} of {len(tu)} runs (mean NIS "
                       f"{np.mean([r['sensors'][n]['mean_nis'] for r in tu]):.2f}); from "
                       f"{SETTLED_S:g} s after the start: {calm} of {len(st)} (mean NIS "
                       f"{np.mean([m for m, _ in st]):.3f}) |")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--scenarios", default=",".join(SCENARIOS))
    ap.add_argument("--rates", default=",".join(f"{r:g}" for r in RATES))
    ap.add_argument("--jobs", type=int, default=mp.cpu_count())
    ap.add_argument("--out", default="bench-out")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="an [estimator] key changed from the defaults (repeatable)")
    ap.add_argument("--no-identify", action="store_true",
                    help="only the configured timing (no identified-timing replay)")
    ap.add_argument("--plant-disturbance", metavar="ABS,REL[,CORR[,COMMON]]",
                    help="the plant's wheel-torque disturbance, N·m, fraction of the "
                         "torque, correlation time s and the fraction common to both "
                         "wheels (default: the reference robot's [disturbance], and its "
                         "for the values left out; 0.05,0.01,0.02 is the stress variant "
                         "of docs/results.md, the level assumed before 2026-12-22; a "
                         "COMMON of 0 the plant before 2026-12-25)")
    ap.add_argument("--plant-heavier", type=float, metavar="F",
                    help="the plant's body mass and moments times F (the model stays)")
    ap.add_argument("--ready-spread", type=float, default=0.0, metavar="S",
                    help="each frame ready a further uniform 0..S s late (default 0: the "
                         "documented bus; 2e-4 is the stress variant of docs/results.md)")
    args = ap.parse_args()
    overrides: dict = {}
    defaults = KrangConfig.default().tables["estimator"]
    for kv in args.set:
        k, v = kv.split("=", 1)
        val = ast.literal_eval(v)  # a number, or a list for the per-drive keys
        if isinstance(defaults.get(k), bool):  # frame_schedule=0 / True
            overrides[k] = bool(val)
        else:
            overrides[k] = list(val) if isinstance(val, tuple | list) else float(val)
    out = Path(args.out)
    (out / "real_bus_runs").mkdir(parents=True, exist_ok=True)
    plant: dict = {}
    if args.plant_disturbance:
        plant["disturbance"] = tuple(float(v) for v in args.plant_disturbance.split(","))
    if args.plant_heavier:
        plant["heavier"] = args.plant_heavier
    jobs = [(s, float(r), seed, overrides, not args.no_identify, args.ready_spread, plant)
            for seed in range(args.runs) for s in args.scenarios.split(",")
            for r in args.rates.split(",")]

    def path_of(job: tuple) -> Path:
        return out / "real_bus_runs" / f"{job[0]}_{int(job[1])}_{job[2]}.pkl"

    todo = [j for j in jobs if not path_of(j).exists()]
    t0 = time.perf_counter()
    from tqdm import tqdm
    with mp.Pool(args.jobs) as pool:
        for res in tqdm(pool.imap_unordered(one_run, todo), total=len(todo), unit="run"):
            path_of((res["scenario"], res["rate"], res["seed"])).write_bytes(pickle.dumps(res))
    if overrides:
        print(f"[estimator] overrides: {overrides}")
    if plant:
        print(f"plant: {plant}")
    results = [pickle.loads(path_of(j).read_bytes()) for j in jobs]
    lines = [f"# Real-bus Monte Carlo, {args.runs} runs per scenario "
             f"({time.perf_counter() - t0:.0f} s), frames' ready spread "
             f"{args.ready_spread * 1e3:g} ms"]
    for variant, title in (("online", "configured frame timing (the daemon, online)"),
                           ("identified", "timing identified from each log (krang replay "
                                          "--timing identify)")):
        if any(r[variant] is None for r in results):
            continue
        flat = [{**r[variant], "scenario": r["scenario"], "rate": r["rate"]} for r in results]
        lines += ["", f"## {title}", "", *_fmt_table(flat), *_fmt_targets(flat)]
    fits = [r["timing"] for r in results if r["timing"] is not None]
    lat = np.array([f[0] for f in fits] or [(np.nan, np.nan)]) * 1e3
    sig = np.array([f[1] for f in fits] or [(np.nan, np.nan)]) * 1e6
    lines += ["", f"Identified latency left/right: {lat[:, 0].mean():.3f}/{lat[:, 1].mean():.3f}"
              f" ms (mean), spread {sig[:, 0].mean():.0f}/{sig[:, 1].mean():.0f} µs"]
    (out / "real_bus.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    print(f"wrote {out}/real_bus.md")


if __name__ == "__main__":
    main()
