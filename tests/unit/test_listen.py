"""`krang run --listen` on a recorded drive put onto a bus by `krang play`: the daemon, which
sends nothing and starts in motion, estimates what `krang replay` of the same log does.
The frames reach the daemon stamped anew (the player's timing, a few hundred µs of thread
jitter), so the two agree within that timing's effect, not bit for bit."""

from __future__ import annotations

import json
import math
import threading
import time
from pathlib import Path

import can
import numpy as np
import pytest
from mcap.reader import make_reader

from krang_hw.app.config import KrangConfig
from krang_hw.app.daemon import Daemon, DaemonOptions
from replay.engine import Replay
from replay.logs import read_log
from replay.play import play
from tests.unit.drive_log import DRIVE_AND_TURN, record, write_log


@pytest.fixture(scope="module")
def played(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Daemon]:
    d = tmp_path_factory.mktemp("listen")
    lines, _ = record(3.0, DRIVE_AND_TURN, seed=5)
    log = write_log(d / "drive.log", lines[len(lines) // 3:])  # from 1 s on: moving
    ch = f"listen-{time.monotonic_ns()}"
    cfg = KrangConfig.default()
    cfg.tables["bus"].update(interface="virtual", channel=ch)
    daemon = Daemon(cfg, DaemonOptions(listen=True, zenoh=False, log_dir=str(d / "logs")))
    daemon.open()
    loop = threading.Thread(target=daemon._loop)
    loop.start()
    tx = can.Bus(interface="virtual", channel=ch)
    counts = play(tx, read_log(log))
    time.sleep(0.3)
    tx.shutdown()
    # a torque command to a listening daemon: refused, never on the bus
    daemon.on_command("cmd/torque", json.dumps({"seq": 1, "tau_l": 1.0, "tau_r": 1.0}).encode())
    daemon.stop_requested.set()
    loop.join(5.0)
    daemon.close()
    assert counts["sent"] == len(lines) - len(lines) // 3
    assert daemon.log is not None
    return log, daemon.log.files[0], daemon


def test_nothing_is_sent_and_commands_are_refused(played: tuple[Path, Path, Daemon]) -> None:
    _, mcap, daemon = played
    with mcap.open("rb") as fh:
        topics = [ch.topic for _, ch, _ in make_reader(fh).iter_messages()]
    assert "/can/tx" not in topics and topics.count("/can/rx") > 10_000
    assert daemon.gate.counts["listen_only"] == 1 and daemon.gate.counts["accepted"] == 0
    assert any("listen-only" in r for r in daemon.rejections)


def test_the_listening_daemon_estimates_as_replay_does(played: tuple[Path, Path, Daemon]
                                                       ) -> None:
    log, mcap, daemon = played
    with mcap.open("rb") as fh:
        states = [json.loads(m.data) for _, _, m in
                  make_reader(fh).iter_messages(topics=["/state"])]
    rep = Replay()
    rows = []
    rep.run(read_log(log), on_row=rows.append)
    assert daemon.pipe is not None and daemon.pipe.est is not None
    assert daemon.pipe.est.feed.start_kind == rep.feed.start_kind == "flying"
    assert len(states) == pytest.approx(len(rows), abs=5)
    # aligned by their order (the n-th IMU update of each), from 0.2 s on (both converged)
    n = min(len(states), len(rows))
    d = np.array([[states[i][k] for k in ("phi", "xdot", "psidot")] for i in range(n)])
    r = np.array([[rows[i].state[j] for j in (2, 3, 4)] for i in range(n)])
    diff = np.abs(d - r)[200:]
    # in one process with the daemon the player's frames come 1-2 ms late (σ), up to 20 ms
    # at a GIL hand-off: that is what separates the two (measured: φ 0.02° RMS, 0.14° max)
    rms = np.sqrt(np.mean(diff**2, axis=0))
    assert rms[0] < math.radians(0.05), math.degrees(rms[0])
    assert diff[:, 0].max() < math.radians(0.3), math.degrees(diff[:, 0].max())
    assert rms[1] < 0.01 and rms[2] < 0.02, rms


def test_replaying_the_listening_daemons_log_reproduces_it(played: tuple[Path, Path, Daemon]
                                                          ) -> None:
    """What the daemon estimated from the frames as it received them, replay reproduces
    from its MCAP log bit for bit."""
    _, mcap, _ = played
    from replay.logs import daemon_log_info

    info = daemon_log_info(mcap)
    assert info is not None and info.config_toml is not None and info.start_mode == "flying"
    rep = Replay(KrangConfig.loads(info.config_toml), start=info.start_mode,
                 constants=info.drive_constants(), begin_seq=info.begin_seq)
    rows = []
    rep.run(read_log(mcap), on_row=rows.append)
    with mcap.open("rb") as fh:
        states = [json.loads(m.data) for _, _, m in
                  make_reader(fh).iter_messages(topics=["/state"], log_time_order=False)]
    assert len(rows) == len(states) > 1000
    for row, st in zip(rows, states, strict=True):
        assert [st[k] for k in ("x", "psi", "phi", "xdot", "psidot", "phidot")] == \
            row.state.tolist()

