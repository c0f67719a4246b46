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
    from krang_hw.config import KrangConfig

    cfg = KrangConfig.load(args.file) if args.file else KrangConfig.default()
    sys.stdout.write(cfg.to_toml())
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from estimator.demo import run_demo

    return run_demo(out_dir=args.out, duration_s=args.duration, show_progress=not args.quiet)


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

    def add_demo(p: argparse.ArgumentParser) -> None:
        p.add_argument("--out", default="demo-out", help="directory for the plot and CSV "
                       "(default: demo-out)")
        p.add_argument("--duration", type=float, default=None,
                       help="seconds of each scenario (default: each scenario's own)")
        p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")

    commands.append(("config", "print the configuration (reference robot by default), or "
                     "check a TOML file", add_config, _cmd_config))
    commands.append(("demo", "closed-loop simulation of the reference robot: the scenario "
                     "library under the reference LQR, with a summary and plots",
                     add_demo, _cmd_demo))
    for name, help_text, add_args, func in commands:
        p = sub.add_parser(name, help=help_text, description=help_text)
        add_args(p)
        p.set_defaults(func=func)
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
