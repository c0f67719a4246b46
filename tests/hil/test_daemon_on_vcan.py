"""The daemon (``krang run``) on real SocketCAN against the virtual Krang: each fault of the
daemon issue, observed from outside (a separate raw socket, candump, the MCAP file) with
zenoh on, as on the robot: a controller's zenoh session (client, TCP on loopback) puts the
commands on krang/cmd/* and reads what the daemon says on krang/health.

The daemon runs in this process on vcan0 (in the SIGKILL test, as ``krang run`` in its
own); the virtual Krang runs beside it on its own socket. Rates as in
test_drivers_on_vcan (TPDOs every 10 ms, DMU 100 Hz) and every deadline stretched by
``hil_scale``."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh
from mcap.records import Message
from mcap.stream_reader import StreamReader

from krang_hw.amc_codec import parse_current_command
from krang_hw.app.config import KrangConfig
from krang_hw.app.daemon import Daemon, DaemonOptions
from krang_hw.app.virtual_krang import VirtualKrang
from krang_hw.frames import Frame
from tests.hil.test_drivers_on_vcan import CURRENT_IDS, Observer, bus

pytestmark = pytest.mark.hil


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def hil_toml(channel: str, scale: float, log_dir: Path, zenoh_port: int,
             zenoh_role: str = "listen") -> str:
    """``zenoh_role``: the daemon's session "listen"s on the port or "connect"s to it."""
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
toggle_wait_s = {0.2 * scale}
[limits]
watchdog_s = {0.05 * scale}
drive_timeout_s = {0.25 * scale}
[imu]
rate_hz = 100.0
[estimator]
# the guest's slowed world: frames {scale}× further apart than the bus sends them
restart_after_gap_s = {0.1 * scale}
torque_stale_s = {0.05 * scale}
[commands]
max_age_s = {0.5 * scale}
[daemon]
startup_timeout_s = {30 * scale}
[log]
dir = "{log_dir}"
flush_s = 0.5
[zenoh]
{zenoh_role} = ["tcp/127.0.0.1:{zenoh_port}"]
multicast_scouting = false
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
    # said with a failure (pytest shows a failed test's teardown output): steps the
    # host's scheduling made the simulator skip, their periodic frames lost
    print(f"virtual Krang: {vk.counters}")


class Controller:
    """A controller's zenoh session: puts on krang/cmd/*, the daemon's krang/health as
    received. ``listen``: it listens on the port (peer) and the daemon connects, so that it
    can open before a daemon in the same process (opening a session holds this process's
    GIL long enough, in the emulated guest, for a running daemon's drives to time out);
    else it connects to the daemon's port (client)."""

    def __init__(self, port: int, listen: bool = False) -> None:
        conf = zenoh.Config()
        endpoints = json.dumps([f"tcp/127.0.0.1:{port}"])
        if listen:
            conf.insert_json5("mode", '"peer"')
            conf.insert_json5("listen/endpoints", endpoints)
        else:
            conf.insert_json5("mode", '"client"')
            conf.insert_json5("connect/endpoints", endpoints)
        conf.insert_json5("scouting/multicast/enabled", "false")
        self.session = zenoh.open(conf)
        self.healths: list[dict[str, Any]] = []
        self._sub = self.session.declare_subscriber(
            "krang/health", lambda smp: self.healths.append(json.loads(smp.payload.to_bytes())))
        self.seq = 0

    def put(self, name: str, payload: bytes) -> None:
        self.session.put(f"krang/{name}", payload)

    def torque(self, tau: float) -> None:
        self.seq += 1
        self.put("cmd/torque", _cmd(self.seq, tau))

    @property
    def health(self) -> dict[str, Any]:
        return self.healths[-1] if self.healths else {}

    def wait_health(self, cond: Callable[[dict[str, Any]], bool], timeout_s: float,
                    what: str) -> dict[str, Any]:
        """The first krang/health from now on for which ``cond`` holds."""
        n, deadline = len(self.healths), time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for h in self.healths[n:]:
                if cond(h):
                    return h
            time.sleep(0.02)
        last = self.health
        pytest.fail(f"timed out after {timeout_s:.1f} s waiting for {what} on krang/health "
                    f"({len(self.healths) - n} received; the last: commands "
                    f"{last.get('commands')}, torque {last.get('protocol', {}).get('torque')})")

    def close(self) -> None:
        self._sub.undeclare()
        self.session.close()


@pytest.fixture
def zenoh_port() -> int:
    return free_port()


@pytest.fixture
def controller(zenoh_port: int) -> Iterator[Controller]:
    c = Controller(zenoh_port, listen=True)
    yield c
    c.close()


