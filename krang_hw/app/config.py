"""TOML configuration of krang-hw. Defaults are the reference robot
(../shared/docs/reference-robot.md via estimator/reference_robot.toml) and the protocol
facts of docs/krang-hardware.md; a user file overrides any subset of keys.

Sections: [bus], [drives], [imu_bus], [limits], [commands] (what the daemon accepts on
``krang/cmd/torque``), [daemon], [zenoh], [log] (MCAP), [sim] (the virtual Krang's frame
timing), [robot] (mechanics), [drivetrain],
[imu], [estimator] (the EKF's noise model and behaviour, ``estimator.ekf.EkfTuning``, plus the
standing-initialization time and the command timeout of its torque input). ``krang config``
prints every key with its unit and meaning (``key_docs``).
"""

from __future__ import annotations

import copy
import tomllib
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import can

from estimator.params import DriveTrain, ImuParams, RobotParams, load_reference_toml
from krang_hw.bus_timing import BusBudget, BusTiming, krang_budget
from krang_hw.frames import BusError
from krang_hw.imu_stream import ImuStreamParams
from krang_hw.protocol import ProtocolConfig
from krang_hw.receive_buffer import enlarge_receive_buffer
from krang_hw.startup import TIMER1_POSITION_CURRENT, StartupParams
from krang_hw.torque import TorqueLimits

if TYPE_CHECKING:
    from estimator.ekf import EkfTuning
    from krang_hw.app.feed import EstimatorFeed

__all__ = ["KrangConfig"]

_PROTOCOL_DEFAULTS: dict[str, dict[str, Any]] = {
    "bus": {"interface": "socketcan", "channel": "can0", "bitrate": 1_000_000,
            "receive_buffer_kb": 4096},
    "drives": {"left_node_id": 0x20, "right_node_id": 0x21, "tpdo_period_ms": 1,
               "tpdo_mask": TIMER1_POSITION_CURRENT,
               "startup_retries": 100, "startup_retry_interval_s": 0.1,
               "sdo_timeout_s": 0.1},
    "imu_bus": {"listen_before_toggle_s": 0.2, "toggle_wait_s": 0.2, "stall_s": 0.05},
    "limits": {"max_wheel_torque_nm": 60.0, "max_current_a": 49.0,
               "watchdog_s": 0.05, "zero_on_imu_loss": True, "drive_timeout_s": 0.05},
    "commands": {"reject_above_nm": 120.0, "max_age_s": 0.05, "rate_hz": 1000.0},
    "daemon": {"start": "stand", "start_on_first_torque": False, "health_hz": 10.0,
               "sensors_every": 10, "startup_timeout_s": 30.0, "rt_priority": 0},
    "zenoh": {"prefix": "krang", "config_file": "", "mode": "peer", "connect": [],
              "listen": [], "multicast_scouting": True, "shared_memory": False,
              "username": "", "password": ""},
    "log": {"enabled": True, "dir": "logs", "flush_s": 1.0, "rotate_mb": 1024.0,
            "rotate_s": 3600.0, "queue": 50000},
    "sim": {"frame_timing": False, "drive_ready_s": [1.5e-4, 3.0e-4], "imu_ready_s": 1.0e-4,
            "command_ready_s": 1.0e-4, "ready_spread_s": 0.0},
}

_START_MODES = ("stand", "auto", "flying")
# [estimator] keys whose default depends on how the sensors' frames are dated: (by their
# stamps, on their devices' fitted schedules), taken while the key is not set in the file.
# The spread: the host's jitter (20 µs), or the fits' error (3 µs, learned down from
# there). The latency's walk: a queue behind other frames that moves drifts a stamp's
# latency, the schedule's line follows it slowly, and on krang-drive-1, whose latency is
# constant, 30 µs/√s left the encoders' NIS at 0.95, 10 µs/√s at 0.99 (docs/results.md)
_BY_DATING: dict[str, tuple[Any, Any]] = {
    "encoder_time_sigma_s": ((2e-5, 2e-5), (3e-6, 3e-6)),
    "encoder_times_on_schedule": (False, True),
    "latency_walk": (3e-5, 1e-5),
}


def _follow_dating(est: dict[str, Any], given: Iterable[str]) -> None:
    """The [estimator] keys of _BY_DATING that ``given`` (the file's) does not hold, as
    its frame_schedule has them: the tables then hold what the filter runs on, and a
    configuration written out (a log's) reads back to it."""
    scheduled = int(bool(est.get("frame_schedule", True)))
    for key, values in _BY_DATING.items():
        if key not in given:
            v = values[scheduled]
            est[key] = list(v) if isinstance(v, tuple) else v


