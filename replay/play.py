"""``krang play LOG --channel vcan0 [--speed 1.0] [--loop]``: put a log's frames onto a CAN
bus with their original timing (or ``speed`` times faster), as can-utils' canplayer does, so
a recorded drive can feed the daemon in a test. Every format ``krang replay`` reads.

The timing is a pure schedule (``schedule``: frames and the log clock in, send times out);
the bus loop around it sleeps until each frame's time and sends it. Frames the host sent in
a daemon log (``/can/tx``) are skipped with ``--rx-only``: the daemon under test sends its
own.

A step of the recording host's clock is no event of the bus: played as stamped, a step back
of 1 s would send a second of frames at once and a step forward would leave the bus silent
for the step. The schedule undoes them as the estimator does (``krang_hw.app.frame_clock``:
a step back from the stamps alone, a step forward from a daemon log's ``/estimator/clock``
or from the DMU's sample counter), unless ``--as-stamped``."""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Iterable, Iterator
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # the CLI imports this module for its parser: numpy only when playing
    from krang_hw.app.frame_clock import FrameClock
    from replay.logs import LogFrame

__all__ = ["add_parser", "play", "schedule"]


def schedule(frames: Iterable[LogFrame], speed: float = 1.0, rx_only: bool = False,
             clock: FrameClock | None = None,
             shifts: dict[int, float] | None = None) -> Iterator[tuple[float, LogFrame]]:
    """(seconds after the first frame at which to send, frame): the log's own spacing
    divided by ``speed``. A clock that runs backwards in the log (frames out of order)
    sends at once, never waits. With ``clock`` (a ``FrameClock``), the spacing of the
    frames' times on it: the recording host's steps back undone, and its steps forward in
    ``shifts`` (frame seq → s) too."""
    if not speed > 0:
        raise ValueError(f"speed must be > 0, got {speed}")
    t0 = None
    for lf in frames:
        t = lf.frame.timestamp
        if clock is not None:
            if shifts and lf.seq in shifts:
                clock.shift(shifts[lf.seq])
            t = clock.time(t, lf.frame.can_id)
        if rx_only and lf.tx:
            continue
        if t0 is None:
            t0 = t
        yield max(0.0, (t - t0) / speed), lf


def play(bus: object, frames: Iterable[LogFrame], speed: float = 1.0,
         rx_only: bool = False, clock=time.monotonic, sleep=time.sleep,
         frame_clock: FrameClock | None = None,
         shifts: dict[int, float] | None = None) -> dict[str, int]:
    """Send ``frames`` on the python-can ``bus`` on their schedule; returns counts.

    Each frame is stamped with the host-clock instant it was due (``time.time()`` at the
    start + its schedule), as devices keeping their schedule would have had it stamped: a bus
    that carries the sender's stamp (the socket pair of ``--sim`` and the tests) then hands
    the receiver the log's timing shifted, however late a loaded host let this loop send;
    SocketCAN stamps on arrival and ignores it. (Stamped when sent, a listening daemon in a
    test was 0.09-0.26° RMS in φ off the replay of the same log on a busy 2-core host.)"""
    import can

    from krang_hw.driver import to_message

    counts = {"sent": 0, "errors": 0, "late": 0}
    start, wall0 = clock(), time.time()
    for at, lf in schedule(frames, speed, rx_only, frame_clock, shifts):
        delay = start + at - clock()
        if delay > 0:
            sleep(delay)
        elif delay < -0.01:
            counts["late"] += 1
        try:
            bus.send(to_message(lf.frame, wall0 + at))  # type: ignore[attr-defined]
            counts["sent"] += 1
        except (can.CanError, OSError):
            counts["errors"] += 1
    return counts


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("play", help="put a log's frames onto a CAN bus with their timing",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("log", help="the log file (candump, .asc, .blf, .trc, .csv, MCAP; .gz)")
    p.add_argument("--channel", default="vcan0", help="CAN channel (default vcan0)")
    p.add_argument("--interface", default="socketcan", help="python-can interface")
    p.add_argument("--speed", type=float, default=1.0, help="time factor (2: twice as fast)")
    p.add_argument("--loop", action="store_true", help="play again and again until Ctrl-C")
    p.add_argument("--rx-only", action="store_true",
                   help="skip the frames the host sent (a daemon log's /can/tx)")
    p.add_argument("--as-stamped", action="store_true",
                   help="keep the recording host's clock steps (by default undone: a step "
                        "back is no burst on the bus, a step forward no silence)")
    p.set_defaults(func=_cmd_play)


def _cmd_play(args: argparse.Namespace) -> int:
    import can

    from krang_hw.app.frame_clock import FrameClock
    from replay.logs import LogError, LogStats, read_log

    try:
        read_log(args.log)  # fails before the bus opens when the file cannot be read
    except LogError as e:
        print(f"krang play: {e}", file=sys.stderr)
        return 2
    try:
        bus = can.Bus(interface=args.interface, channel=args.channel)
    except (OSError, can.CanError) as exc:
        print(f"krang play: cannot open {args.interface} '{args.channel}': {exc}. For a "
              "virtual bus: sudo ip link add dev vcan0 type vcan && sudo ip link set vcan0 up",
              file=sys.stderr)
        return 1
    own, shifts = _clock_steps(args.log) if not args.as_stamped else (frozenset(), {})
    total = {"sent": 0, "errors": 0, "late": 0}
    steps: list[tuple[float, float]] = []
    try:
        while True:
            stats = LogStats()
            fc = None if args.as_stamped else FrameClock(own)
            c = play(bus, read_log(args.log, stats), args.speed, args.rx_only,
                     frame_clock=fc, shifts=shifts)
            steps = [] if fc is None else fc.steps
            for k, v in c.items():
                total[k] += v
            if not args.loop:
                break
    except KeyboardInterrupt:
        pass
    finally:
        bus.shutdown()
    for _, step in steps:
        print(f"krang play: the recording host's clock stepped {step * 1e3:+.1f} ms: played "
              "without it (--as-stamped keeps it)", file=sys.stderr)
    print(f"krang play: {total['sent']} frames sent, {total['errors']} errors, "
          f"{total['late']} more than 10 ms late", file=sys.stderr)
    return 0 if total["errors"] == 0 else 1


def _clock_steps(log: str) -> tuple[frozenset[int], dict[int, float]]:
    """The host's own IDs (their stamps keep no time) and the recording host's steps forward
    (frame seq → s): a daemon log's own record of them, else the DMU's counter's."""
    from krang_hw.app.config import KrangConfig
    from krang_hw.protocol import KrangProtocol
    from replay.bulk import clock_shifts_of
    from replay.logs import daemon_log_info

    info = daemon_log_info(log)
    cfg = KrangConfig.loads(info.config_toml, log) if info is not None and info.config_toml \
        else KrangConfig.default()
    own = KrangProtocol(cfg.protocol_config()).own_ids
    return own, clock_shifts_of(log, info)
