"""``krang replay``: re-estimate a log offline, on its frames' own timestamps."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

if TYPE_CHECKING:
    from krang_hw.app.config import KrangConfig
    from replay.engine import Row, RowBlock
    from replay.logs import LogStats
    from replay.noise import NoiseScore

__all__ = ["add_parser", "run"]

HELP = """\
Re-estimate a log: its frames go through the same protocol decoder and EKF feed as on the
robot, on the frames' own timestamps, so a replay of a daemon's log reproduces its
estimates. LOG is a candump -l/-L log (or candump's screen format with absolute or
zero-based stamps: -ta, -tA, -tz), .asc, .blf, .trc, .csv (python-can) or a daemon MCAP,
plain or .gz. A log may start mid-stream: the drives' constants (k_p, k_i, switching
frequency) then come from the configuration, and the filter starts in motion.

Outputs: --csv one row per IMU update (t s from the log's first frame, x m, psi rad, phi
rad, xdot m/s, psidot rad/s, phidot rad/s, their sigmas, ok); --out an MCAP of /state,
/health and /innovations for Foxglove; --report DIR plots and index.html. A summary of the
sensors (rates, NIS, gated fraction) is printed at the end.
"""


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("replay", help="re-estimate a CAN log offline (CSV, MCAP, report)",
                       description=HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("log", help="the log file")
    p.add_argument("--config", help="TOML configuration (default: the reference robot)")
    p.add_argument("--csv", help="write the estimates to this CSV file")
    p.add_argument("--out", help="write /state, /health, /innovations to this MCAP file")
    p.add_argument("--report", help="write plots and index.html into this directory")
    p.add_argument("--from", dest="t_from", type=float, metavar="S",
                   help="start estimating S seconds after the log's first frame")
    p.add_argument("--to", dest="t_to", type=float, metavar="S",
                   help="stop S seconds after the log's first frame")
    p.add_argument("--start", choices=("flying", "auto", "stand"), default=None,
                   help="how the filter starts: in motion at once (default), standing data "
                        "if the log starts still, or only from still standing data (default "
                        "for a daemon's MCAP log: as the daemon did)")
    p.add_argument("--timing", choices=("identify", "config"), default=None,
                   help="the drives' frame latency and timestamp spread: as configured "
                        "(default; the spread is then estimated online, as the daemon "
                        "does), or identified from the first --identify-s of the log "
                        "first (the latency fit is weak; the spread is the one the "
                        "filter learned there)")
    p.add_argument("--noise", choices=("identify", "config"), default=None,
                   help="the EKF's process noise (the wheel-torque disturbance's levels and "
                        "correlation time, the push's quiet spread): as configured "
                        "(default), or identified from the first --identify-s of the log "
                        "first, by the likelihood of the innovations with every sensor's "
                        "mean NIS kept in its band (replay/noise.py; about 20 replays of "
                        "that part of the log); the values found are printed as an "
                        "[estimator] table for a configuration file")
    p.add_argument("--identify-s", type=float, default=20.0, metavar="S",
                   help="seconds of log the timing and the noise are identified on "
                        "(default 20)")
    p.add_argument("--compare", metavar="OTHER",
                   help="RMSE per state against another estimate stream (a CSV with t and "
                        "state columns, e.g. another replay or a motion-capture reference, "
                        "or an MCAP's /state: a daemon's log compares the replay with its online "
                        "estimates); the plot goes to the report directory (or "
                        "compare.png beside --csv)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def _fmt(v: float) -> str:
    return repr(float(v))  # shortest exact form: two replays give identical files


def _csv_line(row: Row) -> str:
    vals = [_fmt(row.t), *(_fmt(v) for v in row.state), *(_fmt(v) for v in row.sigma),
            "1" if row.ok else "0"]
    return ",".join(vals) + "\n"


def _csv_lines(block: RowBlock) -> str:
    """``_csv_line`` of every row of a block, the same text."""
    import numpy as np

    nums = np.column_stack((block.t, block.state, block.sigma)).tolist()
    return "".join(",".join(map(repr, r)) + (",1\n" if ok else ",0\n")
                   for r, ok in zip(nums, block.ok.tolist(), strict=True))


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from krang_hw.app.config import KrangConfig
    from replay.bulk import read_chunks
    from replay.engine import CSV_COLUMNS, Replay
    from replay.logs import LogError, LogStats, daemon_log_info, read_log

    try:
        cfg = KrangConfig.load(args.config) if args.config else KrangConfig.default()
    except (OSError, ValueError, KeyError, TypeError) as e:
        print(f"krang replay: bad configuration {args.config}: {e}", file=sys.stderr)
        return 2
    stats = LogStats()
    # frame by frame when every update's innovation is written (--out); otherwise the
    # batched compiled loop, which gives the same estimates bit for bit
    batched = not args.out
    try:
        frames = read_chunks(args.log, stats) if batched else read_log(args.log, stats)
    except LogError as e:
        print(f"krang replay: {e}", file=sys.stderr)
        return 2
    info = daemon_log_info(args.log)
    replay_kw: dict[str, object] = {}
    start = args.start or "flying"
    if info is not None:
        # a daemon's log: its configuration, drive constants, start and frame order, so the
        # replay reproduces its /state bit for bit
        if not args.config and info.config_toml:
            cfg = KrangConfig.loads(info.config_toml, f"{args.log} (its configuration)")
        if info.constants:
            replay_kw["constants"] = info.drive_constants()
        replay_kw["begin_seq"] = info.begin_seq
        replay_kw["start_after_seq"] = info.start_after_seq
        start = args.start or info.start_mode or "flying"
        print(f"daemon log: its configuration and drive constants, estimator from frame "
              f"{info.begin_seq}, start '{start}'"
              + (f" (left the stand after frame {info.start_after_seq})"
                 if info.start_after_seq is not None else ""), file=sys.stderr)
    else:
        # a log from the robot's power-up: the constants its drives reported
        from krang_hw.protocol import Side
        from replay.startup_scan import logged_constants

        pc = cfg.protocol_config()
        nodes = {Side.LEFT: pc.left_node, Side.RIGHT: pc.right_node}
        try:
            found = logged_constants((lf.frame for lf in read_log(args.log)), nodes)
        except LogError as e:
            print(f"krang replay: {e}", file=sys.stderr)
            return 2
        if found:
            replay_kw["constants"] = found
    # the recording host's clock steps forward: a daemon log's record of them; without one
    # (no monotonic time beside the stamps) the DMU's counter tells a step from a silent bus
    from replay.bulk import clock_shifts_of

    try:
        replay_kw["clock_shifts"] = clock_shifts_of(args.log, info)
    except LogError as e:
        print(f"krang replay: {e}", file=sys.stderr)
        return 2
    # identification is opt-in: the configured timing with the online spread estimate is
    # what the daemon runs, and the latency fit moves the latencies by a few µs at most
    timing = args.timing or "config"
    if timing == "identify":
        from replay.timing import identify_timing, with_timing

        try:
            fit = identify_timing(read_log(args.log), cfg, args.identify_s)
        except LogError as e:
            print(f"krang replay: {e}", file=sys.stderr)
            return 2
        cfg = with_timing(cfg, fit)
        print(f"timing identified on the first {args.identify_s:g} s: drive latency "
              f"{fit.latency_s[0] * 1e3:.3f}/{fit.latency_s[1] * 1e3:.3f} ms, spread "
              f"{fit.sigma_s[0] * 1e6:.0f}/{fit.sigma_s[1] * 1e6:.0f} µs (left/right; "
              f"{fit.samples[0]}/{fit.samples[1]} updates while the wheels turn)",
              file=sys.stderr)
    if args.noise == "identify":
        cfg = _identify_noise(args, cfg)
        if cfg is None:
            return 2
    rep = Replay(cfg, start=start, **replay_kw)  # type: ignore[arg-type]
    t_wall = time.perf_counter()
    csv_fh: IO[str] | None = None
    mcap = None
    try:
        if args.csv:
            csv_fh = Path(args.csv).open("w", newline="")  # noqa: SIM115 (closed below)
            csv_fh.write(",".join(CSV_COLUMNS) + "\n")
        if args.out:
            from replay.mcap_out import ReplayMcap

            mcap = ReplayMcap(args.out, {"log": str(args.log), "config": cfg.to_toml()})
    except OSError as e:
        print(f"krang replay: cannot write output: {e}", file=sys.stderr)
        return 2
    bar = None
    if not args.quiet:
        from tqdm import tqdm

        bar = tqdm(unit=" s of log", file=sys.stderr, dynamic_ncols=True,
                   bar_format="{desc} {n:.1f}{unit} [{elapsed}, {rate_fmt}]")
        bar.set_description(Path(args.log).name)
    shown = [0.0]

    def progress(t: float) -> None:
        if bar is not None and t - shown[0] >= 0.5:
            bar.update(t - shown[0])
            shown[0] = t

    kept: list[tuple[float, ...]] = []

    def on_row(row: Row) -> None:
        if args.compare:
            kept.append((row.t, *row.state))
        if csv_fh is not None:
            csv_fh.write(_csv_line(row))
        if mcap is not None and rep.t0 is not None:
            t_abs = rep.t0 + row.t
            mcap.state(row, rep.t0)
            if mcap.health_due(t_abs):
                mcap.health(t_abs, {"t": t_abs, "sensors": rep.summary()["sensors"],
                                    "flags": rep.feed.ekf.health(rep.feed.ekf.t or 0.0)})

    if mcap is not None:
        out = mcap

        def on_update(sensor: str, t_abs: float, y: Any, s: Any, nis: float,
                      accepted: bool) -> None:
            out.innovation(t_abs, sensor, y.tolist(), s.tolist(), nis, accepted)

        rep.on_update = on_update
    def on_rows(block: RowBlock) -> None:
        if args.compare:
            kept.extend(map(tuple, np.column_stack((block.t, block.state)).tolist()))
        if csv_fh is not None:
            csv_fh.write(_csv_lines(block))

    try:
        if batched:
            rep.run_batched(frames, args.t_from, args.t_to, on_rows, progress)  # type: ignore[arg-type]
        else:
            rep.run(frames, args.t_from, args.t_to, on_row, progress)  # type: ignore[arg-type]
    except KeyboardInterrupt:
        print("\nkrang replay: interrupted; writing what was replayed", file=sys.stderr)
    finally:
        if bar is not None:
            bar.close()
        if csv_fh is not None:
            csv_fh.close()
        if mcap is not None:
            mcap.close()
    wall = time.perf_counter() - t_wall
    for w in stats.warnings:
        print(f"krang replay: warning: {w}", file=sys.stderr)
    if rep.t0 is None:
        print(f"krang replay: {args.log}: no CAN frames in it ({stats.bad_lines} lines that "
              "are not frames)", file=sys.stderr)
        return 2
    s = rep.summary()
    _print_summary(s, stats, wall)
    if rep.rows == 0:
        print("krang replay: no estimate: the log needs the DMU's frames (0x040/0x050) and "
              "both drives' position TPDOs (0x2E3, 0x2EA)", file=sys.stderr)
        return 1
    if args.report:
        from replay.report import write_report

        index = write_report(rep, Path(args.report), Path(args.log).name)
        print(f"report: {index}", file=sys.stderr)
    if args.compare:
        return _compare(args, kept, rep.t0)
    return 0


def _compare(args: argparse.Namespace, kept: list[tuple[float, ...]], t0: float) -> int:
    import numpy as np

    from replay.compare import STATES, compare, load_stream
    from replay.logs import LogError

    try:
        other = load_stream(args.compare, t0)
    except LogError as e:
        print(f"krang replay --compare: {e}", file=sys.stderr)
        return 2
    arr = np.array(kept)
    mine = {"t": arr[:, 0], **{k: arr[:, 1 + i] for i, k in enumerate(STATES)}}
    if args.report:
        png: Path | None = Path(args.report) / "compare.png"
    elif args.csv:
        png = Path(args.csv).with_name("compare.png")
    else:
        png = None
    rmse = compare(mine, other, png, ("replay", Path(args.compare).name))
    if not rmse:
        print(f"krang replay --compare: {args.compare} shares no time span or no state "
              "column with this replay (t is s from the log's first frame)", file=sys.stderr)
        return 1
    units = {"x": "m", "psi": "rad", "phi": "rad", "xdot": "m/s", "psidot": "rad/s",
             "phidot": "rad/s"}
    print("RMSE vs " + Path(args.compare).name + ": "
          + ", ".join(f"{k} {v:.4g} {units[k]}" for k, v in rmse.items()), file=sys.stderr)
    if png is not None:
        print(f"comparison plot: {png}", file=sys.stderr)
    return 0


def _print_summary(s: dict[str, object], stats: LogStats, wall: float) -> None:
    err = sys.stderr
    dur = float(s["duration_s"])  # type: ignore[arg-type]
    print(f"{stats.path}: {stats.format}, {stats.frames} frames over {dur:.2f} s", file=err)
    if stats.bad_lines or stats.error_frames or stats.not_classic:
        ex = "; ".join(stats.bad_examples)
        print(f"  skipped: {stats.bad_lines} lines that are not frames, "
              f"{stats.error_frames} error/remote frames, {stats.not_classic} 29-bit or "
              f"CAN FD frames{' (' + ex + ')' if ex else ''}", file=err)
    assumed = s["assumed_constants"]
    dc = s["drive_constants"]
    if assumed:
        print(f"  no start-up in the log for the {' and '.join(assumed)} drive"
              f"{'s' if len(assumed) > 1 else ''}: constants "
              f"from the configuration {dc[assumed[0]]}", file=err)  # type: ignore[index]
    for side in dc:  # type: ignore[union-attr]
        if side not in assumed:  # type: ignore[operator]
            print(f"  {side} drive: constants from the log's start-up "
                  f"{dc[side]}", file=err)  # type: ignore[index]
    print(f"  filter start: {s['start_kind']} at {s['started_at_s'] or 0.0:.3f} s; "
          f"{s['rows']} estimates; bus load {s['bus_load_percent']:.1f}% "
          f"(worst-case stuffing); torque noise at the end {s['torque_noise_scale']:.2f}× "
          "the configured variance (torque_noise_adapt_s)", file=err)
    feed = s["feed"]
    if feed["restarts"]:  # type: ignore[index]
        gaps = feed["gap_restarts"]  # type: ignore[index]
        print(f"  restarted in flight {feed['restarts']}×: {gaps} after a gap of more than "  # type: ignore[index]
              f"restart_after_gap_s without any measurement, "
              f"{feed['restarts'] - gaps} after diverging", file=err)  # type: ignore[index]
    if feed["encoder_jumps"]:  # type: ignore[index]
        print(f"  {feed['encoder_jumps']} jumps of a drive's position counter taken out "  # type: ignore[index]
              "(a drive that rebooted, or a corrupted frame)", file=err)
    for name, d in s["sensors"].items():  # type: ignore[union-attr]
        lo, hi = d["nis_band_95"]
        print(f"  {name:13s} {d['updates']:7d} updates, gated {d['gated']:5d} "
              f"({100 * d['gated_fraction']:5.2f}%), mean NIS {d['mean_nis']:6.2f} "
              f"(consistent: {lo:.2f}-{hi:.2f}, dof {d['dof']}), recoveries {d['recoveries']}",
              file=err)
    for c in s.get("clock_steps", []):  # type: ignore[union-attr]
        print(f"  the host's clock stepped {c['step_s'] * 1e3:+.1f} ms at {c['at_s']:.3f} s: "  # type: ignore[index]
              "later frames re-dated to go on from there (krang_hw.app.frame_clock)", file=err)
    ids = s["ids"]
    show = [k for k in ("0x040", "0x050", "0x2E3", "0x2EA", "0x2E2", "0x2E9") if k in ids]  # type: ignore[operator]
    rates = ", ".join(f"{k} {ids[k]['rate_hz']:.0f} Hz σΔt {ids[k]['jitter_s'] * 1e6:.0f} µs"  # type: ignore[index]
                      for k in show)
    print(f"  rates (the estimator's frame times): {rates}", file=err)
    fs = s["frame_schedule"]
    if fs["ids"]:  # type: ignore[index]
        line = ", ".join(f"{k} {1e6 * v['period_s']:.3f} µs, "
                         f"stamps σ {1e6 * v['stamp_jitter_s']:.1f} µs"
                         for k, v in fs["ids"].items())  # type: ignore[index]
        print(f"  sensor frames on their devices' schedules (krang_hw.app.frame_schedule): "
              f"{line}; {fs['outliers']} dated by their slot alone, "  # type: ignore[index]
              f"{fs['relocks']} fits started again", file=err)  # type: ignore[index]
    print(f"replayed {dur:.1f} s in {wall:.1f} s ({dur / max(wall, 1e-9):.1f}x real time)",
          file=err)


def _identify_noise(args: argparse.Namespace, cfg: KrangConfig) -> KrangConfig | None:
    """``--noise identify``: the search of replay/noise.py on the first --identify-s of the
    log, with a progress bar; prints what it found (an [estimator] table) and returns the
    configuration with it, or None after an error it printed."""
    from replay.logs import LogError, read_log
    from replay.noise import identify_noise, with_noise

    bar = None
    if not args.quiet:
        from tqdm import tqdm

        bar = tqdm(unit=" replays", file=sys.stderr, desc="noise", dynamic_ncols=True)

    def progress(n: int, total: int, _best: NoiseScore) -> None:
        if bar is not None:
            bar.total = total
            bar.update(n - bar.n)

    try:
        fit = identify_noise(lambda: read_log(args.log), cfg, args.identify_s,
                             progress=progress)
    except LogError as e:
        print(f"krang replay: {e}", file=sys.stderr)
        return None
    finally:
        if bar is not None:
            bar.close()

    def nis(score: NoiseScore) -> str:
        return " / ".join(f"{v:.3f}" for v in score.nis.values())

    print(f"noise identified on the first {args.identify_s:g} s ({fit.replays} replays): "
          f"log-likelihood {fit.score.loglik - fit.prior_score.loglik:+.0f} nats against "
          f"the configured; mean NIS {nis(fit.prior_score)} -> {nis(fit.score)} (gyro / "
          f"accel / encoders; outside their bands by {fit.prior_score.violation:.2f} -> "
          f"{fit.score.violation:.2f} half-widths)\n[estimator]", file=sys.stderr)
    for k, v in fit.values.items():
        was = fit.prior_values[k]
        note = "" if v == was else f"  # was {was:.6g}"
        print(f"{k} = {v:.6g}{note}", file=sys.stderr)
    return with_noise(cfg, fit.values)
