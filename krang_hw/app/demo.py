"""``krang demo`` (``make demo``): the real pipeline, as on the robot. Two processes talk over
zenoh on the loopback: ``krang run --sim`` (the daemon with the virtual Krang behind
python-can's virtual bus) and ``krang control`` (the reference LQR as a separate client).
They drive a scripted course of about 20 s with a shove; then the MCAP log is read back and
summarized: the estimate against the simulator's truth, rates, drops, watchdog trips, and a
plot. ``krang demo --scenarios`` runs the in-process scenario library instead.
"""

from __future__ import annotations

import json
import math
import os
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["read_run", "run_pipeline_demo"]

KEEP_RUNS = 3  # the demo's logs kept from earlier runs (demo-out/logs)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def read_run(path: Path) -> dict[str, Any]:
    """The demo-relevant channels of a daemon MCAP log, as arrays and the last health."""
    from mcap.reader import make_reader

    states: list[list[float]] = []
    truth: list[list[float]] = []
    cmds = {"accepted": 0, "rejected": 0}
    health: list[dict[str, Any]] = []
    torque: list[tuple[float, float, float]] = []
    fields = ("x", "psi", "phi", "xdot", "psidot", "phidot")
    with path.open("rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages(
                topics=["/state", "/sim/truth", "/health", "/cmd/torque"]):
            d = json.loads(message.data)
            if channel.topic == "/state":
                states.append([d["t"], *(d[k] for k in fields), d["sigma_phi"]])
            elif channel.topic == "/sim/truth":
                truth.append([d["t"], *(d[k] for k in fields)])
            elif channel.topic == "/health":
                health.append(d)
            elif d.get("accepted"):
                cmds["accepted"] += 1
                torque.append((d["stamp_ns"] / 1e9, d["tau_l"], d["tau_r"]))
            else:
                cmds["rejected"] += 1
    return {"state": np.array(states, dtype=float), "truth": np.array(truth, dtype=float),
            "health": health,
            "commands": cmds, "torque": np.array(torque)}


