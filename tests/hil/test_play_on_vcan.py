"""`krang play` → `krang run --listen` on real SocketCAN, two processes and the kernel between
them: a recorded drive played onto vcan0 reaches the listening daemon frame for frame, in
order; the daemon sends nothing; its estimates are what `krang replay` of its own log gives,
bit for bit.

The guest may run Python 20-40x slower than the host: the log is played 4 x ``hil_scale``
times slower than recorded (about 250 frames/s under TCG), or the daemon falls behind and
the kernel drops frames from its full socket buffer (at 1,000 frames/s it got half)."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from krang_hw.app.config import KrangConfig
from replay.engine import Replay
from replay.logs import daemon_log_info, read_log
from tests.hil.test_daemon_on_vcan import wait_for
from tests.unit.drive_log import DRIVE_AND_TURN, record, write_log

pytestmark = pytest.mark.hil


def test_a_played_log_feeds_the_listening_daemon(vcan_channel: str, tmp_path: Path,
                                                 hil_scale: float) -> None:
    lines, _ = record(0.8, DRIVE_AND_TURN, seed=7)
    log = write_log(tmp_path / "drive.log", lines[len(lines) // 2:])  # moving, mid-stream
    want = [(lf.frame.can_id, lf.frame.data.hex()) for lf in read_log(log)]
    logs = tmp_path / "logs"
    daemon = subprocess.Popen([sys.executable, "-m", "krang_hw.cli", "run", "--listen",
                               "--channel", vcan_channel, "--no-zenoh", "--quiet",
                               "--log-dir", str(logs)])
    try:
        # the daemon is up when its log has its first health records
        wait_for(lambda: any(f.stat().st_size > 3000 for f in logs.glob("*.mcap")),
                 60 * hil_scale, "the listening daemon's log")
        time.sleep(0.5 * hil_scale)
        play = subprocess.run([sys.executable, "-m", "krang_hw.cli", "play", str(log),
                               "--channel", vcan_channel, "--speed", f"{0.25 / hil_scale}"],
                              capture_output=True, text=True, timeout=120 * hil_scale)
        assert play.returncode == 0, play.stderr
        time.sleep(0.5 * hil_scale)
    finally:
        daemon.send_signal(signal.SIGINT)
        daemon.wait(timeout=30 * hil_scale)
    assert daemon.returncode == 0
    (f,) = list(logs.glob("*.mcap"))
    with f.open("rb") as fh:
        reader = make_reader(fh)
        got, states, sent = [], [], 0
        for _, ch, m in reader.iter_messages(log_time_order=False):
            if ch.topic == "/can/rx":
                d = json.loads(m.data)
                got.append((d["id"], d["data"]))
            elif ch.topic == "/can/tx":
                sent += 1
            elif ch.topic == "/state":
                states.append(json.loads(m.data))
    assert sent == 0
    first_diff = next((i for i, (a, b) in enumerate(zip(got, want, strict=False)) if a != b),
                      min(len(got), len(want)))
    # every frame, in order, nothing else on the bus
    assert got == want, f"{len(got)} of {len(want)} frames; first difference at {first_diff}"
    info = daemon_log_info(f)
    assert info is not None and info.config_toml is not None
    rep = Replay(KrangConfig.loads(info.config_toml), start=str(info.start_mode),
                 constants=info.drive_constants(), begin_seq=info.begin_seq)
    rows = []
    rep.run(read_log(f), on_row=rows.append)
    assert len(rows) == len(states) > 100
    # the same bits. Played slowed by the guest's time scale the log is no longer physical:
    # at 1/12 of its speed the filter once diverged to NaN, in the daemon and in the replay
    # alike; now both restart it in flight at the same frames, and no state is null
    for row, st in zip(rows, states, strict=True):
        online = [st[k] for k in ("x", "psi", "phi", "xdot", "psidot", "phidot")]
        assert None not in online, st
        assert np.array_equal(online, row.state), (online, row.state)