# [estimator] keys of the feed and the frames' times, not of the EKF's tuning
_FEED_KEYS = ("init_s", "command_timeout_s", "frame_schedule")
_ZENOH_MODES = ("peer", "client", "router")

# unit and meaning of every protocol, daemon and I/O key; [robot], [drivetrain], [imu] take
# theirs from the reference TOML's comments, [estimator] from EkfTuning's (key_docs)
_DOCS: dict[str, dict[str, str]] = {
    "bus": {"interface": "python-can interface (socketcan on the robot, virtual in tests)",
            "channel": "CAN channel (can0 on the robot, vcan0 for the virtual Krang)",
            "bitrate": "bit/s of the bus (1 Mbit/s on Krang)",
            "receive_buffer_kb": "KiB of kernel receive buffer for a SocketCAN bus (4096: "
                                 "over 10,000 frames, 1.4 s of Krang's traffic, wait out a "
                                 "stalled reader; 0: the kernel's default, 278 frames)"},
    "drives": {"left_node_id": "CANopen node id of the left wheel drive",
               "right_node_id": "CANopen node id of the right (mirrored) wheel drive",
               "tpdo_period_ms": "ms, Timer 1 cycle of the feedback TPDOs",
               "tpdo_mask": "Timer 1 TPDO mask: bit 0 statusword, 1 position, 2 velocity, "
                            "3 current (10 = position + current: fits a 1 Mbit/s bus)",
               "startup_retries": "whole start-up attempts before giving up",
               "startup_retry_interval_s": "s between start-up attempts",
               "sdo_timeout_s": "s, per SDO request"},
    "imu_bus": {"listen_before_toggle_s": "s to listen for a running DMU stream before "
                                          "toggling it on",
                "toggle_wait_s": "s to wait for the stream after a toggle before toggling "
                                 "again (the toggle flips the DMU's stream: one again "
                                 "after a stream that came late stops it)",
                "stall_s": "s without a DMU sample: the stream is lost"},
    "limits": {"max_wheel_torque_nm": "N·m per wheel, commands are clamped to it",
               "max_current_a": "A per motor, clamp (also at most the drive's k_p/10)",
               "watchdog_s": "s without a fresh torque command: both motors zeroed",
               "zero_on_imu_loss": "zero the motors when the IMU stream is lost",
               "drive_timeout_s": "s without feedback from a drive: it is lost, motors "
                                  "zeroed"},
    "commands": {"reject_above_nm": "N·m, a krang/cmd/torque beyond it is rejected as "
                                    "implausible (between the limit and it: clamped)",
                 "max_age_s": "s, a command whose 't' (host wall clock) is older is stale",
                 "rate_hz": "Hz, the controller's command rate (for the bus budget)"},
    "daemon": {"start": "EKF start: stand (on the stand, started by krang/cmd/start), auto, "
                        "or flying (joins a moving robot)",
               "start_on_first_torque": "the first accepted torque command also starts the "
                                        "EKF (stand mode)",
               "health_hz": "Hz of krang/health and /health",
               "sensors_every": "publish every n-th wheel and IMU sample on zenoh "
                                "(1 = all; the MCAP log always has all)",
               "startup_timeout_s": "s to wait for both drives and the DMU at start",
               "rt_priority": "1-99: the CAN I/O thread runs SCHED_FIFO at this priority "
                              "(needs root or CAP_SYS_NICE; refused: said on health, runs "
                              "on); 0: the normal scheduler"},
    "zenoh": {"prefix": "key-expression prefix of every topic (krang/state, ...)",
              "config_file": "a zenoh JSON5 config file; when set it replaces mode, "
                             "connect, listen, scouting and shared memory below",
              "mode": "zenoh mode: peer, client or router",
              "connect": "endpoints to connect to, e.g. [\"tcp/192.168.1.10:7447\"]",
              "listen": "endpoints to listen on, e.g. [\"tcp/0.0.0.0:7447\"]",
              "multicast_scouting": "find peers by UDP multicast",
              "shared_memory": "zenoh's shared-memory transport (off: every payload here is "
                               "a few hundred bytes, under the size zenoh would move "
                               "through shared memory, and with it on each put checks "
                               "for a provider and two watchdog threads run)",
              "username": "user name to authenticate with (zenoh usrpwd; a daemon with the ACL "
                          "of docs/zenoh/krang-acl.json5 lets only 'controller' command)",
              "password": "its password"},
    "log": {"enabled": "write the MCAP log",
            "dir": "directory of the MCAP logs (created)",
            "flush_s": "s, the log is flushed at least this often: a SIGKILL loses at "
                       "most this much",
            "rotate_mb": "MB, start a new file beyond this size",
            "rotate_s": "s, start a new file after this long",
            "queue": "records between the CAN path and the writer; beyond it they are "
                     "dropped and counted"},
    "sim": {"frame_timing": "krang run --sim: the virtual Krang's positions trail their "
                            "frames' stamps as on a real bus (ready time, then queued by "
                            "CAN-ID priority); off: they are the step's",
            "drive_ready_s": "s, [left, right]: a drive's frame is ready this long after "
                             "its sampling instant",
            "imu_ready_s": "s, the same for the DMU's frames",
            "command_ready_s": "s into each step: when the host's commands are taken to "
                               "enter the bus",
            "ready_spread_s": "s, a uniform random part added to each frame's ready time"},
}


