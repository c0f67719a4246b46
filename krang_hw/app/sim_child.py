"""The virtual Krang in a child process of ``krang run --sim``, on one end of a
``PairBus`` socket pair (its file descriptor passed by the daemon).

    python -m krang_hw.app.sim_child --fd 5 --config run.toml [--pushes JSON] [--on-stand]

Besides the CAN frames it sends its plant's true state after every step (record ``T``:
f64 host clock, f64 plant time, 6 × f64 (x, ψ, φ, ẋ, ψ̇, φ̇)) and leaves its stand on
record ``R``. It exits when the daemon closes its end."""

from __future__ import annotations

import argparse
import contextlib
import json
import socket
import struct
import sys
import time

import numpy as np

TRUTH = struct.Struct("<cdd6d")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--fd", type=int, required=True)
    ap.add_argument("--config", required=True, help="the daemon's configuration (TOML)")
    ap.add_argument("--pushes", default="[]", help="JSON list of [t, duration, fx, fy, fz]")
    ap.add_argument("--on-stand", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    from krang_hw.app.config import KrangConfig
    from krang_hw.app.virtual_krang import VirtualKrang
    from krang_hw.pair_bus import PairBus
    from krang_hw.sim.plant import Push

    cfg = KrangConfig.load(args.config)
    pushes = tuple(Push(p[0], p[1], (p[2], p[3], p[4])) for p in json.loads(args.pushes))
    holder: dict[str, VirtualKrang] = {}

    def on_record(rec: bytes) -> None:
        if rec[:1] == b"R" and "vk" in holder:
            holder["vk"].on_stand = False

    bus = PairBus(socket.socket(fileno=args.fd), "sim", on_record=on_record)
    vk = VirtualKrang(bus, robot=cfg.robot(), drivetrain=cfg.drivetrain(), imu=cfg.imu(),
                      imu_rate_hz=float(cfg.tables["imu"]["rate_hz"]), pushes=pushes,
                      left_node=int(cfg.tables["drives"]["left_node_id"]),
                      right_node=int(cfg.tables["drives"]["right_node_id"]), seed=args.seed,
                      frame_timing=cfg.live_timing())
    holder["vk"] = vk
    vk.on_stand = args.on_stand

    def on_step(t: float, s: np.ndarray) -> None:
        with contextlib.suppress(Exception):  # the daemon is gone: the main loop ends
            # on the frames' clock: the instant the step was due (VirtualKrang._sim_loop)
            bus.send_record(TRUTH.pack(b"T", vk.step_stamp or time.time(), t, *s.tolist()))

    vk.on_step = on_step
    from krang_hw.app.realtime import GcControl

    gcc = GcControl().engage().run_in_background()
    vk.start()
    try:
        while not bus.closed_by_peer:
            time.sleep(0.1)
    except KeyboardInterrupt:
        pass
    finally:
        vk.stop()
        gcc.release()
    return 0


if __name__ == "__main__":
    sys.exit(main())