@pytest.fixture
def daemon(vcan_channel: str, hil_scale: float, krang: VirtualKrang, zenoh_port: int,
           controller: Controller, tmp_path: Path) -> Iterator[Daemon]:
    cfg = KrangConfig.loads(hil_toml(vcan_channel, hil_scale, tmp_path / "logs", zenoh_port,
                                     "connect"))
    d = Daemon(cfg, DaemonOptions())
    d.open()
    loop = threading.Thread(target=d._loop, daemon=True)
    loop.start()
    yield d
    d.stop_requested.set()
    loop.join(timeout=5 * hil_scale)
    if d.driver is not None:  # said with a failure: the drives' failed start-up attempts
        for side, drive in d.driver.proto.drives.items():
            print(f"{side.value} drive: start-up {drive.startup.state.value}, "
                  f"{drive.startup.history[-5:]}")
    d.close()


@pytest.fixture
def ctl(daemon: Daemon, controller: Controller, hil_scale: float) -> Controller:
    """The controller once the daemon's health reaches it, with the torque path clear."""
    controller.wait_health(lambda h: not h["torque"]["latched"], 20 * hil_scale,
                           "the daemon running, its torque path clear")
    return controller


def _cmd(seq: int, tau: float) -> bytes:
    return json.dumps({"seq": seq, "tau_l": tau, "tau_r": tau}).encode()


def _counts(frames: list[Frame]) -> list[tuple[float, int]]:
    return [(f.timestamp, parse_current_command(f)[1]) for f in frames
            if f.can_id == CURRENT_IDS[0]]


def _timeline(cur: list[tuple[float, int]]) -> str:
    """The currents on the bus as runs of one value: what a failed assertion shows."""
    runs: list[list[float]] = []
    for t, c in cur:
        if runs and runs[-1][0] == c:
            runs[-1][2], runs[-1][3] = t, runs[-1][3] + 1
        else:
            runs.append([c, t, t, 1])
    t0 = cur[0][0] if cur else 0.0
    return f"{len(cur)} current frames: " + ", ".join(
        f"{c:g} x{n:g} ({a - t0:.3f}-{b - t0:.3f} s)" for c, a, b, n in runs)


def _zeroed_within_the_watchdog(cur: list[tuple[float, int]], daemon: Daemon,
                                hil_scale: float, tp: dict[str, float]) -> float:
    """The first command's currents went to zero on the bus past its watchdog deadline, and
    no later than the trip's zero frames left the daemon (``watchdog_sent_late_ms``: the
    deadline to the return of their send, on the daemon's clock). Between them lies the
    host's scheduling of the I/O thread, the GIL included: the poll's lateness (13 and 77 ms
    once each in an emulated guest on a loaded CI host) and the send after it (30 ms once).
    The trip came at the first poll past the deadline: its lateness is within the gap from
    the poll before it, however late the host let that poll be. Returns when, on the bus."""
    late_ms, gap_ms = tp["watchdog_late_ms"], tp["watchdog_poll_gap_ms"]
    sent_ms = tp["watchdog_sent_late_ms"]
    t_cmd = next(t for t, c in cur if c != 0)
    t_zero = next(t for t, c in cur if t > t_cmd and c == 0)
    watchdog = daemon.config.protocol_config().limits.watchdog_s
    print(f"\nwatchdog: zero on the bus {(t_zero - t_cmd - watchdog) * 1e3:.1f} ms after the "
          f"{watchdog * 1e3:.0f} ms deadline, the poll {late_ms:.1f} ms late, "
          f"{gap_ms:.1f} ms after the one before, sent {sent_ms:.1f} ms late")
    assert 0.0 <= late_ms <= gap_ms, (late_ms, gap_ms)
    assert late_ms <= sent_ms, (late_ms, sent_ms)
    assert watchdog - 0.002 * hil_scale <= t_zero - t_cmd, t_zero - t_cmd
    # the bus stamps the command after the daemon took it and the zero before its send
    # returned: only the two clocks' reading (a few µs) may add
    assert t_zero - t_cmd <= watchdog + sent_ms * 1e-3 + 0.001, (t_zero - t_cmd, sent_ms)
    return t_zero


