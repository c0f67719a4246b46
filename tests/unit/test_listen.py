"""`krang run --listen --foxglove` on a recorded drive put onto a bus by `krang play`: the
daemon, which sends nothing and starts in motion, estimates what `krang replay` of the same
log does, and a Foxglove WebSocket client sees its state live, as the log has it.
The player runs in a process of its own on a socket-pair bus, as it would beside a daemon
on the robot; the frames reach the daemon stamped anew (by the player, when it sends
them), so the two agree within that timing's effect, not bit for bit. (In one process the
player's thread stalled for up to 30 ms behind the daemon's, a host no robot should be.)"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import socket
import struct
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from krang_hw.app.config import KrangConfig
from krang_hw.app.daemon import Daemon, DaemonOptions
from krang_hw.pair_bus import PairBus
from replay.engine import Replay
from replay.logs import read_log
from replay.play import play
from tests.unit.drive_log import DRIVE_AND_TURN, record, write_log


class _Viewer:
    """A Foxglove WebSocket client (the protocol's JSON ops and binary message frames):
    subscribes to every channel advertised and keeps what arrives, per topic."""

    def __init__(self, port: int) -> None:
        from websockets.sync.client import connect

        self._conn = connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"])
        self.ws = self._conn.__enter__()  # left in close()
        self.channels: dict[str, dict] = {}
        self.by_sub: dict[int, str] = {}
        self.got: dict[str, list[bytes]] = {}
        while len(self.channels) < 4:
            op = json.loads(self.ws.recv(timeout=5))
            for c in op.get("channels", []) if op["op"] == "advertise" else []:
                self.channels[c["topic"]] = c
        subs = [{"id": i, "channelId": c["id"]} for i, c in enumerate(self.channels.values())]
        self.by_sub = {i: t for i, t in enumerate(self.channels)}
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            for m in self.ws:
                if isinstance(m, bytes) and m[:1] == b"\x01":  # message data
                    (sub,) = struct.unpack_from("<I", m, 1)
                    self.got.setdefault(self.by_sub[sub], []).append(m[13:])
        except Exception:  # closed
            pass

    def close(self) -> None:
        self._conn.__exit__(None, None, None)
        self._thread.join(5)


def _play(sock: socket.socket, log: Path, done: mp.Queue) -> None:
    """The player's process: the log onto its end of the socket pair, at the log's pace."""
    bus = PairBus(sock, "player")
    done.put(play(bus, read_log(log)))
    bus.shutdown()


@pytest.fixture(scope="module")
def played(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Daemon]:
    d = tmp_path_factory.mktemp("listen")
    lines, _ = record(3.0, DRIVE_AND_TURN, seed=5)
    log = write_log(d / "drive.log", lines[len(lines) // 3:])  # from 1 s on: moving
    ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    for sk in (ours, theirs):  # room for a daemon that is behind for a moment: no frame lost
        sk.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 22)
        sk.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    daemon = Daemon(KrangConfig.default(), DaemonOptions(
        listen=True, zenoh=False, log_dir=str(d / "logs"), bus=PairBus(ours, "listen"),
        foxglove_port=0))
    daemon.open()
    viewer = _Viewer(daemon.live.port)
    loop = threading.Thread(target=daemon._loop)
    loop.start()
    ctx = mp.get_context("spawn")
    done = ctx.Queue()
    player = ctx.Process(target=_play, args=(theirs, log, done))
    player.start()
    counts = done.get(timeout=60)
    player.join(10)
    theirs.close()
    time.sleep(0.3)
    viewer.close()
    # a torque command to a listening daemon: refused, never on the bus
    daemon.on_command("cmd/torque", json.dumps({"seq": 1, "tau_l": 1.0, "tau_r": 1.0}).encode())
    daemon.stop_requested.set()
    loop.join(5.0)
    daemon.close()
    assert counts["sent"] == len(lines) - len(lines) // 3
    assert daemon.log is not None
    daemon.viewer = viewer  # type: ignore[attr-defined]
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
    feed = daemon.pipe.est.feed
    assert feed.start_kind == rep.feed.start_kind == "flying"
    assert abs(len(states) - len(rows)) <= 5  # one per IMU sample
    # aligned in time: the played stamps are the log's shifted by when the play began
    with mcap.open("rb") as fh:
        first_rx = next(json.loads(m.data)["t"] for _, _, m in
                        make_reader(fh).iter_messages(topics=["/can/rx"]))
    t_log0 = next(iter(read_log(log))).frame.timestamp
    t_rows = np.array([r.t_frame for r in rows]) - t_log0
    t_states = np.array([st["t"] for st in states]) - first_rx
    keep = t_states > 0.2  # both converged
    d = np.array([[st[k] for k in ("phi", "xdot", "psidot")] for st in states])[keep]
    r = np.column_stack([np.interp(t_states[keep], t_rows, [row.state[j] for row in rows])
                         for j in (2, 3, 4)])
    diff = np.abs(d - r)
    # the player stamps each frame when it was due (replay.play): the stamps are the log's
    # shifted, whatever the host's load did to the sends, and only their rounding at the
    # shift separates the two
    rms = np.sqrt(np.mean(diff**2, axis=0))
    ekf = feed.ekf
    assert rms[0] < math.radians(1e-6), math.degrees(rms[0])
    assert rms[1] < 1e-6 and rms[2] < 1e-6, (rms, ekf.slips, feed.counts)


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



def test_foxglove_sees_the_state_live_as_the_log_has_it(played: tuple[Path, Path, Daemon]
                                                        ) -> None:
    _, mcap, daemon = played
    viewer = daemon.viewer  # type: ignore[attr-defined]
    for topic, c in viewer.channels.items():
        assert c["encoding"] == "json" and c["schemaEncoding"] == "jsonschema", topic
        assert json.loads(c["schema"])["title"].startswith("krang."), topic
    assert set(viewer.channels) == {"/state", "/sensors/wheels", "/sensors/imu", "/health"}
    with mcap.open("rb") as fh:
        logged = [bytes(m.data) for _, _, m in
                  make_reader(fh).iter_messages(topics=["/state"], log_time_order=False)]
    live = viewer.got.get("/state", [])
    assert len(live) > 0.95 * len(logged)
    assert set(live) <= set(logged)  # the very messages the log has
    assert viewer.got.get("/health") and viewer.got.get("/sensors/imu")
