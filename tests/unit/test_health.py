"""The daemon's health measurements (krang_hw/app/health.py)."""

from __future__ import annotations

import os

import numpy as np
import pytest

from krang_hw.app.health import CpuMonitor, Latency


def test_latency_percentiles_are_numpys_over_the_last_window() -> None:
    rng = np.random.default_rng(1)
    for n in (1, 2, 3, 100, 9_999, 10_000, 25_000):
        lat = Latency(keep=10_000, every_s=0.0)
        xs = rng.exponential(1e-3, n)
        for x in xs:
            lat.add(float(x))
        last = xs[-10_000:]
        p = lat.percentiles()
        assert np.allclose([p["p50"], p["p99"]], np.percentile(last, [50, 99]), rtol=1e-12,
                           atol=0.0)
        assert p["max"] == last.max()
        assert p["n"] == n
    assert Latency().percentiles() == {"p50": None, "p99": None, "max": None, "n": 0}


@pytest.mark.skipif(not os.path.isdir("/proc/self/task"), reason="per thread: Linux /proc")
def test_the_thread_split_is_read_once_per_window_and_held() -> None:
    cpu = CpuMonitor(threads_every_s=3600.0)
    a = cpu.snapshot()
    assert a["threads"] == {}  # no window completed yet
    cpu = CpuMonitor(threads_every_s=0.0)
    sum(i * i for i in range(200_000))  # some CPU on this thread
    b = cpu.snapshot()
    assert b["percent"] > 0.0
    assert "MainThread" in b["threads"]


def test_percentiles_are_held_between_computations() -> None:
    lat = Latency(every_s=3600.0)
    lat.add(1.0)
    first = lat.percentiles()
    lat.add(5.0)
    held = lat.percentiles()
    assert held["p50"] == first["p50"] == 1.0  # held
    assert held["n"] == 2  # the count is always the current one
