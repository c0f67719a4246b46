"""The daemon's cost, natively, in one run:

1. Live: ``krang run --sim`` (the virtual Krang in its child process) with the reference LQR as a
   zenoh client (``krang control``, 500 Hz), for ``--seconds``: the daemon process's CPU per second
   of robot time (and by thread), frame → zenoh-put latency of the state (p50, p99, max), frames/s
   and drops, MCAP bytes per minute — read from its own ``/health``. The latency runs from the
   frame's arrival at the daemon's socket (the virtual device's send: what a kernel stamps a frame
   with), so it holds the time the frame waited there for the busy daemon; "reception → put" starts
   when the daemon's thread took it; "stamp → put" from the frame's stamp, the instant its step was
   due, adds the simulator's own lag (a Python loop on a loaded host, sending late). Twice: the CAN
   I/O thread on the normal scheduler (the baseline), then SCHED_FIFO (``[daemon] rt_priority``,
   ``--rt-priority``; needs root or CAP_SYS_NICE).
2. Per frame, on the frames that run logged: the project's ``Pipeline`` (one frame order,
   fast JSON writers, the MCAP writer's deque) beside the straightforward pipeline
   (``json.dumps`` of a dict per message, a ``queue.Queue`` to the MCAP writer thread), both
   with the same EKF and decode, publishing into a no-op: µs of CPU per frame.
3. The same pipeline back to back and at the bus's pace (asleep until each millisecond's
   frames are due): on a shared virtual machine waking costs more than the work (2.4× here),
   and the live daemon wakes 1,000 times a second.

    python bench/bench_daemon.py [--seconds 20] [--rt-priority 50]

Targets (the daemon issue): latency p99 ≤ 1 ms, the daemon ≤ 50% of one core.
"""

from __future__ import annotations

import argparse
import json
import queue
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from krang_hw.app import messages
from krang_hw.app.config import KrangConfig
from krang_hw.app.daemon import Pipeline
from krang_hw.app.mcap_log import McapLog
from krang_hw.protocol import Side
from krang_hw.startup import DriveConstants
from replay.logs import read_log


