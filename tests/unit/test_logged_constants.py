"""A log from the robot's power-up carries the drives' own constants (their SDO answers to
the start-up's uploads): `krang replay` reads the log's currents with them, not with the
configuration's; a log that starts mid-stream keeps the configuration's."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from estimator.params import DriveTrain
from krang_hw.amc_codec import Pdo, pdo_id
from krang_hw.app.config import KrangConfig
from krang_hw.canopen_codec import SDO, sdo_tx_id
from krang_hw.cli import main
from krang_hw.frames import Frame
from krang_hw.protocol import Side
from krang_hw.startup import K_I, K_P, SWITCHING_FREQUENCY, DriveConstants
from replay.engine import Replay
from replay.logs import read_log
from replay.startup_scan import logged_constants
from tests.unit.drive_log import DRIVE_AND_TURN, T0, record, write_log

NODES = {Side.LEFT: 0x20, Side.RIGHT: 0x21}
SCS_UPLOAD_2_BYTES, SCS_UPLOAD_4_BYTES = 0x4B, 0x43


def _answer(node: int, key: tuple[int, int], value: int, n: int = 2) -> Frame:
    cs = SCS_UPLOAD_2_BYTES if n == 2 else SCS_UPLOAD_4_BYTES
    return Frame(sdo_tx_id(node), SDO.pack(cs, *key, value.to_bytes(4, "little")))


def _position(node: int) -> Frame:
    return Frame(pdo_id(node, Pdo.POSITION), b"\x27\x00\x00\x00\x00\x00")


def test_the_scan_takes_each_drives_complete_answers_only() -> None:
    left = [_answer(0x20, K_P, 450), _answer(0x20, SWITCHING_FREQUENCY, 16 * 65536, 4),
            _answer(0x20, K_I, 2)]
    right_incomplete = [_answer(0x21, K_P, 450), _answer(0x21, K_I, 1)]
    garbage = Frame(sdo_tx_id(0x21), b"\x4b\x00")  # too short for an SDO frame: skipped
    frames = [*left, garbage, *right_incomplete,
              *[_position(n) for _ in range(10) for n in NODES.values()]]
    assert logged_constants(frames, NODES) == {Side.LEFT: DriveConstants(450, 16000.0, 2)}
    # a mid-stream log: feedback from the first frame, no answers
    assert logged_constants([_position(n) for _ in range(5000) for n in NODES.values()],
                            NODES) == {}


def test_the_scan_stops_once_feedback_flows() -> None:
    """Answers long after both drives' feedback began belong to no start-up of this log's
    beginning (a later SDO read by a tool): not taken."""
    late = [_answer(0x20, K_P, 450), _answer(0x20, SWITCHING_FREQUENCY, 16 * 65536, 4),
            _answer(0x20, K_I, 2)]
    feedback = [_position(n) for _ in range(3000) for n in NODES.values()]
    assert logged_constants([*feedback, *late], NODES) == {}


@pytest.fixture(scope="module")
def powerup(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, np.ndarray]:
    """5 s of driving on drives tuned to a 45 A peak current (k_p 450: the configuration
    says 600), logged from their start-up on."""
    drives = dataclasses.replace(DriveTrain.reference(), k_p=450)
    lines, truth = record(5.0, DRIVE_AND_TURN, seed=3, drives=drives, with_startup=True)
    d = tmp_path_factory.mktemp("powerup")
    return write_log(d / "powerup.log", lines), truth


def _efficiency(log: Path) -> float:
    """The drive-train efficiency η (state 12) the filter ends with, replayed as the CLI
    does: with the constants of the log's start-up when it has one."""
    frames = [lf.frame for lf in read_log(log)]
    rep = Replay(KrangConfig.default(), constants=logged_constants(frames, NODES) or None)
    rep.run(read_log(log))
    return float(rep.feed.ekf.x[12])


def test_a_powerup_log_is_read_with_its_drives_constants(
        powerup: tuple[Path, np.ndarray], tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    log, _ = powerup
    assert main(["replay", str(log), "--csv", str(tmp_path / "own.csv"), "-q"]) == 0
    err = capsys.readouterr().err
    assert "left drive: constants from the log's start-up {'k_p': 450" in err
    assert "right drive: constants from the log's start-up {'k_p': 450" in err
    # the same log with the start-up cut away: the configuration's k_p 600 reads every
    # current 600/450 times too large, and the filter hides that as a lower efficiency
    cut = write_log(tmp_path / "cut.log", [ln for ln in log.read_text().splitlines()
                                           if float(ln[1:ln.index(")")]) >= T0])
    assert main(["replay", str(cut), "--csv", str(tmp_path / "cut.csv"), "-q"]) == 0
    assert "no start-up in the log for the left and right drives" in capsys.readouterr().err
    plant_eta = DriveTrain.reference().efficiency_plant
    eta_own, eta_cut = _efficiency(log), _efficiency(cut)
    print(f"η: {eta_own:.3f} with the log's constants, {eta_cut:.3f} with the "
          f"configuration's (the plant's {plant_eta})")
    assert abs(eta_own - plant_eta) < 0.02
    assert abs(eta_cut - plant_eta * 450 / 600) < 0.02
