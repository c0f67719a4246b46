"""What ``krang/health`` measures live: frame rates per COB-ID and the bus load over the last
window, latency percentiles (both sans-I/O: times are given), and the process's CPU per
thread (``CpuMonitor`` reads the clocks and, on Linux, /proc)."""

from __future__ import annotations

import os
import threading
import time

import numpy as np

from krang_hw.bus_timing import frame_bits_worst, load_percent

__all__ = ["BusMonitor", "CpuMonitor", "Latency"]


class BusMonitor:
    """Frames seen per COB-ID and bit times (worst-case stuffing) since the last
    ``snapshot``; the snapshot turns them into rates (Hz) and a load (% of ``bitrate``)."""

    def __init__(self, bitrate: float = 1_000_000.0) -> None:
        self.bitrate = bitrate
        self._counts: dict[int, int] = {}
        self._bits = 0
        self._since: float | None = None
        self.last: dict[str, object] = {"rates_hz": {}, "load_percent": 0.0}
        self._bits_of = [frame_bits_worst(n) for n in range(9)]

    def frame(self, can_id: int, n_data: int) -> None:
        self._counts[can_id] = self._counts.get(can_id, 0) + 1
        self._bits += self._bits_of[min(n_data, 8)]

    def snapshot(self, now: float) -> dict[str, object]:
        """Rates and load since the previous snapshot (``now`` s, monotonic)."""
        if self._since is not None and now > self._since:
            span = now - self._since
            self.last = {
                "rates_hz": {f"0x{cid:03X}": n / span for cid, n in sorted(self._counts.items())},
                "load_percent": load_percent(self._bits, span, self.bitrate),
                "window_s": span,
            }
        self._counts = {}
        self._bits = 0
        self._since = now
        return self.last


class Latency:
    """The last ``keep`` latencies (s): p50, p99, max, count. A ring of floats, so that the
    percentiles cost one partial sort in C (a deque copied into an array and
    ``np.percentile`` took about 1 % of a core in the daemon's main thread, twice); computed
    at most every ``every_s`` of the monotonic clock and held in between (over a window of
    10 s they move slowly, and the sort holds the GIL the CAN thread waits for: 0.3-0.4 ms
    under the daemon's load, 10 times a second, two of them)."""

    def __init__(self, keep: int = 10_000, every_s: float = 1.0) -> None:
        self._v = np.empty(keep)
        self._i = 0
        self.count = 0
        self.every_s = every_s
        self._held: tuple[float, dict[str, float | int | None]] | None = None

    def add(self, seconds: float) -> None:
        self._v[self._i] = seconds
        self._i = (self._i + 1) % self._v.size
        self.count += 1

    def samples(self) -> np.ndarray:
        """The latencies kept (s), oldest first."""
        if self.count < self._v.size:
            return self._v[:self.count].copy()
        return np.roll(self._v, -self._i)

    def percentiles(self) -> dict[str, float | int | None]:
        now = time.monotonic()
        if self._held is not None and now - self._held[0] < self.every_s:
            return {**self._held[1], "n": self.count}
        n = min(self.count, self._v.size)
        if n == 0:
            return {"p50": None, "p99": None, "max": None, "n": 0}
        # the order statistics np.percentile's default (linear) interpolates between
        q = np.array([0.5, 0.99]) * (n - 1)
        lo = np.floor(q).astype(int)
        hi = np.minimum(lo + 1, n - 1)
        a = np.partition(self._v[:n], sorted({*lo.tolist(), *hi.tolist(), n - 1}))
        p50, p99 = a[lo] + (q - lo) * (a[hi] - a[lo])
        out: dict[str, float | int | None] = {"p50": float(p50), "p99": float(p99),
                                              "max": float(a[n - 1]), "n": self.count}
        self._held = (now, out)
        return out


class CpuMonitor:
    """The process's CPU in % of one core since the last ``snapshot``, and per thread (by
    its Python name, from /proc on Linux; empty elsewhere)."""

    def __init__(self, threads_every_s: float = 1.0) -> None:
        """``threads_every_s``: the per-thread split is read this often (from /proc, in
        clock ticks of 10 ms: over a 0.1-s window it would only say 0, 10, 20 %)."""
        self.threads_every_s = threads_every_s
        self._last = (time.monotonic(), time.process_time())
        self._last_threads = (self._last[0], self._threads())
        self._thread_split: dict[str, float] = {}

    @staticmethod
    def _threads() -> dict[str, float]:
        names = {t.native_id: t.name for t in threading.enumerate()}
        out: dict[str, float] = {}
        try:
            tick = os.sysconf("SC_CLK_TCK")
            for tid in os.listdir("/proc/self/task"):
                with open(f"/proc/self/task/{tid}/stat") as f:
                    st = f.read()
                fields = st[st.rindex(")") + 2:].split()
                name = names.get(int(tid), "native")
                out[name] = out.get(name, 0.0) + (int(fields[11]) + int(fields[12])) / tick
        except (OSError, ValueError, IndexError):
            return {}
        return out

    def snapshot(self) -> dict[str, object]:
        now, cpu = time.monotonic(), time.process_time()
        w0, c0 = self._last
        self._last = (now, cpu)
        span = now - w0
        if span <= 0:
            return {"percent": 0.0, "threads": self._thread_split}
        t0, th0 = self._last_threads
        if now - t0 >= self.threads_every_s:
            thr = self._threads()
            self._thread_split = {k: round(100.0 * (v - th0.get(k, 0.0)) / (now - t0), 1)
                                  for k, v in sorted(thr.items())}
            self._last_threads = (now, thr)
        return {"percent": 100.0 * (cpu - c0) / span, "threads": self._thread_split}