def live(seconds: float, out: Path, rt_priority: int = 0) -> Path:
    from krang_hw.app.demo import _free_port

    port = _free_port()
    cfg = out / "bench.toml"
    cfg.write_text(f'[zenoh]\nlisten = ["tcp/127.0.0.1:{port}"]\nmulticast_scouting = false\n'
                   f'[log]\ndir = "{out / "logs"}"\n[daemon]\nrt_priority = {rt_priority}\n')
    ctl = out / "ctl.toml"
    ctl.write_text(f'[zenoh]\nmode = "client"\nconnect = ["tcp/127.0.0.1:{port}"]\n'
                   "multicast_scouting = false\n")
    krang = [sys.executable, "-m", "krang_hw.cli"]
    d = subprocess.Popen([*krang, "run", "--sim", "--config", str(cfg), "--duration",
                          str(seconds + 3), "--quiet"])
    time.sleep(1.0)
    c = subprocess.Popen([*krang, "control", "--config", str(ctl), "--course", "stand",
                          "--every", "2", "--duration", str(seconds + 20)],
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    d.wait(timeout=seconds + 120)
    c.terminate()
    c.wait(timeout=10)
    (f,) = sorted((out / "logs").glob("*.mcap"))
    with f.open("rb") as fh:
        hs = [json.loads(m.data) for _, _c, m in make_reader(fh).iter_messages(
            topics=["/health"])]
    run = [h for h in hs if (h.get("estimator") or {}).get("initialized")][:-2]
    cpu = np.array([h["cpu"]["percent"] for h in run[2:]])
    rates = np.array([sum(h["bus"]["rates_hz"].values()) for h in run[2:]])
    last = run[-1]
    lat = last["latency_s"]
    span = run[-1]["uptime_s"] - run[0]["uptime_s"]
    log = last["log"]
    print(f"live, {span:.0f} s of robot time (krang run --sim + krang control at 500 Hz; "
          f"CAN thread: {last['io_scheduler']}):")
    print(f"  daemon CPU            {np.median(cpu):5.1f}% of one core (median of 10 Hz "
          f"samples; p90 {np.percentile(cpu, 90):.1f}%)")
    # per thread (the health's split, read once a second): which one to look at first
    names = sorted({k for h in run[2:] for k in h["cpu"].get("threads", {})})
    split = {k: float(np.median([h["cpu"]["threads"].get(k, 0.0) for h in run[2:]]))
             for k in names}
    top = sorted(split.items(), key=lambda kv: -kv[1])[:5]
    print("  by thread             " + ", ".join(f"{k} {v:.1f}%" for k, v in top)
          + "  (median; 'native': zenoh's and foxglove's own threads)")
    def line(name: str, q: dict, what: str) -> None:
        print(f"  {name:21s} p50 {q['p50'] * 1e3:.2f} ms  p99 {q['p99'] * 1e3:.2f} ms  max "
              f"{q['max'] * 1e3:.2f} ms  ({what})")

    line("frame → zenoh put", lat, f"{lat['n']} states; from the frame's arrival")
    line("reception → put", last["processing_s"], "from the daemon's thread taking it")
    line("stamp → put", last["stamp_latency_s"], "from when the sim's step was due")
    print(f"  frames                {np.median(rates):.0f}/s; dropped: log "
          f"{log['dropped_full'] + log['dropped_error']}, zenoh "
          f"{last['zenoh'].get('put_errors', 0)}; late EKF samples "
          f"{last['estimator']['late_dropped']}")
    print(f"  MCAP                  {f.stat().st_size / (hs[-1]['uptime_s'] / 60) / 1e6:.1f} "
          f"MB per minute ({log['written']} records)")
    return f


class NaivePipeline(Pipeline):
    """The straightforward version: every message a dict through ``json.dumps``, a
    ``queue.Queue`` to the writer thread."""

    def frame(self, f, direction):  # type: ignore[no-untyped-def]
        with self.lock:
            seq = self.seq
            self.seq += 1
            self.bus.frame(f.can_id, len(f.data))
            self._q.put((f"can/{direction}", json.dumps(
                messages.can_frame(f.timestamp, f.can_id, f.data, seq)).encode()))
            step = self.est.frame(f)
            for ev in step.events:  # the sensors, as dicts through json.dumps
                self._q.put(("sensors", json.dumps({
                    "t": getattr(ev, "t", 0.0), "kind": type(ev).__name__,
                    "value": getattr(ev, "value", None)}).encode()))
            if step.imu_update:
                e = self.est.estimate()
                msg = messages.state(e.t, e.state, e.sigma, e.torque_source, self.est.ok(),
                                     time.time_ns())
                data = json.dumps(msg).encode()
                self.publish("state", data, f.timestamp)
                self._q.put(("state", data))


def per_frame(log: Path) -> None:
    import gc

    frames = [lf for lf in read_log(log)]
    gc.collect()
    gc.freeze()  # as the daemon does: no full collection over the 160,000 frames held here
    cfg = KrangConfig.default()
    c = DriveConstants(600, 20000.0, 1)
    results = {}
    for name in ("straightforward", "project"):
        with tempfile.TemporaryDirectory() as tmp:
            if name == "project":
                mlog = McapLog(tmp).start()
                pipe = Pipeline(cfg, mlog, lambda *a: None)
            else:
                pipe = NaivePipeline(cfg, None, lambda *a: None)
                pipe._q = queue.Queue(maxsize=50_000)
                stop = threading.Event()
                fh = (Path(tmp) / "naive.mcap").open("wb")
                writer = Writer(fh, compression=CompressionType.ZSTD)
                writer.start()
                sid = writer.register_schema("any", "jsonschema", b"{}")
                channels: dict[str, int] = {}

                def drain(q=pipe._q, stop=stop, w=writer, channels=channels,
                          sid=sid) -> None:
                    while not stop.is_set() or not q.empty():
                        try:
                            topic, data = q.get(timeout=0.01)
                        except queue.Empty:
                            continue
                        ch = channels.get(topic)
                        if ch is None:
                            ch = channels[topic] = w.register_channel(f"/{topic}", "json", sid)
                        w.add_message(ch, log_time=0, data=data, publish_time=0)
                th = threading.Thread(target=drain, daemon=True)
                th.start()
            pipe.begin({Side.LEFT: c, Side.RIGHT: c}, "flying")
            t0, w0 = time.process_time(), time.perf_counter()
            for lf in frames:
                pipe.frame(lf.frame, "tx" if lf.tx else "rx")
            if name == "project":
                mlog.close()
            else:
                stop.set()
                th.join()
                writer.finish()
                fh.close()
            results[name] = ((time.process_time() - t0) / len(frames) * 1e6,
                             (time.perf_counter() - w0) / len(frames) * 1e6)
    print(f"per frame, {len(frames)} frames of that run (decode + EKF + log + publish):")
    for name, (cpu, wall) in results.items():
        print(f"  {name:16s} {cpu:6.1f} µs CPU per frame ({wall:.1f} µs wall)")
    paced(frames[:30_000], cfg, c)


def paced(frames: list, cfg: KrangConfig, c: DriveConstants) -> None:
    """The project's pipeline (no log, no zenoh) on the same frames back to back, then at
    the log's own cadence: asleep until each millisecond's frames are due, as the daemon
    is between the bus's bursts. The difference is what waking costs on this machine
    (caches that others used meanwhile), which the live daemon pays 1,000 times a second."""
    def run(pace: bool) -> float:
        pipe = Pipeline(cfg, None, lambda *a: None)
        pipe.begin({Side.LEFT: c, Side.RIGHT: c}, "flying")
        t_log0, w0 = frames[0].frame.timestamp, time.perf_counter()
        c0 = time.thread_time()
        for lf in frames:
            if pace:
                ahead = (lf.frame.timestamp - t_log0) - (time.perf_counter() - w0)
                if ahead > 1e-4:
                    time.sleep(ahead)
            pipe.frame(lf.frame, "tx" if lf.tx else "rx")
        return (time.thread_time() - c0) / len(frames) * 1e6

    warm, cold = run(False), run(True)
    print(f"the pipeline without log and zenoh, {len(frames)} frames:")
    print(f"  back to back     {warm:6.1f} µs CPU per frame")
    print(f"  at the bus's pace {cold:5.1f} µs CPU per frame (asleep between the bursts, "
          f"as live: {cold / warm:.1f}×)")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--rt-priority", type=int, default=50,
                    help="[daemon] rt_priority of the live run, after a baseline run on the "
                         "normal scheduler (0: only that one; refused without root or "
                         "CAP_SYS_NICE, as the run says)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        if args.rt_priority:  # the baseline: the same run on the normal scheduler
            with tempfile.TemporaryDirectory() as base:
                live(args.seconds, Path(base), 0)
        f = live(args.seconds, Path(tmp), args.rt_priority)
        per_frame(f)
    return 0


if __name__ == "__main__":
    sys.exit(main())