def test_no_command_for_the_watchdog_time_zeroes_within_the_deadline(
        vcan_channel: str, daemon: Daemon, ctl: Controller, hil_scale: float) -> None:
    """A torque command put on krang/cmd/torque reaches the bus; with no other, the currents
    (a separate raw socket) go to zero within the watchdog's deadline and the trip shows on
    krang/health; commands put faster than the watchdog then drive the motors again."""
    # one command and its trip first, not timed: in the emulated guest the daemon's first
    # command over zenoh once came 14 ms (unscaled) late; natively it is 51.5 ms like the
    # next ones (50 ms watchdog)
    ctl.torque(5.0)
    ctl.wait_health(lambda h: h["protocol"]["torque"]["watchdog_trips"] >= 1, 5 * hil_scale,
                    "the first watchdog trip")
    time.sleep(0.1 * hil_scale)
    obs = Observer(vcan_channel, CURRENT_IDS)
    try:
        before = ctl.health["protocol"]["torque"]["watchdog_trips"]
        ctl.torque(5.0)
        h = ctl.wait_health(lambda h: h["protocol"]["torque"]["watchdog_trips"] > before,
                            5 * hil_scale, "the watchdog trip")
        tp = h["protocol"]["torque"]
        t_end = time.monotonic() + 0.3 * hil_scale
        while time.monotonic() < t_end:
            ctl.torque(5.0)
            time.sleep(0.01 * hil_scale)
        time.sleep(0.1 * hil_scale)
    finally:
        obs.close()
    cur = _counts(obs.frames)
    t_zero = _zeroed_within_the_watchdog(cur, daemon, hil_scale, tp)
    assert any(c != 0 for t, c in cur if t > t_zero)  # driven again over zenoh
    assert daemon.gate.counts["accepted"] >= 4


def test_drive_fault_zeroes_is_reported_and_reset_over_the_command(
        vcan_channel: str, daemon: Daemon, ctl: Controller, krang: VirtualKrang,
        hil_scale: float) -> None:
    ctl.torque(5.0)
    wait_for(lambda: daemon.gate.counts["accepted"] == 1, 3 * hil_scale, "the command")
    obs = Observer(vcan_channel, CURRENT_IDS)
    try:
        krang.left.fault()
        # the latch holds until the reset (the drive's own state may come and go meanwhile)
        h = ctl.wait_health(lambda h: h["torque"] == {"tripped": "DRIVE_FAULT",
                                                      "latched": True,
                                                      "latched_by": "DRIVE_FAULT"},
                            3 * hil_scale, "the drive fault")
        assert not h["ok"] and h["protocol"]["torque"]["fault_trips"] >= 1
        t_latched = time.time()
        ctl.torque(5.0)  # refused while latched
        wait_for(lambda: daemon.driver.proto.torque.counts["blocked_while_latched"] >= 1,
                 3 * hil_scale, "the command refused while latched")
        t_reset = time.time()
        ctl.put("cmd/reset", b"{}")
        h = ctl.wait_health(lambda h: not h["torque"]["latched"], 10 * hil_scale,
                            "the reset clearing the latch")
        assert h["drives"]["left"]["state"] == "operation enabled"
        ctl.torque(5.0)
        time.sleep(0.05 * hil_scale)
        wait_for(lambda: daemon.gate.counts["accepted"] == 3, 3 * hil_scale, "the commands")
        time.sleep(0.05 * hil_scale)
    finally:
        obs.close()
    assert ctl.health["protocol"]["torque"]["blocked_while_latched"] >= 1
    cur = _counts(obs.frames)
    # by the frames' kernel stamps: only zeros while latched, the refused command included;
    # the command after the reset on the bus (a count-based split of the frames failed
    # whenever the watchdog's zeros after it outnumbered the latch's)
    assert any(c == 0 for t, c in cur if t < t_reset), _timeline(cur)  # the trip's zeros
    assert all(c == 0 for t, c in cur if t_latched <= t < t_reset), _timeline(cur)
    assert any(c != 0 for t, c in cur if t >= t_reset), _timeline(cur)


def test_imu_stall_flags_the_estimate_and_zeroes(daemon: Daemon, ctl: Controller,
                                                 krang: VirtualKrang, hil_scale: float) -> None:
    ctl.wait_health(lambda h: h["estimator"]["ready"], 10 * hil_scale, "standing data")
    ctl.put("cmd/start", b"{}")
    ctl.wait_health(lambda h: h["estimator"]["initialized"], 3 * hil_scale,
                    "the filter's start")
    # each sensor's running NIS, with the band a consistent filter's falls in (the daemon's
    # sensors: the IMU's two and each wheel's encoder)
    used = {"gyro", "accel", "encoder_left", "encoder_right"}
    h = ctl.wait_health(lambda h: used <= set(h["estimator"]["nis"]), 3 * hil_scale,
                        "the running NIS")
    for v in h["estimator"]["nis"].values():
        assert v["mean"] >= 0.0 and v["updates"] >= 1.0 and v["band_low"] < v["band_high"]
    ctl.torque(0.5)
    wait_for(lambda: daemon.gate.counts["accepted"] == 1, 3 * hil_scale, "the command")
    krang.dmu.silent = True
    h = ctl.wait_health(lambda h: h["imu"] == "stalled", 3 * hil_scale, "the IMU stall")
    assert h["torque"]["tripped"] == "IMU_LOST" and not h["ok"]
    flags = h["estimator"]["flags"]
    assert not flags["ok"] and {"gyro", "accel"} <= set(flags["stale"])