def _plot(run: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s, tr, tq = run["state"], run["truth"], run["torque"]
    t0 = s[0, 0]
    n = min(len(s), len(tr))
    fig, ax = plt.subplots(4, 1, figsize=(11, 10), sharex=True)
    ts = s[:, 0] - t0
    ax[0].plot(ts, np.degrees(s[:, 3]), label="φ EKF")
    ax[0].plot(tr[:n, 0] - t0, np.degrees(tr[:n, 3]), "--", label="φ truth")
    ax[0].fill_between(ts, np.degrees(s[:, 3] - 2 * s[:, 7]), np.degrees(s[:, 3] + 2 * s[:, 7]),
                       alpha=0.3, label="±2σ")
    ax[0].set_ylabel("pitch φ [°]")
    ax[1].plot(ts, s[:, 4], label="ẋ EKF [m/s]")
    ax[1].plot(tr[:n, 0] - t0, tr[:n, 4], "--", label="ẋ truth")
    ax[1].plot(ts, s[:, 5], label="ψ̇ EKF [rad/s]")
    ax[1].plot(tr[:n, 0] - t0, tr[:n, 5], "--", label="ψ̇ truth")
    ax[2].plot(ts, 1e3 * (s[:n, 3] - tr[:n, 3]), label="φ error [mrad]")
    ax[2].plot(ts, 1e3 * 2 * s[:, 7], ":", label="2σ_φ [mrad]")
    if len(tq):
        ax[3].plot(tq[:, 0] - t0, tq[:, 1], label="τ_L")
        ax[3].plot(tq[:, 0] - t0, tq[:, 2], label="τ_R")
    ax[3].set_ylabel("torque command [N·m]")
    ax[3].set_xlabel("t [s] (frame clock, from the first estimate)")
    for a in ax:
        a.grid(alpha=0.3)
        a.legend(fontsize=8, loc="upper right")
    fig.suptitle("krang run --sim + krang control over zenoh: EKF vs the simulator's truth")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def run_pipeline_demo(out_dir: str | Path = "demo-out", duration_s: float = 24.0,
                      quiet: bool = False) -> int:
    out = Path(out_dir).resolve()
    logs = out / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    # the last few runs' logs stay (a run that went wrong can be replayed after the next
    # one), older ones go: 15 MB a run
    for old in sorted(logs.glob("*.mcap"))[:-KEEP_RUNS]:
        old.unlink()
    before = set(logs.glob("*.mcap"))
    port = _free_port()
    cfg_path = out / "demo.toml"
    cfg_path.write_text(
        "# krang demo: the daemon listens on the loopback, the controller connects\n"
        f'[zenoh]\nprefix = "krang"\nlisten = ["tcp/127.0.0.1:{port}"]\n'
        "multicast_scouting = false\n"
        f'[log]\ndir = "{logs}"\n'
        "# the drives' and the DMU's liveness deadlines 0.15 s instead of the robot's 0.05 s:\n"
        "# a simulation on a shared machine pauses now and then (every frame of the\n"
        "# simulator 40-70 ms late at once), and at 0.05 s such a pause latched the torque\n"
        "# path as a lost IMU in 9 of 29 runs and the robot fell; the\n"
        "# torque watchdog stays at 0.05 s\n"
        "[limits]\ndrive_timeout_s = 0.15\n[imu_bus]\nstall_s = 0.15\n")
    ctl_path = out / "demo-controller.toml"
    ctl_path.write_text(f'[zenoh]\nmode = "client"\nconnect = ["tcp/127.0.0.1:{port}"]\n'
                        "multicast_scouting = false\n")
    krang = [sys.executable, "-m", "krang_hw.cli"]
    env = dict(os.environ)
    course = os.environ.get("KRANG_DEMO_COURSE", "demo")
    daemon_cmd = [*krang, "run", "--sim", "--config", str(cfg_path), "--duration",
                  str(duration_s), "--sim-push", "19.0:0.2:60:0"]
    if quiet:
        daemon_cmd.append("--quiet")
    print(f"krang demo: {' '.join(daemon_cmd[2:])}\n            krang control --config "
          f"{ctl_path} --every 2 (the reference LQR at 500 Hz, a separate zenoh client)",
          file=sys.stderr)
    t0 = time.monotonic()
    daemon = subprocess.Popen(daemon_cmd, env=env)
    time.sleep(1.0)  # the daemon's zenoh listener first
    ctl = subprocess.Popen([*krang, "control", "--config", str(ctl_path), "--course", course,
                            "--every", "2", "--duration",
                            str(duration_s + 30)], env=env, stdout=subprocess.DEVNULL)
    try:
        rc = daemon.wait(timeout=duration_s + 120)
    except subprocess.TimeoutExpired:
        daemon.terminate()
        rc = daemon.wait(timeout=10)
    finally:
        ctl.terminate()
        try:
            ctl.wait(timeout=10)
        except subprocess.TimeoutExpired:
            ctl.kill()
    wall = time.monotonic() - t0
    files = sorted(set(logs.glob("*.mcap")) - before)  # this run's
    if rc != 0 or not files:
        print(f"krang demo: the daemon exited with {rc}; see the lines above", file=sys.stderr)
        return 1
    run = read_run(files[-1])
    s, tr, hs = run["state"], run["truth"], run["health"]
    if len(s) < 100 or len(tr) < 100 or not hs:
        print(f"krang demo: only {len(s)} estimates were published: the controller never "
              "started the run (is zenoh on the loopback blocked?)", file=sys.stderr)
        return 1
    # the run ends with the daemon's shutdown (zero current: the robot falls): the summary
    # covers the course up to 0.5 s before the last estimate, the rates a mid-run health
    h_mid, h = hs[len(hs) // 2], hs[-1]
    n = min(len(s), len(tr))
    n = max(1, int(np.searchsorted(s[:n, 0], s[n - 1, 0] - 0.5)))
    err = s[:n, 1:7] - tr[:n, 1:7]
    rmse = np.sqrt(np.mean(err ** 2, axis=0))
    span = s[-1, 0] - s[0, 0]
    png = out / "demo.png"
    _plot(run, png)
    tp = h.get("protocol", {}).get("torque", {})
    shutdown = 1 if (h.get("torque") or {}).get("tripped") == "SHUTDOWN" else 0
    lat = h.get("latency_s", {})
    stamp = h.get("stamp_latency_s", {})
    log = h.get("log", {})
    fallen = bool(np.max(np.abs(tr[:n, 3])) > math.radians(30))
    bus = h_mid.get("bus", {})
    rows = [
        ("estimates published", f"{len(s)} over {span:.1f} s ({len(s) / span:.0f} Hz)"),
        ("φ RMSE vs truth", f"{math.degrees(rmse[2]):.4f}°  (max |φ| "
                            f"{math.degrees(np.max(np.abs(tr[:n, 3]))):.2f}°)"),
        ("ẋ RMSE / ψ̇ RMSE", f"{rmse[3] * 100:.2f} cm/s / {rmse[4]:.4f} rad/s"),
        ("x, ψ at the end", f"EKF {s[n - 1, 1]:+.4f} m {s[n - 1, 2]:+.4f} rad, truth "
                            f"{tr[n - 1, 1]:+.4f} m {tr[n - 1, 2]:+.4f} rad (both at the "
                            "summary's end)"),
        ("torque commands", f"{run['commands']['accepted']} accepted, "
                            f"{run['commands']['rejected']} rejected"),
        ("bus (mid-run)", f"{sum(bus.get('rates_hz', {}).values()):.0f} frames/s, load "
                          f"{bus.get('load_percent', 0):.1f}% (budget "
                          f"{h_mid.get('bus_budget_percent', 0):.1f}%)"),
        ("daemon CPU (mid-run)", f"{h_mid.get('cpu', {}).get('percent', 0):.0f}% of a core"),
        ("watchdog trips / fault trips", f"{tp.get('watchdog_trips', 0)} / "
                                         f"{tp.get('fault_trips', 0) - shutdown} (and the "
                                         "shutdown's zero)"),
        ("frame → zenoh latency", "-" if lat.get("p50") is None else
         f"p50 {lat['p50'] * 1e3:.2f} ms, p99 {lat['p99'] * 1e3:.2f} ms, max "
         f"{lat['max'] * 1e3:.2f} ms (from its arrival)"),
        ("  from its stamp", "-" if stamp.get("p50") is None else
         f"p50 {stamp['p50'] * 1e3:.2f} ms, p99 {stamp['p99'] * 1e3:.2f} ms (the step's due "
         "instant: adds the simulator's lag)"),
        ("MCAP", f"{files[-1]} ({files[-1].stat().st_size / 1e6:.1f} MB, "
                 f"{log.get('written', 0)} records, "
                 f"{log.get('dropped_full', 0) + log.get('dropped_error', 0)} dropped)"),
        ("plot", str(png)),
        ("wall time", f"{wall:.1f} s"),
    ]
    width = max(len(k) for k, _ in rows)
    print("\nkrang demo — the real pipeline (krang run --sim + krang control over zenoh)")
    for k, v in rows:
        print(f"  {k:<{width}}  {v}")
    cpu = h_mid.get("cpu", {}).get("percent", 0)
    if cpu > 80 or (lat.get("p99") or 0) > 0.01:
        # the three processes (daemon, virtual Krang, controller) share this machine: on one
        # that has too little for them, the states reach the controller late
        print(f"\nThis machine is short of CPU for the three processes (daemon {cpu:.0f}% of a "
              f"core, frame → put p99 {(lat.get('p99') or 0) * 1e3:.0f} ms): the robot's "
              "daemon has its machine to itself; close other work, or see docs/results.md "
              "for the daemon's measured cost.")
    print(f"\nOpen the log in Foxglove (every channel has a JSON schema), or: krang replay "
          f"{files[-1]} --report {out / 'report'}")
    return 1 if fallen else 0
