"""``krang run``: the program the robot runs. CAN → EKF → zenoh, torque commands from zenoh
through the torque path, everything to MCAP.

Threads: the driver's I/O thread reads the bus and runs the protocol's timers; every frame
it receives, and every frame anyone sends, goes through ``Pipeline.frame`` under one lock,
which gives each frame its place (``seq``) in one order: the MCAP log records that order
and the estimator runs in it, so a replay of the log reproduces the published estimates bit
for bit. Commands from zenoh wait in its ring channels until the I/O thread takes them
between frames (``ZenohLink.poll``), so torque reaches the bus from that one thread; the
MCAP writer has its own thread behind a bounded queue; the main thread publishes health and
waits for a signal.

Stop (SIGINT, SIGTERM, ``--duration``, or a fatal error), each step bounded in time: zero
current and the Shutdown controlword → the MCAP log finished → the zenoh session closed.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any

import can

from krang_hw.amc_codec import Pdo
from krang_hw.app import feed_kernel as fk
from krang_hw.app import frame_kernel as frk
from krang_hw.app import messages
from krang_hw.app.commands import CommandGate, Rejection
from krang_hw.app.config import KrangConfig
from krang_hw.app.estimation import FrameEstimator
from krang_hw.app.frame_clock import StepDetector
from krang_hw.app.health import BusMonitor, CpuMonitor, Latency
from krang_hw.app.mcap_log import IDLE_WAIT_S, McapLog
from krang_hw.app.realtime import GcControl, PauseSignal
from krang_hw.driver import KrangDriver
from krang_hw.frames import Frame, StartupError
from krang_hw.imu_stream import ImuSample
from krang_hw.listener import BusListener
from krang_hw.protocol import Side, WheelFeedback
from krang_hw.startup import DriveConstants

__all__ = ["Daemon", "DaemonOptions", "run_daemon"]

_PDO_QUANTITY = {Pdo.POSITION: "position", Pdo.VELOCITY: "velocity", Pdo.CURRENT: "current",
                 Pdo.STATUSWORD: "statusword"}
_ROUTE_QUANTITY = {frk.R_POSITION: "position", frk.R_VELOCITY: "velocity",
                   frk.R_CURRENT: "current", frk.R_STATUSWORD: "statusword"}
_SIDE_NAMES = (Side.LEFT.value, Side.RIGHT.value)  # frame_kernel's side index
# while frames come without a pause (a backlog), zenoh's commands are taken this often
COMMAND_POLL_S = 5e-4
# krang/health's estimator flags while no filter runs (not started, or restarting after a
# divergence): the keys of KrangEkf.health, never ok
_NO_FILTER_FLAGS: dict[str, Any] = {"stale": [], "gated_often": [], "diverging": False,
                                    "recovering": False, "push_alarm": False,
                                    "slipping": False, "torque_noise_scale": 1.0, "ok": False,
                                    "running": False, "restarting": False}


@dataclass
class DaemonOptions:
    sim: bool = False  # the virtual Krang in a child process, on a socket-pair bus
    listen: bool = False  # receive only: no start-up, nothing sent, commands refused
    bus: Any = None  # with listen: an open python-can bus to listen on instead of [bus]'s
    foxglove_port: int | None = None  # serve the live channels to Foxglove on this port
    duration_s: float | None = None  # wall seconds, None: until a signal
    log_dir: str | None = None  # overrides [log] dir
    zenoh: bool = True
    status_line: bool = False  # a live line on stderr (rate, φ, health)
    sim_release_on_start: bool = True  # --sim: the plant leaves its stand with the EKF
    on_state: Callable[[dict[str, Any]], None] | None = None  # in-process subscribers
    sim_kwargs: dict[str, Any] = field(default_factory=dict)


class Pipeline:
    """Frames in one order → MCAP, bus statistics, estimator → zenoh. Thread-safe."""

    def __init__(self, config: KrangConfig, log: McapLog | None,
                 publish: Callable[..., None] | None,
                 sensors_every: int = 1) -> None:
        self.config = config
        self.log = log
        self.publish = publish
        self.sensors_every = max(1, sensors_every)
        self.lock = threading.Lock()
        self.seq = 0
        self.est: FrameEstimator | None = None
        self.bus = BusMonitor(float(config.tables["bus"]["bitrate"]))
        self.latency = Latency()  # frame's kernel stamp (its arrival at the host) → state out
        self.processing = Latency()  # frame's reception here → state out
        # where a bus's frame stamps are not their arrival (the virtual Krang's socket pair:
        # when the step was due): the arrival of the frame just read, and the latency from
        # the stamp apart (it adds the simulator's lag)
        self.arrival: Callable[[], float] | None = None
        self.stamp_latency = Latency()
        self.start_requested = False
        self.on_state: Callable[[dict[str, Any]], None] | None = None
        self.on_start: Callable[[], None] | None = None
        self.truth: Callable[[], tuple[float, Any]] | None = None  # --sim: (t_sim, state)
        self.counts = {"states": 0, "wheel_msgs": 0, "imu_msgs": 0, "frames": 0,
                       "estimator_errors": 0}
        self._n_wheel = self._n_imu = 0
        self.last_state: dict[str, Any] | None = None
        # the wall clock's steps forward, told by the monotonic clock (frame_clock); a step
        # back the estimator's clock sees in the stamps themselves
        self.wall_steps = StepDetector()
        self.monotonic: Callable[[], float] = time.monotonic  # (a test's own clock)

    def begin(self, constants: dict[Side, Any], start: str) -> None:
        """The drives are up: estimate from the next frame on. Built outside the lock: the
        frames keep flowing meanwhile."""
        est = FrameEstimator(self.config, start=start, constants=constants)
        with self.lock:
            self.est = est
            if self.log is not None:
                self.log.add_metadata("estimator", {
                    "begin_seq": str(self.seq), "start": start,
                    "constants": json.dumps({s.value: {"k_p": c.k_p, "k_s": c.k_s,
                                                       "k_i": c.k_i}
                                             for s, c in constants.items()})})

    def frame(self, f: Frame, direction: str) -> None:
        """From the driver (any thread): one frame received ("rx") or sent ("tx")."""
        arrived = time.time()
        with self.lock:
            seq = self.seq
            self.seq += 1
            self.counts["frames"] += 1
            self.bus.frame(f.can_id, len(f.data))
            if self.log is not None:
                self.log.write(f"can/{direction}", int(f.timestamp * 1e9),
                               messages.encode_can_frame(f.timestamp, f.can_id, f.data, seq))
            step = self.wall_steps.check(f.timestamp, self.monotonic())
            est = self.est
            if est is None:
                return
            if step:  # before this frame: logged, so that replay shifts at the same one
                est.clock.shift(step)
                if self.log is not None:
                    self.log.write("estimator/clock", int(f.timestamp * 1e9), {
                        "stamp_ns": time.time_ns(), "seq": seq, "step_s": step})
            try:
                self._estimate(est, f, seq, arrived)
            except Exception:  # never let the estimator take the CAN path down
                self.counts["estimator_errors"] += 1

    def _estimate(self, est: FrameEstimator, f: Frame, seq: int, arrived: float) -> None:
        r = est.frame_code(f)
        if r >= 0:  # compiled: the event's values in est.values, no event object made
            # the sensors dated on the estimator's clock, as the events' are (the stamp, but
            # after a step of the host's clock, frame_clock); the latency from the stamp
            route, v, t = est.route, est.values, est.t
            if route >= frk.R_DMU:
                self._imu(t, int(v[6]), (float(v[0]), float(v[1]), float(v[2])),
                          (float(v[3]), float(v[4]), float(v[5])))
                if r % 4 == fk.UPDATED:
                    self._state(est, f.timestamp, arrived)
            elif route % 8 != frk.R_COMMAND:
                kind = route % 8
                self._wheel(t, _SIDE_NAMES[route // 8], _ROUTE_QUANTITY[kind],
                            None if kind == frk.R_STATUSWORD else float(v[0]), int(v[1]))
        elif r == -1:
            step = est.step
            for ev in step.events:
                if isinstance(ev, WheelFeedback):
                    self._wheel(ev.t, ev.side.value, _PDO_QUANTITY[ev.pdo], ev.value,
                                ev.statusword)
                elif isinstance(ev, ImuSample):
                    self._imu(ev.t, ev.seq, ev.gyro, ev.accel)
            if step.imu_update:
                self._state(est, f.timestamp, arrived)
        if self.start_requested and not est.feed.initialized and est.feed.ready:
            e = est.start()
            if e is not None:
                self.start_requested = False
                if self.log is not None:
                    self.log.write("cmd/start", int(f.timestamp * 1e9), {
                        "stamp_ns": time.time_ns(), "t": e.t, "after_seq": seq,
                        "kind": "standing"})
                if self.on_start is not None:
                    self.on_start()

    def _wheel(self, t: float, side: str, quantity: str, value: float | None,
               statusword: int) -> None:
        self._n_wheel += 1
        data = messages.encode_wheel(t, side, quantity, value, statusword)
        self._sensor("sensors/wheels", t, data, self._n_wheel)
        self.counts["wheel_msgs"] += 1

    def _imu(self, t: float, seq: int, gyro: tuple[float, float, float],
             accel: tuple[float, float, float]) -> None:
        self._n_imu += 1
        data = messages.encode_imu(t, seq, gyro, accel)
        self._sensor("sensors/imu", t, data, self._n_imu)
        self.counts["imu_msgs"] += 1

    def _sensor(self, topic: str, t: float, data: bytes, n: int) -> None:
        if self.log is not None:
            self.log.write(topic, int(t * 1e9), data)
        if self.publish is not None and n % self.sensors_every == 0:
            self.publish(topic, data)

    def _state(self, est: FrameEstimator, frame_t: float, arrived: float) -> None:
        msg = est.state_message(time.time_ns())
        if msg is None:
            return
        data = messages.encode_state(msg)
        # a state comes of a received DMU frame, the one just read: its arrival, read only
        # for the frames that make a state
        kernel_t = frame_t if self.arrival is None else self.arrival()
        if self.publish is not None:
            self.publish("state", data, kernel_t)  # latency measured when it is out
        else:
            self.latency.add(time.time() - kernel_t)
        now = time.time()
        self.processing.add(now - arrived)
        if self.arrival is not None:
            self.stamp_latency.add(now - frame_t)
        if self.log is not None:
            self.log.write("state", int(msg["t"] * 1e9), data)
        self.counts["states"] += 1
        self.last_state = msg
        if self.truth is not None:
            t_sim, s = self.truth()
            tr = {"t": time.time(), "t_sim": t_sim,
                  **dict(zip(messages.STATE_FIELDS, s, strict=True))}
            data = messages.encode(tr)
            if self.log is not None:
                self.log.write("sim/truth", time.time_ns(), data)
        if self.on_state is not None:
            self.on_state(msg)


def _versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for pkg in ("krang-hw", "python-can", "numpy", "numba", "filterpy", "mcap",
                "eclipse-zenoh", "scipy"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = "not installed"
    out["python"] = sys.version.split()[0]
    return out


def _git_revision() -> dict[str, str]:
    root = Path(__file__).resolve().parents[2]
    try:
        rev = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True,
                             text=True, timeout=2).stdout.strip()
        # --no-optional-locks: a status killed at its timeout (a slow disk, a HIL guest's
        # 9p root) must not leave .git/index.lock behind in the user's checkout
        dirty = subprocess.run(["git", "--no-optional-locks", "-C", str(root), "status",
                                "--porcelain"], capture_output=True, text=True,
                               timeout=2).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        rev, dirty = "", ""
    return {"revision": rev or "unknown (not a git checkout)", "dirty": str(bool(dirty))}


class Daemon:
    def __init__(self, config: KrangConfig, options: DaemonOptions | None = None) -> None:
        self.config = config
        self.opt = options or DaemonOptions()
        self.stop_requested = threading.Event()
        self.exit_reason = ""
        self.health_errors = 0  # health reports that raised (the main loop runs on)
        self.gate = CommandGate(reject_above_nm=float(config.tables["commands"]
                                                      ["reject_above_nm"]),
                                max_age_s=float(config.tables["commands"]["max_age_s"]))
        self.rejections: deque[str] = deque(maxlen=5)  # the last few, for health
        self.driver: KrangDriver | None = None
        self.listener: BusListener | None = None
        self.sim: Any = None
        self.log: McapLog | None = None
        self.link: Any = None
        self.live: Any = None  # FoxgloveLive with --foxglove
        self.pipe: Pipeline | None = None
        self.started_at = time.monotonic()
        self.budget_percent = 0.0  # the configured bus load, checked at open
        self.shutdown_times: dict[str, float] = {}
        self._prev_handlers: dict[int, Any] = {}
        self.gc = GcControl()
        self._io_idle = PauseSignal()  # the CAN I/O thread just found its socket empty
        self._next_command_poll = 0.0  # monotonic s (_poll_commands)
        self.cpu = CpuMonitor()
        self._sim_bus: Any = None
        self._sim_cfg: Path | None = None
        self._truth: list[Any] | None = None

    # --- set-up ---
    def _check_budget(self) -> str:
        b = self.config.bus_budget()
        self.budget_percent = b.percent
        if b.verdict == "refuse":
            raise ValueError(f"{b.describe()}: more than the bus carries. Send fewer TPDOs "
                             "([drives] tpdo_mask = 10: position and current), a longer "
                             "[drives] tpdo_period_ms, or a lower [imu] rate_hz / "
                             "[commands] rate_hz")
        if b.verdict == "warn":
            print(f"krang run: warning: {b.describe()}: above 90%, frames will queue behind "
                  "each other and trail their samples", file=sys.stderr)
        return b.describe()

    def _open_bus(self) -> can.BusABC:
        if not self.opt.sim:
            return self.config.open_bus()
        return self._start_sim()

    def _start_sim(self) -> can.BusABC:
        """The virtual Krang in a child process on a socket-pair bus (``pair_bus``): in this
        process it would share the GIL with the CAN path, and together they need more than
        a core."""
        import socket
        import tempfile

        from krang_hw.app.sim_child import TRUTH
        from krang_hw.pair_bus import PairBus

        ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        # the pair keeps the kernel's default buffer (278 frames, 40 ms of Krang's traffic):
        # a daemon further behind loses frames, which bounds how old its states get. With
        # 4 MiB, as a SocketCAN bus gets, a make demo daemon at 98% of a slow host's core
        # fell 124 ms behind (p99) and the controller let the robot fall; with the default
        # it lost 63 drive and 176 DMU frame gaps and balanced (φ RMSE 0.006°)
        with tempfile.NamedTemporaryFile("w", suffix=".toml", prefix="krang-sim-",
                                         delete=False) as cfg_file:
            cfg_file.write(self.config.to_toml(docs=False))
        self._sim_cfg = Path(cfg_file.name)
        pushes = [[p.t_start, p.duration, *p.force_0]
                  for p in self.opt.sim_kwargs.get("pushes", ())]
        cmd = [sys.executable, "-m", "krang_hw.app.sim_child", "--fd", str(theirs.fileno()),
               "--config", cfg_file.name, "--pushes", json.dumps(pushes)]
        if self.config.tables["daemon"]["start"] == "stand":
            cmd.append("--on-stand")
        self.sim = subprocess.Popen(cmd, pass_fds=[theirs.fileno()])
        theirs.close()
        truth: list[Any] = [0.0, [0.0] * 6]  # the newest record's (plant time s, 6 states)
        self._truth = truth

        def on_record(rec: bytes) -> None:  # 1,000 a second, on the CAN I/O thread
            if rec[:1] == b"T" and len(rec) == TRUTH.size:
                r = TRUTH.unpack(rec)
                truth[0], truth[1] = r[2], r[3:]

        bus = PairBus(ours, "krang-sim", on_record=on_record)
        self._sim_bus = bus
        if self.pipe is not None:
            self.pipe.truth = lambda: (truth[0], truth[1])
            self.pipe.arrival = lambda: bus.arrival
        return bus

    def _open_log(self, budget: str) -> McapLog | None:
        lt = self.config.tables["log"]
        if not lt["enabled"]:
            return None
        meta = {"config": {"toml": self.config.to_toml(docs=False)},
                "versions": _versions(), "git": _git_revision(),
                "run": {"sim": str(self.opt.sim), "host": os.uname().nodename,
                        "pid": str(os.getpid()), "bus_budget": budget,
                        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")}}
        return McapLog(self.opt.log_dir or lt["dir"], meta, flush_s=float(lt["flush_s"]),
                       rotate_bytes=float(lt["rotate_mb"]) * 1e6,
                       rotate_s=float(lt["rotate_s"]), queue_size=int(lt["queue"])).start()

    # --- commands (zenoh threads) ---
    def on_command(self, name: str, payload: bytes) -> None:
        try:
            self._on_command(name, payload)
        except Exception as exc:  # a command must never kill zenoh's thread or the daemon
            self._reject(f"internal error: {type(exc).__name__}: {exc}")

    def _reject(self, reason: str) -> None:
        self.rejections.append(reason)

    def _on_command(self, name: str, payload: bytes) -> None:
        now_ns = time.time_ns()
        if name == "cmd/torque" and self.opt.listen:
            self.gate.counts["listen_only"] = self.gate.counts.get("listen_only", 0) + 1
            self._reject("listen-only: this daemon sends nothing on the bus")
            if self.log is not None:
                self.log.write("cmd/torque", now_ns, {
                    "stamp_ns": now_ns, "seq": None, "tau_l": None, "tau_r": None,
                    "accepted": False, "reason": "listen_only: this daemon sends nothing"})
            return
        if name == "cmd/torque":
            r = self.gate.check(payload, now_ns / 1e9)
            if isinstance(r, Rejection):
                self._reject(r.reason)
                rec = {"stamp_ns": now_ns, "seq": r.seq, "tau_l": r.tau[0], "tau_r": r.tau[1],
                       "accepted": False, "reason": f"{r.kind}: {r.reason}"}
                if self.log is not None:
                    self.log.write("cmd/torque", now_ns, rec)
                if r.kind == "non_finite" and self.driver is not None:
                    # a controller that produces NaN is broken: the torque path zeroes the
                    # motors at once (its NaN policy); the NaN itself never reaches the bus
                    self.driver.command(math.nan, math.nan)
                return
            if self.log is not None:
                self.log.write("cmd/torque", now_ns, {
                    "stamp_ns": now_ns, "seq": r.seq, "tau_l": r.tau_l, "tau_r": r.tau_r,
                    "accepted": True, "reason": "",
                    "age_s": None if r.t is None else now_ns / 1e9 - r.t})
            if self.driver is not None:
                self.driver.command(r.tau_l, r.tau_r)
            if self.config.tables["daemon"]["start_on_first_torque"] and self.pipe is not None:
                self.pipe.start_requested = True
        elif name == "cmd/reset":
            if self.log is not None:
                self.log.write("cmd/reset", now_ns, {"stamp_ns": now_ns})
            if self.driver is not None:
                self.driver.reset_faults()
        elif name == "cmd/start" and self.pipe is not None:
            self.pipe.start_requested = True

    # --- health (main thread) ---
    def health(self) -> dict[str, Any]:
        assert self.pipe is not None
        pipe, drv = self.pipe, self.driver
        now = time.monotonic()
        bus = pipe.bus.snapshot(now)
        h: dict[str, Any] = {"t": time.time(), "uptime_s": now - self.started_at,
                             "bus": bus, "bus_budget_percent": self.budget_percent}
        ok = True
        silent_sensors: list[str] = []  # by the driver's liveness checks
        if drv is not None:
            st = drv.status()  # one moment: the latch and the drives' states agree
            drives = {}
            for side in Side:
                w = st.wheels[side]
                drives[side.value] = {"state": w.state, "statusword": w.statusword,
                                      "age_s": w.age_s, "lost": st.lost[side]}
                ok &= w.state == "operation enabled" and not st.lost[side]
            h.update({"drives": drives, "protocol": st.counters, "imu": st.imu,
                      "link": {"down": drv.link.down, "error": drv.link.error},
                      "io_scheduler": drv.rt_status,
                      "torque": {"tripped": st.tripped, "latched": st.latched,
                                 "latched_by": st.latched_by}})
            ok &= st.imu == "streaming" and not drv.link.down
            if st.imu == "stalled":
                silent_sensors += ["accel", "gyro"]
            if any(st.lost.values()):
                silent_sensors += ["encoders"]
        if self.listener is not None:
            lc = self.listener.counts
            h["listen"] = {**lc, "down": self.listener.link.down,
                           "error": self.listener.link.error}
            ok &= not self.listener.link.down
        est = pipe.est
        if est is not None:
            ekf = est.feed.ekf
            # read once: the I/O thread sets it to None when the filter restarts (a
            # divergence), between any two lines here
            ekf_t = ekf.t
            if ekf_t is None:
                # not started, or restarting after a divergence: the same keys, never ok;
                # what the driver knows of the sensors says which are silent
                eh = {**_NO_FILTER_FLAGS, "stale": silent_sensors,
                      "restarting": est.feed.restarting}
            else:
                eh = {**ekf.health(ekf_t), "running": True, "restarting": False}
                # a stalled IMU: silent sensors are stale by the host's clock, not the EKF's
                silent = time.time() - ekf_t
                if silent > ekf.tuning.stale_s:
                    eh["stale"] = sorted(set(eh.get("stale", [])) | {"gyro", "accel"})
                    eh["ok"] = False
            initialized = est.feed.initialized
            # ``ready`` looks at the standing window (0.3 ms): only while it matters
            h["estimator"] = {"initialized": initialized,
                              "ready": initialized or est.feed.ready,
                              "start_kind": est.feed.start_kind, "flags": eh,
                              "sensors": ekf.sensor_counts, "recoveries": dict(ekf.recoveries),
                              # each sensor's NIS over about the last 10 s, with its band
                              "nis": ekf.nis_running(),
                              "feed": dict(est.feed.counts),
                              "late_dropped": ekf.counts["late_dropped"],
                              # the host's clock stepped, back or forward: frames re-dated
                              # (frame_clock)
                              "clock_steps": len(est.clock.steps),
                              "last_clock_step_s": (est.clock.steps[-1][1]
                                                    if est.clock.steps else None),
                              # the sensors' frames on their devices' schedules
                              # (frame_schedule): the stamps' jitter it takes out
                              "frame_schedule": est.clock.schedule.report()}
            if initialized or est.feed.restarting:
                ok &= bool(eh["ok"])
        h["commands"] = {**self.gate.counts, "last_rejections": list(self.rejections)}
        h["pipeline"] = {**pipe.counts, "health_errors": self.health_errors}
        h["gc"] = self.gc.stats()
        h["cpu"] = self.cpu.snapshot()
        h["latency_s"] = pipe.latency.percentiles()
        h["processing_s"] = pipe.processing.percentiles()
        if pipe.arrival is not None:
            h["stamp_latency_s"] = pipe.stamp_latency.percentiles()
        if self.log is not None:
            st = self.log.status()
            h["log"] = st
            ok &= st["error"] is None
        if self.link is not None:
            h["zenoh"] = dict(self.link.counts)
        if self.sim is not None:
            h["sim"] = {"t": self._truth[0] if self._truth else None,
                        "running": self.sim.poll() is None}
        h["ok"] = bool(ok)
        if self.live is not None:
            h["foxglove"] = dict(self.live.counts)
        data = messages.encode(h)
        if self.link is not None:
            self.link.put("health", data)
        if self.live is not None:
            self.live.put("health", data)
        if self.log is not None:
            self.log.write("health", time.time_ns(), data)
        return h

    # --- run ---
    def _on_signal(self, signum: int, frame: FrameType | None) -> None:
        if self.stop_requested.is_set():  # a second signal: stop the motors now
            if self.driver is not None:
                self.driver.close()
            raise SystemExit(128 + signum)
        self.exit_reason = signal.Signals(signum).name
        self.stop_requested.set()

    def install_signal_handlers(self) -> None:
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._prev_handlers[sig] = signal.signal(sig, self._on_signal)

    def open(self) -> None:
        """Bus, log, zenoh, drives and DMU; raises ValueError / StartupError / BusError."""
        cfg = self.config
        budget = self._check_budget()
        self.log = self._open_log(budget)
        zt = cfg.tables["zenoh"]
        publish = None
        if self.opt.zenoh:
            from krang_hw.app.zenoh_link import ZenohLink

            # commands taken by the CAN I/O thread between frames (ZenohLink.poll); a
            # listener has no I/O loop of ours to poll from, and sends nothing anyway
            self.link = ZenohLink(zt, self.on_command, poll_commands=not self.opt.listen)
            publish = self.link.put
        if self.opt.foxglove_port is not None:
            from krang_hw.app.foxglove_live import FoxgloveLive

            live = self.live = FoxgloveLive(port=self.opt.foxglove_port)
            zput = publish

            def publish(name: str, payload: bytes, frame_t: float | None = None) -> None:
                live.put(name, payload)
                if zput is not None:
                    zput(name, payload, frame_t)

        self.pipe = Pipeline(cfg, self.log, publish,
                             sensors_every=int(cfg.tables["daemon"]["sensors_every"]))
        self.pipe.on_state = self.opt.on_state
        if self.link is not None:
            pipe = self.pipe
            self.link.on_put = lambda name, frame_t: pipe.latency.add(time.time() - frame_t)
        if self.opt.sim and self.opt.sim_release_on_start:
            self.pipe.on_start = self._release_sim
        # the EKF's compiled kernels loaded now, before any frame flows (a first load takes
        # hundreds of ms, long enough to stall the CAN path and trip the drives' liveness)
        FrameEstimator(cfg, start=str(cfg.tables["daemon"]["start"]))
        self.gc.engage()
        if self.opt.listen:
            # no start-up to read the drives' constants from: the configuration's, as in a
            # replay; no stand to leave either: the estimator starts from what it sees
            dt = cfg.drivetrain()
            c = DriveConstants(dt.k_p, dt.switching_frequency_hz, dt.k_i)
            self.pipe.begin({Side.LEFT: c, Side.RIGHT: c}, "flying")
            bus = self.opt.bus if self.opt.bus is not None else cfg.open_bus()
            self.listener = BusListener(bus, self.pipe.frame).start()
            return
        bus = self._open_bus()
        self.driver = KrangDriver(bus, cfg.protocol_config(), on_frame=self.pipe.frame,
                                  owns_bus=True,
                                  rt_priority=int(cfg.tables["daemon"]["rt_priority"]))
        if self.link is not None:
            self.driver.on_poll = self._poll_commands
        self.driver.on_idle = self._on_io_idle
        self.driver.start(timeout_s=float(cfg.tables["daemon"]["startup_timeout_s"]))
        constants = {}
        for side in Side:
            c = self.driver.proto.constants(side)
            assert c is not None
            constants[side] = c
        self.pipe.begin(constants, str(cfg.tables["daemon"]["start"]))

    def _poll_commands(self) -> None:
        """After each frame (the driver's ``on_poll``): the commands zenoh holds, at most
        every COMMAND_POLL_S while frames keep coming without a pause; the pause after each
        burst takes them at once (``_on_io_idle``). Polled after every frame, the three
        empty rings were 3 % of the I/O thread's samples."""
        if self.link is not None and time.monotonic() >= self._next_command_poll:
            self._take_commands()

    def _take_commands(self) -> None:
        assert self.link is not None
        self._next_command_poll = time.monotonic() + COMMAND_POLL_S
        self.link.poll()

    def _on_io_idle(self) -> None:
        """The I/O thread waits for its next frame: the commands that came meanwhile go
        out, and the MCAP writer's drain and the health report, which hold the GIL for
        0.1-1 ms, run now, between the bus's bursts, rather than while a frame waits for the
        GIL (bench/bench_daemon.py)."""
        if self.link is not None:
            self._take_commands()
        if self.log is not None:
            self.log.idle()
        self._io_idle.set()

    def _release_sim(self) -> None:
        if self._sim_bus is not None:
            with contextlib.suppress(Exception):
                self._sim_bus.send_record(b"R")

    def run(self) -> int:
        """Open, publish health until stopped, close. Returns the process exit status."""
        status = 0
        try:
            self.open()
            status = self._loop()
        except StartupError as exc:
            print(f"krang run: start-up failed: {exc}", file=sys.stderr)
            status = 1
        finally:
            self.close()
        return status

    def _loop(self) -> int:
        assert self.pipe is not None
        period = 1.0 / float(self.config.tables["daemon"]["health_hz"])
        t_end = None if self.opt.duration_s is None else time.monotonic() + self.opt.duration_s
        next_health = time.monotonic()
        while not self.stop_requested.is_set():
            io = self.driver or self.listener
            if io is not None and io.error is not None:
                print(f"krang run: the CAN I/O thread failed: {io.error}", file=sys.stderr)
                return 1
            now = time.monotonic()
            if t_end is not None and now >= t_end:
                self.exit_reason = "duration"
                break
            if now >= next_health:
                if self.driver is not None:  # in the I/O thread's next pause (_on_io_idle)
                    self._io_idle.wait(IDLE_WAIT_S)
                self.gc.collect_young()
                try:
                    h = self.health()
                except Exception as exc:  # a health bug must not stop the robot's estimates
                    self.health_errors += 1
                    if self.health_errors == 1:
                        print(f"krang run: health report failed ({exc!r}); counted, and "
                              "the daemon runs on", file=sys.stderr)
                else:
                    if self.opt.status_line:
                        _status_line(h, self.pipe.last_state)
                next_health += period
                if next_health < now:
                    next_health = now + period
            self.stop_requested.wait(max(0.0, min(next_health, t_end or next_health)
                                         - time.monotonic()))
        if self.opt.status_line:
            print(file=sys.stderr)
        return 0

    def close(self) -> None:
        """Zero current + Shutdown → log finished → zenoh closed; each bounded in time."""
        t0 = time.monotonic()
        if self.driver is not None:
            self.driver.close()  # zero current, Shutdown controlword, I/O thread joined (1 s)
        if self.listener is not None:
            self.listener.close()
        self.shutdown_times["motors_s"] = time.monotonic() - t0
        if self.sim is not None:
            try:
                self.sim.wait(timeout=2.0)  # it ends when its end of the socket pair closes
            except subprocess.TimeoutExpired:
                self.sim.kill()
            if self._sim_cfg is not None:
                self._sim_cfg.unlink(missing_ok=True)
        if self.pipe is not None and self.log is not None:
            with contextlib.suppress(Exception):  # the final counters into the log
                self.health()
        t1 = time.monotonic()
        if self.log is not None:
            self.log.close(timeout_s=3.0)
        self.shutdown_times["log_s"] = time.monotonic() - t1
        t2 = time.monotonic()
        if self.link is not None and not self.link.close(timeout_s=2.0):
            print("krang run: the zenoh session did not close within 2 s; exiting anyway",
                  file=sys.stderr)
        self.shutdown_times["zenoh_s"] = time.monotonic() - t2
        if self.live is not None:
            self.live.close()
        for sig, prev in self._prev_handlers.items():
            signal.signal(sig, prev)
        self._prev_handlers.clear()
        self.gc.release()


def _status_line(h: dict[str, Any], state: dict[str, Any] | None) -> None:
    rate = sum(v for k, v in h["bus"].get("rates_hz", {}).items())
    phi = "   -   " if state is None else f"{math.degrees(state['phi']):+7.3f}"
    est = h.get("estimator", {})
    phase = ("running" if est.get("initialized") else
             "standing data ready" if est.get("ready") else "collecting standing data")
    lat = h["latency_s"].get("p99")
    lat_s = "-" if lat is None else f"{lat * 1e3:.2f} ms"
    sys.stderr.write(f"\r{h['uptime_s']:6.1f} s  {rate:6.0f} frames/s  load "
                     f"{h['bus'].get('load_percent', 0.0):5.1f}%  φ {phi}°  {phase:24s} "
                     f"p99 {lat_s}  {'OK ' if h['ok'] else 'NOT OK'}   ")
    sys.stderr.flush()


def run_daemon(config: KrangConfig, options: DaemonOptions) -> int:
    d = Daemon(config, options)
    d.install_signal_handlers()
    status = d.run()
    if d.log is not None:
        files = ", ".join(str(f) for f in d.log.files) or "none"
        st = d.log.status()
        print(f"krang run: stopped ({d.exit_reason or 'error'}); MCAP: {files} "
              f"({st['written']} records, {st['dropped_full'] + st['dropped_error']} dropped)",
              file=sys.stderr)
    return status