def _ip(*args: str) -> None:
    subprocess.run(["ip", "link", "set", *args], check=True, timeout=10)


def test_can_interface_down_and_up_is_detected_and_resumed(
        vcan_channel: str, daemon: Daemon, ctl: Controller, hil_scale: float) -> None:
    wait_for(lambda: daemon.pipe.counts["frames"] > 50, 5 * hil_scale, "frames")
    try:
        _ip(vcan_channel, "down")
        h = ctl.wait_health(lambda h: h["link"]["down"], 3 * hil_scale, "the bus down")
        assert h["link"]["error"] and not h["ok"]
    finally:
        _ip(vcan_channel, "up")
    ctl.wait_health(lambda h: not h["link"]["down"], 3 * hil_scale, "the bus back up")
    n = daemon.pipe.counts["frames"]
    wait_for(lambda: daemon.pipe.counts["frames"] > n + 50, 5 * hil_scale,
             "frames to flow again")
    h = ctl.wait_health(lambda h: h["protocol"]["io"]["bus_recoveries"] == 1, 3 * hil_scale,
                        "the recovery counted")
    assert h["protocol"]["io"]["bus_down"] == 1
    assert daemon.driver.error is None  # no restart: the same I/O thread


def test_bad_commands_never_reach_the_bus_candump_sees(
        vcan_channel: str, daemon: Daemon, ctl: Controller, tmp_path: Path,
        hil_scale: float) -> None:
    out = tmp_path / "candump.log"
    bad = (b'{"seq": 6, "tau_l": NaN, "tau_r": 1}', _cmd(7, 1e9),
           b'{"seq": 8, "tau_l": "5", "tau_r": 5}', b"\x00\x01garbage", _cmd(4, 40.0),
           b'{"seq": 9}', b"[]")
    with out.open("w") as fh:
        dump = subprocess.Popen(["candump", "-L", vcan_channel], stdout=fh)
        try:
            time.sleep(0.3 * hil_scale)
            ctl.put("cmd/torque", _cmd(5, 2.0))
            for payload in bad:
                ctl.put("cmd/torque", payload)
            h = ctl.wait_health(lambda h: sum(h["commands"][k] for k in (
                "accepted", "non_finite", "implausible", "wrong_type", "malformed",
                "out_of_order")) == 1 + len(bad), 5 * hil_scale, "every command counted")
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
    assert sent <= {0, abs(good)} and abs(good) in sent, (
        sent, h["torque"], h["protocol"]["torque"], h["drives"], h["imu"])
    c = h["commands"]
    assert (c["accepted"], c["non_finite"], c["implausible"], c["wrong_type"], c["malformed"],
            c["out_of_order"]) == (1, 1, 1, 1, 3, 1)
    assert len(c["last_rejections"]) == 5  # the newest reasons, said on health


def test_sigkill_mid_run_leaves_a_log_readable_to_its_last_flush(
        vcan_channel: str, krang: VirtualKrang, tmp_path: Path, hil_scale: float) -> None:
    """``krang run`` with zenoh on, a controller's session reading its state, killed."""
    port = free_port()
    cfg = tmp_path / "krang.toml"
    cfg.write_text(hil_toml(vcan_channel, hil_scale, tmp_path / "logs", port))
    env = dict(os.environ)
    proc = subprocess.Popen([sys.executable, "-m", "krang_hw.cli", "run", "--config", str(cfg),
                             "--quiet"], env=env)
    logs = tmp_path / "logs"
    ctl = None
    try:
        wait_for(lambda: any(f.stat().st_size > 20_000 for f in logs.glob("*.mcap")),
                 60 * hil_scale, "the daemon's log to grow")
        ctl = Controller(port)
        wait_for(lambda: bool(ctl.healths), 20 * hil_scale, "krang/health over zenoh")
        time.sleep(1.5)
        killed_at = time.time()
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
        if ctl is not None:
            ctl.close()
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
