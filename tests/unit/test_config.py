from __future__ import annotations

from pathlib import Path

import pytest

from estimator.params import RobotParams
from krang_hw.app.config import KrangConfig
from krang_hw.cli import main


def test_default_is_reference_robot() -> None:
    cfg = KrangConfig.default()
    assert cfg.robot() == RobotParams.reference()
    p = cfg.robot()
    # reference-robot.md, exactly
    assert (p.m_B, p.m_w, p.R, p.L, p.MY_B, p.MZ_B) == (132.66, 5.0, 0.25, 0.695, 57.031, 17.642)
    assert cfg.drivetrain().k_p == 600
    assert cfg.imu().position == (0.0, 0.25, 0.05)


def test_toml_round_trip(tmp_path: Path) -> None:
    cfg = KrangConfig.default()
    f = tmp_path / "k.toml"
    f.write_text(cfg.to_toml())
    assert KrangConfig.load(f).tables == cfg.tables


def test_override_and_errors(tmp_path: Path) -> None:
    f = tmp_path / "k.toml"
    f.write_text('[bus]\nchannel = "vcan0"\n[robot]\nm_B = 120.0\n')
    cfg = KrangConfig.load(f)
    assert cfg.tables["bus"]["channel"] == "vcan0"
    assert cfg.robot().m_B == 120.0
    f.write_text("[robot]\nmass = 1\n")
    with pytest.raises(ValueError, match="unknown key 'mass'"):
        KrangConfig.load(f)
    f.write_text("[robto]\n")
    with pytest.raises(ValueError, match="unknown section"):
        KrangConfig.load(f)
    f.write_text("[robot]\nm_B = -1.0\n")
    with pytest.raises(ValueError, match="m_B must be > 0"):
        KrangConfig.load(f)


def test_cli_help_and_config(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert "config" in out and "demo" in out
    assert main(["config"]) == 0
    assert "[robot]" in capsys.readouterr().out
    assert main(["config", "/nonexistent.toml"]) == 1


def test_protocol_config_from_toml(tmp_path: Path) -> None:
    f = tmp_path / "k.toml"
    f.write_text("[limits]\nwatchdog_s = 0.03\nmax_current_a = 80.0\n[drives]\n"
                 "tpdo_period_ms = 2\n[imu_bus]\ntoggle_wait_s = 1.5\n")
    pc = KrangConfig.load(f).protocol_config()
    assert pc.imu.toggle_wait_s == 1.5 and pc.imu.listen_s == 0.2
    assert pc.limits.watchdog_s == 0.03
    assert pc.limits.max_current_a == 50.0  # never above the drivetrain's current limit
    assert pc.startup.tpdo_period_ms == 2 and pc.startup.attempts == 100
    assert (pc.left_node, pc.right_node) == (0x20, 0x21)


def test_open_bus_error_says_what_to_do() -> None:
    from krang_hw.frames import BusError

    cfg = KrangConfig.default()
    cfg.tables["bus"]["channel"] = "nosuchcan9"
    with pytest.raises(BusError, match="ip link set nosuchcan9 type can bitrate 1000000"):
        cfg.open_bus()


def test_estimator_section(tmp_path: Path) -> None:
    """[estimator] holds the EKF's tuning: defaults are EkfTuning's, overrides reach the
    filter, and a list of the wrong length is refused with the key named."""
    from dataclasses import replace

    from estimator.ekf import EkfTuning

    # EkfTuning's defaults, but for the keys that follow how the frames are dated (on the
    # schedules by default); a key the file sets stays as set either way
    assert KrangConfig.default().ekf_tuning() == replace(
        EkfTuning(), latency_walk=1e-5, encoder_times_on_schedule=True)
    stamped = KrangConfig.loads("[estimator]\nframe_schedule = false\n").ekf_tuning()
    assert stamped == replace(EkfTuning(), encoder_time_sigma_s=(2e-5, 2e-5))
    kept = KrangConfig.loads("[estimator]\nlatency_walk = 3e-5\n").ekf_tuning()
    assert kept.latency_walk == 3e-5 and kept.encoder_times_on_schedule
    # written out (a log's configuration), it reads back to what the filter ran on
    again = KrangConfig.loads(KrangConfig.loads("[estimator]\nframe_schedule = false\n")
                              .to_toml()).ekf_tuning()
    assert again == stamped
    f = tmp_path / "k.toml"
    f.write_text("[estimator]\ntorque_abs_sigma = 0.08\ninit_s = 2.0\n"
                 "accel_noise_density = [1e-4, 1e-4, 2e-4]\n")
    cfg = KrangConfig.load(f)
    feed = cfg.estimator_feed()
    assert feed.ekf.tuning.torque_abs_sigma == 0.08
    assert feed.ekf.tuning.accel_noise_density == (1e-4, 1e-4, 2e-4)
    assert feed.init.duration_s == 2.0
    f.write_text("[estimator]\naccel_noise_density = [1e-4, 1e-4]\n")
    with pytest.raises(ValueError, match="accel_noise_density must be a list of 3 numbers"):
        KrangConfig.load(f)


def test_every_key_has_its_unit_and_meaning_and_the_example_loads() -> None:
    from krang_hw.app.config import key_docs

    cfg = KrangConfig.default()
    docs = key_docs()
    missing = [f"[{s}] {k}" for s, v in cfg.tables.items() for k in v if not docs[s].get(k)]
    assert not missing
    example = KrangConfig.load(Path(__file__).resolve().parents[2] / "docs" / "krang.toml")
    assert example.tables["bus"]["channel"] == "can0"
    assert example.bus_budget().verdict == "ok"
    for line in cfg.to_toml().splitlines():  # the printed form carries the notes
        if " = " in line:
            assert "#" in line, line


def test_a_budget_above_the_bus_is_refused_with_what_to_do(tmp_path: Path) -> None:
    from krang_hw.app.daemon import Daemon

    f = tmp_path / "k.toml"
    f.write_text("[drives]\ntpdo_mask = 15\n")
    with pytest.raises(ValueError, match=r"126\.0%.*tpdo_mask = 10"):
        Daemon(KrangConfig.load(f))._check_budget()
    f.write_text('[daemon]\nstart = "sideways"\n')
    with pytest.raises(ValueError, match="start must be one of"):
        KrangConfig.load(f)
