"""``krang control``: the reference LQR as a separate zenoh client, as a user's own balancing
controller would be: it subscribes to ``<prefix>/state``, answers each estimate with a
``<prefix>/cmd/torque`` (seq, τ_L, τ_R N·m, its wall clock t), and sends ``<prefix>/cmd/start``
once ``<prefix>/health`` says the standing data are complete. The set points follow a
course (``COURSES``): forward speed and yaw rate over time from the first estimate.
"""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import orjson
import zenoh

from estimator.model import WipModel
from krang_hw.app.config import KrangConfig
from krang_hw.app.zenoh_link import zenoh_config
from krang_hw.sim.control import LqrController, Reference
from krang_hw.sim.scenarios import Profile

__all__ = ["COURSES", "ZenohController"]

# about 20 s: stand, drive 0.8 m/s, curve, stop, spin, stand (the demo shoves at 19 s of
# plant time). Gentle on purpose: the loop through two processes and zenoh has a few ms
# of delay, and this LQR is tuned for the in-process simulation (krang_hw.sim.control).
COURSES: dict[str, Profile] = {
    "demo": Profile(accel=((1.0, 2.4, 0.5), (9.0, 2.4, -0.5)),
                    yaw_rate=((4.0, 3.0, 0.4), (13.0, 3.0, 0.8))),
    "stand": Profile(),
}


class ZenohController:
    def __init__(self, config: KrangConfig, course: str = "demo",
                 session: zenoh.Session | None = None, every: int = 1) -> None:
        """``every``: answer every n-th estimate (1: each, at the IMU rate)."""
        if course not in COURSES:
            raise ValueError(f"unknown course {course!r}; known: {', '.join(COURSES)}")
        self.profile = COURSES[course]
        zt = config.tables["zenoh"]
        self.prefix = str(zt["prefix"]).strip("/")
        model = WipModel(config.robot())
        self.lqr = LqrController(model, config.drivetrain(),
                                 current_limit=float(config.tables["limits"]["max_current_a"]))
        self.session = session or zenoh.open(zenoh_config(zt))
        self._own_session = session is None
        self.pub = self.session.declare_publisher(f"{self.prefix}/cmd/torque",
                                                  express=True,
                                                  priority=zenoh.Priority.REAL_TIME)
        self.every = max(1, every)
        self.seq = 0
        self.t0: float | None = None
        self.t_prev: float | None = None
        self.x_ref = self.psi_ref = 0.0
        self.started = False
        self.counts = {"states": 0, "commands": 0, "bad_states": 0, "start_requests": 0}
        self._lock = threading.Lock()
        self._last_start_put = 0.0
        self._closed = False
        self._subs = [
            self.session.declare_subscriber(f"{self.prefix}/state", self._on_state),
            self.session.declare_subscriber(f"{self.prefix}/health", self._on_health)]

    def _on_health(self, sample: zenoh.Sample) -> None:
        try:
            h = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        est = h.get("estimator") or {}
        now = time.monotonic()
        if est.get("ready") and not est.get("initialized") and now - self._last_start_put > 0.5:
            self._last_start_put = now
            self.counts["start_requests"] += 1
            self.session.put(f"{self.prefix}/cmd/start", b"{}")

    def _on_state(self, sample: zenoh.Sample) -> None:
        if self._closed:
            return
        with self._lock:
            self.counts["states"] += 1
            if self.counts["states"] % self.every:
                return  # not this one's turn: not even parsed
        try:
            s = orjson.loads(sample.payload.to_bytes())
            state = np.array([s["x"], s["psi"], s["phi"], s["xdot"], s["psidot"],
                              s["phidot"]], dtype=float)
            t = float(s["t"])
        except (ValueError, KeyError, TypeError):
            self.counts["bad_states"] += 1
            return
        with self._lock:
            if self.t0 is None:
                self.t0 = self.t_prev = t
            tc = t - self.t0
            v, r, a, j, sn = self.profile(tc)
            dt = max(0.0, t - (self.t_prev if self.t_prev is not None else t))
            self.t_prev = t
            self.x_ref += v * dt
            self.psi_ref += r * dt
            ref = Reference(v=v, yaw_rate=r, accel=a, jerk=j, snap=sn, x=self.x_ref,
                            psi=self.psi_ref)
            i = self.lqr.currents(state, ref)
            tau = i * self.lqr.torque_per_amp
            self.seq += 1
            msg = {"seq": self.seq, "tau_l": float(tau[0]), "tau_r": float(tau[1]),
                   "t": time.time(), "state_t": t}
        self.pub.put(orjson.dumps(msg))
        self.counts["commands"] += 1

    def close(self, timeout_s: float = 2.0) -> bool:
        from krang_hw.app.zenoh_link import close_within

        self._closed = True
        return close_within(self.session if self._own_session else None,
                            [*self._subs, self.pub], timeout_s)


def run_controller(config: KrangConfig, course: str, duration_s: float | None,
                   every: int = 1) -> int:
    import signal
    import sys

    from krang_hw.app.realtime import GcControl

    ctl = ZenohController(config, course, every=every)
    gcc = GcControl().engage().run_in_background()
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    print(f"krang control: reference LQR on {ctl.prefix}/state → {ctl.prefix}/cmd/torque, "
          f"course '{course}'", file=sys.stderr, flush=True)
    try:
        stop.wait(duration_s)
    except KeyboardInterrupt:
        pass
    finally:
        ctl.close()
        gcc.release()
    print(f"krang control: {ctl.counts}", file=sys.stderr)
    return 0

