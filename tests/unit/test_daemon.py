"""``krang run --sim`` end to end, in this process (the virtual Krang in its child process on
the socket-pair bus): a real zenoh session with access control, the reference LQR as a zenoh
client, an unauthorized session, bad commands, the MCAP log read back and replayed."""

from __future__ import annotations

import ast
import json
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from mcap.reader import make_reader

from krang_hw.amc_codec import parse_current_command
from krang_hw.app.config import KrangConfig
from krang_hw.app.daemon import Daemon, DaemonOptions
from krang_hw.frames import Frame

ROOT = Path(__file__).resolve().parents[2]


# The pipeline at a fifth of the robot's rates (DMU 200 Hz, Timer 1 every 5 ms, one command
# per state), and the latching liveness deadlines of a HIL guest at scale 1: these tests are
# about what goes through (ACL, bad commands, the log, replay, shutdown), not whether a
# shared host gives the daemon its 55 % of a core on time (bench/bench_daemon.py measures
# that). At 1 kHz, a CI host with two busy neighbours kept the daemon 60-150 ms behind its
# frames: the LQR went unstable and the robot fell, or a 50-ms pause latched the path as a
# lost drive and every command after it was refused.
RUN_S = 4.0  # s the robot balances after the filter starts (about 800 states)
RATES = """[drives]
tpdo_period_ms = 5
[imu]
rate_hz = 200.0
[commands]
rate_hz = 200.0
[imu_bus]
stall_s = 0.25
[limits]
drive_timeout_s = 0.25
"""


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _client(port: int, user: str, password: str) -> zenoh.Session:
    c = zenoh.Config()
    c.insert_json5("mode", '"client"')
    c.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("transport/auth/usrpwd", json.dumps({"user": user, "password": password}))
    return zenoh.open(c)


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> dict:
    tmp = tmp_path_factory.mktemp("daemon")
    port = _port()
    users = tmp / "users.txt"
    users.write_text("controller:ctl-pw\nviewer:view-pw\nkrang:krang-pw\n")
    acl = (ROOT / "docs/zenoh/krang-acl.json5").read_text()
    acl = acl.replace("/etc/krang/zenoh-users.txt", str(users)).replace(
        "tcp/0.0.0.0:7447", f"tcp/127.0.0.1:{port}").replace('"krang-secret"', '"krang-pw"')
    (tmp / "acl.json5").write_text(acl)
    cfg = KrangConfig.loads(f'[zenoh]\nconfig_file = "{tmp / "acl.json5"}"\n'
                            f'[log]\ndir = "{tmp / "logs"}"\nflush_s = 0.2\n' + RATES)
    d = Daemon(cfg, DaemonOptions(sim=True))
    d.open()
    loop = threading.Thread(target=d._loop, daemon=True)
    loop.start()
    health_before = d.health()  # the filter not started yet
    viewer = _client(port, "viewer", "view-pw")
    # the controller is `krang control` in its own process, answering every state, and the
    # viewer keeps the payloads and parses them at the end: with the controller in this
    # process and a parse per state, the three shared one GIL and the daemon fell behind
    raw_states: list[bytes] = []
    sub = viewer.declare_subscriber("krang/state",
                                    lambda s: raw_states.append(s.payload.to_bytes()))
    (tmp / "ctl.toml").write_text(
        f'[zenoh]\nmode = "client"\nconnect = ["tcp/127.0.0.1:{port}"]\n'
        'multicast_scouting = false\nusername = "controller"\npassword = "ctl-pw"\n')
    ctl = subprocess.Popen([sys.executable, "-m", "krang_hw.cli", "control", "--config",
                            str(tmp / "ctl.toml"), "--course", "stand", "--every", "1",
                            "--duration", "60"], stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 20
    while (not d.pipe.est.feed.initialized) and time.monotonic() < deadline:
        time.sleep(0.05)
    t_start = time.monotonic()
    intruder_puts = 0
    while time.monotonic() - t_start < RUN_S:
        # the viewer may read but not command: none of these may reach the daemon
        viewer.put("krang/cmd/torque", json.dumps({"seq": 10**9 + intruder_puts,
                                                   "tau_l": 50.0, "tau_r": 50.0}).encode())
        viewer.put("krang/cmd/reset", b"{}")
        intruder_puts += 1
        time.sleep(0.02)
    ctl.terminate()  # SIGTERM: it closes its session and prints its counts
    _, err = ctl.communicate(timeout=30)
    ctl_counts = ast.literal_eval(err.strip().splitlines()[-1].split("krang control: ", 1)[1])
    time.sleep(0.3)  # the last commands in flight
    accepted_before_bad = d.gate.counts["accepted"]
    for payload in (b"\x00\xffnot json", b'{"seq": 1}', b'{"seq": 2, "tau_l": NaN, "tau_r": 0}',
                    b'{"seq": 3, "tau_l": 1e9, "tau_r": 0}', b'{"seq": "4", "tau_l": 0, '
                    b'"tau_r": 0}', b'{"seq": 1, "tau_l": 1.0, "tau_r": 1.0}'):
        d.on_command("cmd/torque", payload)
    counts = dict(d.gate.counts)
    torque_counts = dict(d.driver.proto.torque.counts)
    health = d.health()
    d.stop_requested.set()
    loop.join(timeout=5)
    d.close()
    sub.undeclare()
    viewer.close()
    states = [json.loads(b) for b in raw_states]
    return {"daemon": d, "states": states, "counts": counts, "torque": torque_counts,
            "health": health, "health_before": health_before, "intruder_puts": intruder_puts,
            "ctl": ctl_counts,
            "accepted_before_bad": accepted_before_bad, "files": d.log.files}


def test_state_is_published_and_the_robot_balances(run: dict) -> None:
    st = run["states"]
    # (the counts at half the nominal rate: a loaded host makes the simulator skip steps)
    assert len(st) > 400
    assert {"t", "stamp_ns", "x", "phi", "sigma_phidot", "torque_source", "ok"} <= set(st[-1])
    # it stands: a fallen robot lies at about 60 degrees; on a host with both cores busy
    # beside the test, the loop's delay let it sway to 4-5 degrees and back
    h = run["health"]
    said = {"latency_s": h["latency_s"], "stamp_latency_s": h["stamp_latency_s"],
            "torque": run["torque"], "ctl": run["ctl"], "states": len(st)}
    assert max(abs(s["phi"]) for s in st) < np.radians(10), said
    assert run["ctl"]["commands"] > 400 and run["ctl"]["start_requests"] >= 1
    # the controller's commands went through the torque path (not a robot that merely
    # stood at its equilibrium)
    assert run["accepted_before_bad"] > 0.8 * run["ctl"]["commands"]
    assert any(s["torque_source"] == "commanded" for s in st)
    # the latency from each state's frame's arrival, and apart from it the one from its
    # stamp (when the virtual Krang's step was due, before the send): state by state, the
    # second is the first plus the simulator's lag
    assert h["latency_s"]["n"] > 400 and "p99" in h["stamp_latency_s"]
    pipe = run["daemon"].pipe
    lat, stamp = pipe.latency.samples(), pipe.stamp_latency.samples()
    assert len(lat) == len(stamp) > 400
    assert np.all(lat > 0.0)
    # (1 ms for the wall clock, which the stamps are on, slewing against the monotonic
    # clock the simulator paces its steps by)
    assert np.all(stamp >= lat - 1e-3) and np.median(stamp - lat) > 0.0


def test_the_estimators_flags_say_the_same_keys_with_no_filter_running(run: dict) -> None:
    before, after = run["health_before"]["estimator"], run["health"]["estimator"]
    assert not before["initialized"] and after["initialized"]
    assert before["flags"].keys() == after["flags"].keys()
    assert not before["flags"]["ok"] and not before["flags"]["running"]
    assert after["flags"]["running"] and not after["flags"]["restarting"], after["flags"]
    # no step of the host's clock seen where there was none (frame_clock)
    assert after["clock_steps"] == 0 and after["last_clock_step_s"] is None, after
    # the virtual drives and DMU send on the simulated clock: their frames are on schedules
    scheduled = set(after["frame_schedule"]["ids"])
    assert scheduled == {"0x040", "0x050", "0x2E3", "0x2EA"}, after
    assert run["health"]["pipeline"]["health_errors"] == 0


def test_a_failing_health_report_is_counted_and_the_daemon_runs_on(
        capsys: pytest.CaptureFixture[str]) -> None:
    d = Daemon(KrangConfig.loads(""), DaemonOptions(duration_s=0.35))
    d.pipe = type("NoPipe", (), {"last_state": None})()  # type: ignore[assignment]

    def broken() -> dict:
        raise TypeError("a bug in a health field")

    d.health = broken  # type: ignore[method-assign]
    assert d._loop() == 0 and d.exit_reason == "duration"
    assert d.health_errors >= 3  # 10 Hz for 0.35 s: every report tried, none stopped it
    assert capsys.readouterr().err.count("health report failed") == 1


def test_only_the_authorized_controller_commands(run: dict) -> None:
    c = run["counts"]
    assert run["intruder_puts"] > 50
    # every accepted command is the controller's (its seq < 10**9), none of the viewer's got
    # through: they would have been accepted (valid) or out of order, never silently lost
    assert run["accepted_before_bad"] <= run["ctl"]["commands"]
    assert c["out_of_order"] == 1  # only the one deliberate repeat below
    assert c["accepted"] == run["accepted_before_bad"]


def test_bad_commands_are_rejected_counted_and_never_on_the_bus(run: dict) -> None:
    c = run["counts"]
    assert c["malformed"] == 2 and c["non_finite"] == 1 and c["implausible"] == 1
    assert c["wrong_type"] == 1 and c["out_of_order"] == 1
    # only accepted ones reached the path (said on failure: its counts and trip, the drives)
    h = run["health"]
    assert run["torque"]["accepted"] == c["accepted"], (run["torque"], h.get("torque"),
                                                         h.get("drives"), h.get("imu"))
    lim = run["daemon"].config.protocol_config().limits
    for f in run["files"]:
        with f.open("rb") as fh:
            for _, _ch, m in make_reader(fh).iter_messages(topics=["/can/tx"]):
                d = json.loads(m.data)
                if d["id"] in (0x2E2, 0x2E9):
                    _, counts = parse_current_command(Frame(d["id"], bytes.fromhex(d["data"])))
                    amps = abs(counts) * 60.0 / 2**15
                    assert amps <= lim.max_current_a + 0.01
    assert h["commands"]["non_finite"] == 1 and h["commands"]["last_rejections"]


def test_shutdown_zeroes_the_motors_then_finishes_the_log(run: dict) -> None:
    d = run["daemon"]
    times = d.shutdown_times
    assert times["motors_s"] < 1.5 and times["log_s"] < 3.5 and times["zenoh_s"] < 2.0
    (f,) = run["files"]
    with f.open("rb") as fh:
        tx = [json.loads(m.data) for _, _c, m in make_reader(fh).iter_messages(
            topics=["/can/tx"], log_time_order=False)]
    last = tx[-4:]
    assert {t["id"] for t in last[:2]} == {0x2E2, 0x2E9}
    assert all(parse_current_command(Frame(t["id"], bytes.fromhex(t["data"])))[1] == 0
               for t in last[:2])
    assert {t["id"] for t in last[2:]} == {0x620, 0x621}  # controlword Shutdown by SDO


def test_the_log_has_every_topic_with_a_schema_and_the_metadata(run: dict) -> None:
    (f,) = run["files"]
    with f.open("rb") as fh:
        r = make_reader(fh)
        summary = r.get_summary()
        topics = {ch.topic for ch in summary.channels.values()}
        meta = {m.name: m.metadata for m in r.iter_metadata()}
        assert all(s.encoding == "jsonschema" for s in summary.schemas.values())
    assert {"/can/rx", "/can/tx", "/sensors/wheels", "/sensors/imu", "/cmd/torque",
            "/cmd/start", "/state", "/health"} <= topics
    assert {"config", "versions", "git", "estimator", "run"} <= set(meta)
    assert KrangConfig.loads(meta["config"]["toml"]).tables == run["daemon"].config.tables


def test_replaying_the_log_reproduces_the_published_state_bit_for_bit(run: dict) -> None:
    from krang_hw.protocol import Side
    from replay.engine import Replay
    from replay.logs import daemon_log_info, read_log

    (f,) = run["files"]
    info = daemon_log_info(f)
    assert info is not None and info.start_after_seq is not None
    cfg = KrangConfig.loads(info.config_toml)
    constants = info.drive_constants()
    assert constants is not None and set(constants) == {Side.LEFT, Side.RIGHT}
    rep = Replay(cfg, start=info.start_mode, constants=constants,
                 begin_seq=info.begin_seq, start_after_seq=info.start_after_seq)
    rows = []
    rep.run(read_log(f), on_row=rows.append)
    with f.open("rb") as fh:
        logged = [json.loads(m.data) for _, _c, m in make_reader(fh).iter_messages(
            topics=["/state"], log_time_order=False)]
    assert len(rows) == len(logged) > 400
    names = ("x", "psi", "phi", "xdot", "psidot", "phidot")
    for row, s in zip(rows, logged, strict=True):
        assert row.t_frame == s["t"]
        assert row.state.tolist() == [s[n] for n in names]
        assert row.sigma.tolist() == [s[f"sigma_{n}"] for n in names]
        assert row.ok == s["ok"] and row.torque_source == s["torque_source"]
