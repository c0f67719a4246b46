"""The ``krang`` command line. Each subcommand lives in the module that owns its work and is
registered here; ``krang COMMAND --help`` explains each one."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence

__all__ = ["main"]

DESCRIPTION = """\
Krang's hardware interface and state estimator.

Krang balances on two wheels. This tool drives its CAN bus (two AMC wheel drives, a
Silicon Sensing DMU IMU), simulates it, and estimates its state (forward position x,
heading psi, body pitch phi and their rates) with an EKF on the Kane model.
Frames, signs and units: docs/conventions.md. Configuration: TOML, the reference robot by
default (`krang config` prints it).
"""


def _cmd_config(args: argparse.Namespace) -> int:
    from krang_hw.app.config import KrangConfig

    cfg = KrangConfig.load(args.file) if args.file else KrangConfig.default()
    sys.stdout.write(cfg.to_toml(docs=not args.bare))
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    from krang_hw.app.config import KrangConfig
    from krang_hw.app.daemon import DaemonOptions, run_daemon
    from krang_hw.frames import BusError

    cfg = KrangConfig.load(args.config) if args.config else KrangConfig.default()
    if args.channel:
        cfg.tables["bus"]["channel"] = args.channel
    if args.no_log:
        cfg.tables["log"]["enabled"] = False
    if args.listen and args.sim:
        print("krang run: --listen and --sim exclude each other (the simulator needs "
              "the daemon's commands)", file=sys.stderr)
        return 2
    opts = DaemonOptions(sim=args.sim, listen=args.listen, foxglove_port=args.foxglove,
                         duration_s=args.duration,
                         log_dir=args.log_dir,
                         zenoh=not args.no_zenoh, status_line=not args.quiet,
                         sim_kwargs={"pushes": tuple(args.sim_push)} if args.sim_push else {})
    try:
        return run_daemon(cfg, opts)
    except BusError as exc:
        print(f"krang run: {exc}", file=sys.stderr)
        return 1


def _cmd_demo(args: argparse.Namespace) -> int:
    if args.scenarios:
        from krang_hw.sim.demo import run_demo

        return run_demo(out_dir=args.out, duration_s=args.duration,
                        show_progress=not args.quiet, use_ekf=not args.truth)
    from krang_hw.app.demo import run_pipeline_demo

    return run_pipeline_demo(out_dir=args.out, duration_s=args.duration or 24.0,
                             quiet=args.quiet)


def _cmd_control(args: argparse.Namespace) -> int:
    from krang_hw.app.config import KrangConfig
    from krang_hw.app.controller import run_controller

    cfg = KrangConfig.load(args.config) if args.config else KrangConfig.default()
    return run_controller(cfg, args.course, args.duration, every=args.every)


def _parse_push(text: str) -> object:
    from krang_hw.sim.plant import Push

    try:
        t, dur, fx, *rest = (float(v) for v in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--sim-push wants T:DURATION:FX[:FY] (s, s, N), "
                                         f"got {text!r}") from None
    return Push(t, dur, (fx, rest[0] if rest else 0.0, 0.0))


def _cmd_sim(args: argparse.Namespace) -> int:
    import time

    import can

    from krang_hw.app.virtual_krang import VirtualKrang

    try:
        bus = can.Bus(interface=args.interface, channel=args.channel,
                      receive_own_messages=False)
    except (OSError, can.CanError) as exc:
        print(f"krang sim: cannot open {args.interface} channel '{args.channel}': {exc}. "
              "For a virtual bus: sudo ip link add dev vcan0 type vcan && sudo ip link set "
              "vcan0 up (or scripts/with-vcan -- krang sim ...)", file=sys.stderr)
        return 1
    from krang_hw.app.config import KrangConfig

    timing = (KrangConfig.loads("[sim]\nframe_timing = true\n").live_timing()
              if args.frame_timing else None)
    vk = VirtualKrang(bus, time_scale=args.time_scale, imu_rate_hz=args.imu_rate,
                      dmu_streaming=args.dmu_streaming, seed=args.seed, owns_bus=True,
                      frame_timing=timing)
    import signal

    def _stop(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, _stop)  # a service manager's stop is as good as Ctrl-C
    vk.start()
    # the ready line: printed once the devices answer (tests wait for it)
    print(f"virtual Krang on {args.interface}:{args.channel} (drives 0x20/0x21, DMU), "
          f"time scale {args.time_scale}; Ctrl-C stops", file=sys.stderr, flush=True)
    try:
        t_end = None if args.duration is None else time.monotonic() + args.duration
        while t_end is None or time.monotonic() < t_end:
            time.sleep(0.2)
    except KeyboardInterrupt:
        pass
    finally:
        vk.stop()
    print(f"stopped at t = {vk.t:.3f} s simulated; {vk.counters}", file=sys.stderr)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="krang", description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter)
    from krang_hw import __version__

    parser.add_argument("--version", action="version", version=f"krang-hw {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    commands: list[tuple[str, str, Callable[[argparse.ArgumentParser], None],
                         Callable[[argparse.Namespace], int]]] = []

    def add_config(p: argparse.ArgumentParser) -> None:
        p.add_argument("file", nargs="?", help="TOML file to check and print merged with "
                       "the defaults (default: print the defaults)")
        p.add_argument("--bare", action="store_true",
                       help="without the comment that gives each key's unit and meaning")

    def add_run(p: argparse.ArgumentParser) -> None:
        p.add_argument("--config", help="TOML configuration (default: the reference robot "
                       "on can0; `krang config` prints every key)")
        p.add_argument("--sim", action="store_true", help="the virtual Krang in this process "
                       "on python-can's virtual bus: no CAN hardware needed")
        p.add_argument("--channel", help="override [bus] channel (e.g. vcan0 with `krang "
                       "sim --channel vcan0` in another shell)")
        p.add_argument("--duration", type=float, default=None,
                       help="stop after this many seconds (default: until Ctrl-C/SIGTERM)")
        p.add_argument("--log-dir", default=None, help="override [log] dir for the MCAP logs")
        p.add_argument("--listen", action="store_true",
                       help="receive only: no start-up, nothing ever sent, torque commands "
                            "refused; the estimator starts in motion from the frames it "
                            "sees (beside another controller, or on a log from `krang play`)")
        p.add_argument("--foxglove", nargs="?", type=int, const=8765, default=None,
                       metavar="PORT", help="serve state, sensors and health live to the "
                       "Foxglove app over its WebSocket protocol (default port 8765; open "
                       "ws://localhost:PORT in Foxglove)")
        p.add_argument("--no-log", action="store_true", help="no MCAP log")
        p.add_argument("--no-zenoh", action="store_true", help="no zenoh session (log only)")
        p.add_argument("-q", "--quiet", action="store_true", help="no live status line")
        p.add_argument("--sim-push", type=_parse_push, action="append", metavar="T:DUR:FX[:FY]",
                       help="--sim: shove the robot at T s of plant time for DUR s with FX "
                       "(forward) and FY (sideways) N at 0.9 m up the body; repeatable")

    def add_control(p: argparse.ArgumentParser) -> None:
        p.add_argument("--config", help="TOML configuration ([zenoh] says how to reach the "
                       "daemon; [robot] and [drivetrain] give the LQR its model)")
        p.add_argument("--course", default="demo", help="set-point course: demo (about 20 s: "
                       "drive, curve, stop, spin) or stand")
        p.add_argument("--every", type=int, default=1, help="answer every n-th estimate "
                       "(1: each, at the IMU rate; 2: a 500 Hz controller)")
        p.add_argument("--duration", type=float, default=None,
                       help="stop after this many seconds (default: until Ctrl-C)")

    def add_demo(p: argparse.ArgumentParser) -> None:
        p.add_argument("--out", default="demo-out", help="directory for the log, plot and "
                       "CSV (default: demo-out)")
        p.add_argument("--scenarios", action="store_true", help="the in-process scenario "
                       "library (closed loop, no bus) instead of the real pipeline")
        p.add_argument("--duration", type=float, default=None,
                       help="seconds of the course (default 24), or of each scenario with "
                       "--scenarios (default: each scenario's own)")
        p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
        p.add_argument("--truth", action="store_true",
                       help="feed the controller the true state instead of the EKF's")

    commands.append(("run", "the on-robot daemon: drives and DMU up, EKF on every frame, "
                     "state/sensors/health on zenoh, torque commands from zenoh through the "
                     "torque path, everything to MCAP; Ctrl-C stops with zero current",
                     add_run, _cmd_run))
    commands.append(("config", "print the configuration (reference robot by default) with "
                     "each key's unit and meaning, or check a TOML file", add_config,
                     _cmd_config))
    commands.append(("demo", "the real pipeline: krang run --sim and the reference LQR as a "
                     "zenoh client drive a 20-s course; summary, MCAP log and plot "
                     "(--scenarios: the in-process scenario library)", add_demo, _cmd_demo))
    commands.append(("control", "the reference LQR as a zenoh client of krang run: state in, "
                     "torque commands out (what a user's controller does)", add_control,
                     _cmd_control))
    def add_sim(p: argparse.ArgumentParser) -> None:
        p.add_argument("--channel", default="vcan0", help="CAN channel (default: vcan0)")
        p.add_argument("--interface", default="socketcan",
                       help="python-can interface (default: socketcan)")
        p.add_argument("--time-scale", type=float, default=1.0,
                       help="wall seconds per simulated second (default 1: real time; "
                       "use 5-10 inside User-Mode Linux)")
        p.add_argument("--imu-rate", type=float, default=1000.0,
                       help="DMU samples per simulated second (default 1000)")
        p.add_argument("--dmu-streaming", action="store_true",
                       help="start with the DMU already streaming (tests listen-first)")
        p.add_argument("--duration", type=float, default=None,
                       help="stop after this many wall seconds (default: until Ctrl-C)")
        p.add_argument("--seed", type=int, default=0, help="sensor noise seed")
        p.add_argument("--frame-timing", action="store_true",
                       help="positions trail their frames as on a real bus (0.2-0.6 ms: ready "
                            "time, then queued by CAN-ID priority; the [sim] defaults)")

    commands.append(("sim", "run the virtual Krang (two AMC drives and the DMU on the real "
                     "protocol, the plant behind them) on a CAN bus", add_sim, _cmd_sim))
    for name, help_text, add_args, func in commands:
        p = sub.add_parser(name, help=help_text, description=help_text)
        add_args(p)
        p.set_defaults(func=func)
    from replay.cli import add_parser as add_replay  # light: imports only argparse and io
    from replay.play import add_parser as add_play

    add_replay(sub)
    add_play(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    try:
        return int(args.func(args))
    except (ValueError, FileNotFoundError) as exc:
        print(f"krang {args.command}: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