@dataclass(frozen=True)
class KrangConfig:
    """The whole configuration as nested tables, with typed views of the robot model."""

    tables: dict[str, dict[str, Any]]

    @classmethod
    def default(cls) -> KrangConfig:
        ref = load_reference_toml()
        tables = copy.deepcopy(_PROTOCOL_DEFAULTS)
        tables["robot"] = dict(ref["mechanics"])
        tables["drivetrain"] = dict(ref["drivetrain"])
        tables["imu"] = dict(ref["imu"])
        from estimator.ekf import EkfTuning  # not at import time: it loads numba

        est: dict[str, Any] = {k: list(v) if isinstance(v, tuple) else v
                               for k, v in asdict(EkfTuning()).items()}
        tables["estimator"] = {"init_s": 1.0, "command_timeout_s": 0.1,
                               "frame_schedule": True, **est}
        _follow_dating(tables["estimator"], ())
        return cls(tables)

    @classmethod
    def load(cls, path: str | Path) -> KrangConfig:
        """Defaults overridden by the TOML file at ``path``; unknown keys are errors."""
        path = Path(path)
        return cls.loads(path.read_text(), str(path))

    @classmethod
    def loads(cls, text: str, path: str = "configuration") -> KrangConfig:
        """Defaults overridden by the TOML ``text``; ``path`` names it in errors."""
        try:
            user = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ValueError(f"{path}: not valid TOML: {exc}") from exc
        base = cls.default().tables
        for section, values in user.items():
            if section not in base:
                raise ValueError(f"{path}: unknown section [{section}]; "
                                 f"known: {', '.join(sorted(base))}")
            if not isinstance(values, dict):
                raise ValueError(f"{path}: [{section}] must be a table")
            for key, value in values.items():
                if key not in base[section]:
                    raise ValueError(f"{path}: unknown key '{key}' in [{section}]; "
                                     f"known: {', '.join(sorted(base[section]))}")
                default = base[section][key]
                if isinstance(default, (int, float)) and not isinstance(default, bool) \
                        and not isinstance(value, (int, float)):
                    raise ValueError(f"{path}: [{section}] {key} must be a number, "
                                     f"got {value!r}")
                if isinstance(default, list) and not default and (
                        not isinstance(value, list)
                        or not all(isinstance(v, str) for v in value)):
                    raise ValueError(f"{path}: [{section}] {key} must be a list of strings, "
                                     f"got {value!r}")
                if isinstance(default, list) and default and (
                        not isinstance(value, list) or len(value) != len(default)
                        or not all(isinstance(v, (int, float)) for v in value)):
                    raise ValueError(f"{path}: [{section}] {key} must be a list of "
                                     f"{len(default)} numbers, got {value!r}")
                if isinstance(default, (bool, str)) and type(value) is not type(default):
                    raise ValueError(f"{path}: [{section}] {key} must be a "
                                     f"{type(default).__name__}, got {value!r}")
                base[section][key] = value
        _follow_dating(base["estimator"], user.get("estimator", {}))
        cfg = cls(base)
        cfg.validate(str(path))
        return cfg

    def validate(self, where: str = "configuration") -> None:
        """Checks across keys; raises ValueError saying which key and what is allowed."""
        self.robot()
        d = self.tables["daemon"]
        if d["start"] not in _START_MODES:
            raise ValueError(f"{where}: [daemon] start must be one of {_START_MODES}, "
                             f"got {d['start']!r}")
        if not 0 <= int(d["rt_priority"]) <= 99:
            raise ValueError(f"{where}: [daemon] rt_priority must be 0 (normal scheduler) "
                             f"or 1-99 (SCHED_FIFO), got {d['rt_priority']!r}")
        if self.tables["zenoh"]["mode"] not in _ZENOH_MODES:
            raise ValueError(f"{where}: [zenoh] mode must be one of {_ZENOH_MODES}, "
                             f"got {self.tables['zenoh']['mode']!r}")
        self.protocol_config()  # the limits' and start-up parameters' own checks

    def bus_budget(self) -> BusBudget:
        """The configured periodic traffic and its worst-case load (``bus_timing``)."""
        dr, b = self.tables["drives"], self.tables["bus"]
        return krang_budget(int(dr["tpdo_mask"]), int(dr["tpdo_period_ms"]),
                            float(self.tables["imu"]["rate_hz"]),
                            float(self.tables["commands"]["rate_hz"]), float(b["bitrate"]))

    def live_timing(self) -> BusTiming | None:
        """The virtual Krang's frame timing from [sim], or None when it is off."""
        t, dr = self.tables["sim"], self.tables["drives"]
        if not t["frame_timing"]:
            return None
        return BusTiming(drive_ready_s={int(dr["left_node_id"]): float(t["drive_ready_s"][0]),
                                        int(dr["right_node_id"]): float(t["drive_ready_s"][1])},
                         imu_ready_s=float(t["imu_ready_s"]),
                         command_ready_s=float(t["command_ready_s"]),
                         ready_spread_s=float(t["ready_spread_s"]),
                         bitrate=float(self.tables["bus"]["bitrate"]))

    def robot(self) -> RobotParams:
        return RobotParams.from_mapping(self.tables["robot"])

    def drivetrain(self) -> DriveTrain:
        return DriveTrain(**self.tables["drivetrain"])

    def imu(self) -> ImuParams:
        t = dict(self.tables["imu"])
        for k in ("position", "x_axis", "y_axis", "z_axis"):
            t[k] = tuple(float(v) for v in t[k])
        return ImuParams(**t)

    def with_estimator(self, values: dict[str, Any]) -> KrangConfig:
        """A copy with ``values`` set in [estimator] (as a file's values: lists for the
        per-drive pairs); this one unchanged."""
        tables = copy.deepcopy(self.tables)
        tables["estimator"].update(values)
        return KrangConfig(tables)

    def ekf_tuning(self) -> EkfTuning:
        """The EKF's tuning from [estimator] (units as in ``EkfTuning``)."""
        from estimator.ekf import EkfTuning

        t = {k: tuple(float(x) for x in v) if isinstance(v, list) else v
             for k, v in self.tables["estimator"].items()
             if k not in _FEED_KEYS}
        return EkfTuning(**t)

    @property
    def frame_schedule(self) -> bool:
        """[estimator] frame_schedule: the sensors' frames dated on their devices' fitted
        schedules (``frame_schedule.FrameSchedule``), not by their stamps."""
        return bool(self.tables["estimator"].get("frame_schedule", True))

    def estimator_feed(self, start: str = "stand") -> EstimatorFeed:
        """The EKF driven by the protocol's events, configured from [robot], [drivetrain],
        [imu] and [estimator]: what the daemon and replay run. ``start``: "stand" (the
        robot on its stand), "auto" or "flying" (``EstimatorFeed``)."""
        from krang_hw.app.feed import EstimatorFeed

        e = self.tables["estimator"]
        return EstimatorFeed(self.robot(), self.imu(), self.drivetrain(), self.ekf_tuning(),
                             init_s=float(e["init_s"]),
                             command_timeout_s=float(e["command_timeout_s"]), start=start)

    def protocol_config(self) -> ProtocolConfig:
        """The driver's configuration from [drives], [imu_bus], [limits], [drivetrain]."""
        d, i, lim = self.tables["drives"], self.tables["imu_bus"], self.tables["limits"]
        dt = self.tables["drivetrain"]
        return ProtocolConfig(
            left_node=int(d["left_node_id"]), right_node=int(d["right_node_id"]),
            startup=StartupParams(sdo_timeout_s=float(d["sdo_timeout_s"]),
                                  attempts=int(d["startup_retries"]),
                                  retry_interval_s=float(d["startup_retry_interval_s"]),
                                  tpdo_period_ms=int(d["tpdo_period_ms"]),
                                  tpdo_mask=int(d["tpdo_mask"])),
            imu=ImuStreamParams(listen_s=float(i["listen_before_toggle_s"]),
                                toggle_wait_s=float(i["toggle_wait_s"]),
                                stall_s=float(i["stall_s"])),
            limits=TorqueLimits(max_wheel_torque_nm=float(lim["max_wheel_torque_nm"]),
                                max_current_a=min(float(lim["max_current_a"]),
                                                  float(dt["current_limit"])),
                                watchdog_s=float(lim["watchdog_s"])),
            drive_timeout_s=float(lim["drive_timeout_s"]),
            zero_on_imu_loss=bool(lim["zero_on_imu_loss"]),
            counts_per_rev=int(dt["encoder_counts_per_rev"]), gear_ratio=float(dt["gear_ratio"]),
            torque_constant=float(dt["torque_constant"]))

    def open_bus(self) -> can.BusABC:
        """The python-can bus of [bus]; errors say how to bring the interface up."""
        b = self.tables["bus"]
        try:
            bus = can.Bus(interface=b["interface"], channel=b["channel"],
                          bitrate=int(b["bitrate"]), receive_own_messages=False)
            enlarge_receive_buffer(bus, int(b["receive_buffer_kb"]) * 1024)
            return bus
        except (OSError, can.CanError) as exc:
            raise BusError(
                f"cannot open {b['interface']} channel '{b['channel']}': {exc}. On the robot: "
                f"sudo ip link set {b['channel']} type can bitrate {b['bitrate']} && sudo ip "
                f"link set {b['channel']} up") from exc

    def to_toml(self, docs: bool = True) -> str:
        """The configuration as TOML that ``load`` reads back to the same values; with
        ``docs`` each key is followed by its unit and meaning as a comment."""
        lines = ["# krang-hw configuration (defaults: the reference robot)"]
        notes = key_docs() if docs else {}
        for section, values in self.tables.items():
            lines.append(f"\n[{section}]")
            for k, v in values.items():
                line = f"{k} = {_toml_value(v)}"
                note = notes.get(section, {}).get(k)
                lines.append(f"{line:<40} # {note}" if note else line)
        return "\n".join(lines) + "\n"

    def metadata(self) -> dict[str, str]:
        """The full configuration as flat strings (an MCAP metadata record)."""
        return {f"{sec}.{k}": _toml_value(v) for sec, vals in self.tables.items()
                for k, v in vals.items()}


