"""TOML configuration of krang-hw. Defaults are the reference robot
(../shared/docs/reference-robot.md via estimator/reference_robot.toml) and the protocol
facts of docs/krang-hardware.md; a user file overrides any subset of keys.

Sections: [bus], [drives], [imu_bus], [limits], [robot] (mechanics), [drivetrain], [imu],
[estimator] (the EKF's noise model and behaviour, ``estimator.ekf.EkfTuning``, plus the
standing-initialization time and the command timeout of its torque input).
"""

from __future__ import annotations

import copy
import tomllib
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import can

from estimator.params import DriveTrain, ImuParams, RobotParams, load_reference_toml
from krang_hw.frames import BusError
from krang_hw.imu_stream import ImuStreamParams
from krang_hw.protocol import ProtocolConfig
from krang_hw.startup import StartupParams
from krang_hw.torque import TorqueLimits

if TYPE_CHECKING:
    from estimator.ekf import EkfTuning
    from krang_hw.app.feed import EstimatorFeed

__all__ = ["KrangConfig"]

_PROTOCOL_DEFAULTS: dict[str, dict[str, Any]] = {
    "bus": {"interface": "socketcan", "channel": "can0", "bitrate": 1_000_000},
    "drives": {"left_node_id": 0x20, "right_node_id": 0x21, "tpdo_period_ms": 1,
               "startup_retries": 100, "startup_retry_interval_s": 0.1,
               "sdo_timeout_s": 0.1},
    "imu_bus": {"listen_before_toggle_s": 0.2, "stall_s": 0.02},
    "limits": {"max_wheel_torque_nm": 60.0, "max_current_a": 49.0,
               "watchdog_s": 0.05, "zero_on_imu_loss": True, "drive_timeout_s": 0.02},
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
        tables["estimator"] = {"init_s": 1.0, "command_timeout_s": 0.1, **est}
        return cls(tables)

    @classmethod
    def load(cls, path: str | Path) -> KrangConfig:
        """Defaults overridden by the TOML file at ``path``; unknown keys are errors."""
        path = Path(path)
        try:
            user = tomllib.loads(path.read_text())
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
                if isinstance(default, list) and (
                        not isinstance(value, list) or len(value) != len(default)
                        or not all(isinstance(v, (int, float)) for v in value)):
                    raise ValueError(f"{path}: [{section}] {key} must be a list of "
                                     f"{len(default)} numbers, got {value!r}")
                base[section][key] = value
        cfg = cls(base)
        cfg.robot()  # validates the mechanics
        return cfg

    def robot(self) -> RobotParams:
        return RobotParams.from_mapping(self.tables["robot"])

    def drivetrain(self) -> DriveTrain:
        return DriveTrain(**self.tables["drivetrain"])

    def imu(self) -> ImuParams:
        t = dict(self.tables["imu"])
        for k in ("position", "x_axis", "y_axis", "z_axis"):
            t[k] = tuple(float(v) for v in t[k])
        return ImuParams(**t)

    def ekf_tuning(self) -> EkfTuning:
        """The EKF's tuning from [estimator] (units as in ``EkfTuning``)."""
        from estimator.ekf import EkfTuning

        t = {k: tuple(float(x) for x in v) if isinstance(v, list) else v
             for k, v in self.tables["estimator"].items()
             if k not in ("init_s", "command_timeout_s")}
        return EkfTuning(**t)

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
                                  tpdo_period_ms=int(d["tpdo_period_ms"])),
            imu=ImuStreamParams(listen_s=float(i["listen_before_toggle_s"]),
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
            return can.Bus(interface=b["interface"], channel=b["channel"],
                           bitrate=int(b["bitrate"]), receive_own_messages=False)
        except (OSError, can.CanError) as exc:
            raise BusError(
                f"cannot open {b['interface']} channel '{b['channel']}': {exc}. On the robot: "
                f"sudo ip link set {b['channel']} type can bitrate {b['bitrate']} && sudo ip "
                f"link set {b['channel']} up") from exc

    def to_toml(self) -> str:
        """The configuration as TOML that ``load`` reads back to the same values."""
        lines = ["# krang-hw configuration (defaults: the reference robot)"]
        for section, values in self.tables.items():
            lines.append(f"\n[{section}]")
            lines.extend(f"{k} = {_toml_value(v)}" for k, v in values.items())
        return "\n".join(lines) + "\n"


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
