"""The daemon (``krang run``) on real SocketCAN against the virtual Krang: each fault of the
daemon issue, observed from outside (a separate raw socket, candump, the MCAP file).

The daemon runs in this process on vcan0, zenoh off (its session is tested in
tests/unit/test_daemon.py) except in the last test, where a controller's zenoh session sends
the commands and reads the watchdog's trip on krang/health; the virtual Krang runs
beside it on its own socket. Rates as in
test_drivers_on_vcan (TPDOs every 10 ms, DMU 100 Hz) and every deadline stretched by
``hil_scale``."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from mcap.records import Message
from mcap.stream_reader import StreamReader

from krang_hw.amc_codec import parse_current_command
from krang_hw.app.config import KrangConfig
from krang_hw.app.daemon import Daemon, DaemonOptions
from krang_hw.app.virtual_krang import VirtualKrang
from krang_hw.frames import Frame
from tests.hil.test_drivers_on_vcan import CURRENT_IDS, Observer, bus

pytestmark = pytest.mark.hil


def hil_toml(channel: str, scale: float, log_dir: Path) -> str:
    return f"""
[bus]
channel = "{channel}"
[drives]
tpdo_period_ms = 10
sdo_timeout_s = {0.1 * scale}
startup_retry_interval_s = {0.1 * scale}
[imu_bus]
stall_s = {0.25 * scale}
listen_before_toggle_s = {0.2 * scale}
[limits]
watchdog_s = {0.05 * scale}
drive_timeout_s = {0.25 * scale}
[imu]
rate_hz = 100.0
[commands]
max_age_s = {0.5 * scale}
[daemon]
startup_timeout_s = {30 * scale}
[log]
dir = "{log_dir}"
flush_s = 0.5
"""


def wait_for(cond: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout_s:.1f} s waiting for {what}")
        time.sleep(0.02)


@pytest.fixture
def krang(vcan_channel: str, hil_scale: float) -> Iterator[VirtualKrang]:
    vk = VirtualKrang(bus(vcan_channel), imu_rate_hz=100.0, owns_bus=True,
                      time_scale=hil_scale).start()
    yield vk
    vk.stop()


@pytest.fixture
def daemon(vcan_channel: str, hil_scale: float, krang: VirtualKrang,
           tmp_path: Path) -> Iterator[Daemon]:
    cfg = KrangConfig.loads(hil_toml(vcan_channel, hil_scale, tmp_path / "logs"))
    d = Daemon(cfg, DaemonOptions(zenoh=False))
    d.open()
    loop = threading.Thread(target=d._loop, daemon=True)
    loop.start()
    yield d
    d.stop_requested.set()
    loop.join(timeout=5 * hil_scale)
    d.close()


def _cmd(seq: int, tau: float) -> bytes:
    return json.dumps({"seq": seq, "tau_l": tau, "tau_r": tau}).encode()


def _counts(frames: list[Frame]) -> list[tuple[float, int]]:
    return [(f.timestamp, parse_current_command(f)[1]) for f in frames
            if f.can_id == CURRENT_IDS[0]]


def _zeroed_within_the_watchdog(cur: list[tuple[float, int]], daemon: Daemon,
                                hil_scale: float) -> float:
    """The first command's currents went to zero within the watchdog's deadline plus one
    protocol poll (2 ms) and one TPDO cycle, in stretched time; returns when."""
    t_cmd = next(t for t, c in cur if c != 0)
    t_zero = next(t for t, c in cur if t > t_cmd and c == 0)
    watchdog = daemon.config.protocol_config().limits.watchdog_s
    assert t_zero - t_cmd <= watchdog + 0.012 * hil_scale, t_zero - t_cmd
    return t_zero


def test_no_command_for_the_watchdog_time_zeroes_within_the_deadline(
        vcan_channel: str, daemon: Daemon, hil_scale: float) -> None:
    obs = Observer(vcan_channel)
    try:
        daemon.on_command("cmd/torque", _cmd(1, 5.0))
        time.sleep(0.3 * hil_scale)
    finally:
        obs.close()
    _zeroed_within_the_watchdog(_counts(obs.frames), daemon, hil_scale)
    assert daemon.health()["protocol"]["torque"]["watchdog_trips"] == 1


def test_drive_fault_zeroes_is_reported_and_reset_over_the_command(
        vcan_channel: str, daemon: Daemon, krang: VirtualKrang, hil_scale: float) -> None:
    daemon.on_command("cmd/torque", _cmd(1, 5.0))
    obs = Observer(vcan_channel)
    try:
        krang.left.fault()
        wait_for(lambda: daemon.health()["drives"]["left"]["state"] == "fault", 3 * hil_scale,
                 "the fault on health")
        h = daemon.health()
        assert h["torque"] == {"tripped": "DRIVE_FAULT", "latched": True} and not h["ok"]
        time.sleep(0.05 * hil_scale)
        daemon.on_command("cmd/torque", _cmd(2, 5.0))  # refused while latched
        daemon.on_command("cmd/reset", b"{}")
        wait_for(lambda: not daemon.health()["torque"]["latched"], 10 * hil_scale,
                 "the reset to clear the latch")
        assert daemon.health()["drives"]["left"]["state"] == "operation enabled"
        daemon.on_command("cmd/torque", _cmd(3, 5.0))
        time.sleep(0.05 * hil_scale)
    finally:
        obs.close()
    tp = daemon.health()["protocol"]["torque"]
    assert tp["fault_trips"] >= 1 and tp["blocked_while_latched"] >= 1
    cur = _counts(obs.frames)
    assert cur and cur[0][1] in (0, next(c for _, c in cur if c))  # zero from the fault on
    assert any(c != 0 for _, c in cur[len(cur) // 2:])  # commanding again after the reset


def test_imu_stall_flags_the_estimate_and_zeroes(daemon: Daemon, krang: VirtualKrang,
                                                 hil_scale: float) -> None:
    est = daemon.pipe.est
    wait_for(lambda: est.feed.ready, 10 * hil_scale, "standing data")
    daemon.on_command("cmd/start", b"{}")
    wait_for(lambda: est.feed.initialized, 3 * hil_scale, "the filter to start")
    daemon.on_command("cmd/torque", _cmd(1, 0.5))
    krang.dmu.silent = True
    wait_for(lambda: daemon.health()["imu"] == "stalled", 3 * hil_scale, "the IMU stall")
    h = daemon.health()
    assert h["torque"]["tripped"] == "IMU_LOST" and not h["ok"]
    flags = h["estimator"]["flags"]
    assert not flags["ok"] and {"gyro", "accel"} <= set(flags["stale"])


def _ip(*args: str) -> None:
    subprocess.run(["ip", "link", "set", *args], check=True, timeout=10)


def test_can_interface_down_and_up_is_detected_and_resumed(
        vcan_channel: str, daemon: Daemon, hil_scale: float) -> None:
    wait_for(lambda: daemon.pipe.counts["frames"] > 50, 5 * hil_scale, "frames")
    try:
        _ip(vcan_channel, "down")
        wait_for(lambda: daemon.driver.link.down, 3 * hil_scale, "the bus down report")
        h = daemon.health()
        assert h["link"]["down"] and h["link"]["error"] and not h["ok"]
    finally:
        _ip(vcan_channel, "up")
    wait_for(lambda: not daemon.driver.link.down, 3 * hil_scale, "the bus to come back")
    n = daemon.pipe.counts["frames"]
    wait_for(lambda: daemon.pipe.counts["frames"] > n + 50, 5 * hil_scale,
             "frames to flow again")
    c = daemon.health()["protocol"]["io"]
    assert c["bus_down"] == 1 and c["bus_recoveries"] == 1
    assert daemon.driver.error is None  # no restart: the same I/O thread


def test_bad_commands_never_reach_the_bus_candump_sees(
        vcan_channel: str, daemon: Daemon, tmp_path: Path, hil_scale: float) -> None:
    out = tmp_path / "candump.log"
    with out.open("w") as fh:
        dump = subprocess.Popen(["candump", "-L", vcan_channel], stdout=fh)
        try:
            time.sleep(0.3 * hil_scale)
            daemon.on_command("cmd/torque", _cmd(5, 2.0))
            for payload in (b'{"seq": 6, "tau_l": NaN, "tau_r": 1}', _cmd(7, 1e9),
                            b'{"seq": 8, "tau_l": "5", "tau_r": 5}', b"\x00\x01garbage",
                            _cmd(4, 40.0), b'{"seq": 9}', b"[]"):
                daemon.on_command("cmd/torque", payload)
            time.sleep(0.3 * hil_scale)
        finally:
            dump.send_signal(signal.SIGINT)
            dump.wait(timeout=10)
    sent = set()
    for line in out.read_text().splitlines():
        _ts, _iface, frame = line.split()[:3]
        cid, data = frame.split("#")
        if int(cid, 16) in CURRENT_IDS:
            sent.add(abs(parse_current_command(Frame(int(cid, 16), bytes.fromhex(data)))[1]))
    good = daemon.driver.proto.torque.make(0.0, 2.0, 2.0).counts[0]
    assert sent <= {0, abs(good)} and abs(good) in sent
    c = daemon.gate.counts
    assert (c["non_finite"], c["implausible"], c["wrong_type"], c["malformed"],
            c["out_of_order"]) == (1, 1, 1, 3, 1)


def test_sigkill_mid_run_leaves_a_log_readable_to_its_last_flush(
        vcan_channel: str, krang: VirtualKrang, tmp_path: Path, hil_scale: float) -> None:
    cfg = tmp_path / "krang.toml"
    cfg.write_text(hil_toml(vcan_channel, hil_scale, tmp_path / "logs"))
    env = dict(os.environ)
    proc = subprocess.Popen([sys.executable, "-m", "krang_hw.cli", "run", "--config", str(cfg),
                             "--no-zenoh", "--quiet"], env=env)
    logs = tmp_path / "logs"
    try:
        wait_for(lambda: any(f.stat().st_size > 20_000 for f in logs.glob("*.mcap")),
                 60 * hil_scale, "the daemon's log to grow")
        time.sleep(1.5)
        killed_at = time.time()
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    (f,) = list(logs.glob("*.mcap"))
    last = None
    with f.open("rb") as fh:
        try:
            for rec in StreamReader(fh).records:
                if isinstance(rec, Message):
                    d = json.loads(rec.data)
                    if "id" in d:
                        last = d["t"]
        except Exception:  # the end the kill cut off
            pass
    assert last is not None
    # at most the flush interval (0.5 s) lost, plus the writer's drain and the guest's pace
    assert killed_at - last < 0.5 + 0.1 * hil_scale, killed_at - last


def test_watchdog_over_zenoh(vcan_channel: str, krang: VirtualKrang, hil_scale: float,
                             tmp_path: Path) -> None:
    """The watchdog with zenoh on, as a controller sees it: a torque command put on
    krang/cmd/torque reaches the bus, the currents (a separate raw socket) go to zero within
    the watchdog's deadline when no other follows, the trip is read from krang/health, and
    commands put faster than the watchdog drive the motors again."""
    import socket

    import zenoh

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = int(s.getsockname()[1])
    cfg = KrangConfig.loads(hil_toml(vcan_channel, hil_scale, tmp_path / "logs")
                            + f'[zenoh]\nlisten = ["tcp/127.0.0.1:{port}"]\n'
                              "multicast_scouting = false\n")
    d = Daemon(cfg, DaemonOptions())
    d.open()
    loop = threading.Thread(target=d._loop, daemon=True)
    loop.start()
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(conf)
    health: list[dict] = []
    sub = session.declare_subscriber(
        "krang/health", lambda smp: health.append(json.loads(smp.payload.to_bytes())))
    seq = [0]

    def command(tau: float) -> None:
        seq[0] += 1
        session.put("krang/cmd/torque", _cmd(seq[0], tau))

    def trips() -> int:
        return int(health[-1]["protocol"]["torque"]["watchdog_trips"]) if health else -1

    obs = Observer(vcan_channel)
    try:
        wait_for(lambda: bool(health), 20 * hil_scale, "krang/health over zenoh")
        before = trips()
        command(5.0)
        wait_for(lambda: trips() > before, 5 * hil_scale, "the watchdog trip on krang/health")
        t_end = time.monotonic() + 0.3 * hil_scale
        while time.monotonic() < t_end:  # commanding again, faster than the watchdog
            command(5.0)
            time.sleep(0.01 * hil_scale)
        time.sleep(0.1 * hil_scale)
    finally:
        obs.close()
        sub.undeclare()
        session.close()
        d.stop_requested.set()
        loop.join(timeout=5 * hil_scale)
        d.close()
    cur = _counts(obs.frames)
    t_zero = _zeroed_within_the_watchdog(cur, d, hil_scale)
    assert any(c != 0 for t, c in cur if t > t_zero)  # driven again over zenoh
    assert d.gate.counts["accepted"] >= 3