def key_docs() -> dict[str, dict[str, str]]:
    """Unit and meaning of every key: written here for the protocol and I/O keys, taken from
    the trailing comments of the reference robot's TOML and of ``EkfTuning``'s fields."""
    import inspect
    import io
    import tokenize
    from importlib import resources

    docs = {sec: dict(v) for sec, v in _DOCS.items()}
    toml_sections = {"mechanics": "robot", "drivetrain": "drivetrain", "imu": "imu"}
    section = None
    text = resources.files("estimator").joinpath("reference_robot.toml").read_text()
    for line in text.splitlines():
        stripped = line.strip()
        if stripped.startswith("["):
            section = toml_sections.get(stripped.strip("[]"))
            continue
        if section and "=" in line and not stripped.startswith("#"):
            key = line.split("=", 1)[0].strip()
            # every key its own comment: one borrowed from the line above said ZZ_w was
            # about the axle and the LSBs were turn-on biases
            note = line.split("#", 1)[1].strip() if "#" in line else ""
            docs.setdefault(section, {})[key] = note
    from estimator.ekf import EkfTuning

    src = inspect.getsource(EkfTuning)
    est: dict[str, str] = {"init_s": "s of still IMU samples for the standing "
                                     "initialization",
                           "command_timeout_s": "s, without a fresh command the EKF "
                                                "integrates the measured currents",
                           "frame_schedule": "true: the sensors' frames dated on their "
                                             "devices' fitted periodic schedule, not by "
                                             "their jittered stamps (frame_schedule.py)"}
    pending = ""
    for tok in tokenize.generate_tokens(io.StringIO(src).readline):
        if tok.type == tokenize.COMMENT:
            pending = tok.string.lstrip("# ")
            line = tok.line.strip()
            if ":" in line and not line.startswith("#"):
                key = line.split(":", 1)[0].strip()
                est[key] = pending
    for f in EkfTuning.__dataclass_fields__:
        est.setdefault(f, "see docs/estimator.md")
    docs["estimator"] = est
    return docs


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")
