"""Bus timing on a shared bus: arbitration by identifier, frame lengths, host jitter."""

from __future__ import annotations

import numpy as np
import pytest

from krang_hw.bus_timing import arbitrate, frame_bits_worst, host_stamps

US = 1e-6


def test_the_lowest_id_wins_and_frames_queue_behind_each_other() -> None:
    # three frames ready at once: 0x2E3 (6 B), 0x040 (8 B), 0x050 (8 B)
    done, free = arbitrate([(0x2E3, 6, 0.0), (0x040, 8, 0.0), (0x050, 8, 0.0)])
    b8, b6 = frame_bits_worst(8) * US, frame_bits_worst(6) * US
    assert done[1] == pytest.approx(b8)  # the DMU's rate frame first
    assert done[2] == pytest.approx(2 * b8)
    assert done[0] == pytest.approx(2 * b8 + b6)  # the drive's TPDO waited for both
    assert free == pytest.approx(done[0])


def test_a_busy_bus_delays_a_frame_that_is_ready_later() -> None:
    done, _ = arbitrate([(0x040, 8, 0.0), (0x020, 2, 10 * US)])
    # 0x020 has priority but arrives during 0x040's transmission: it waits for the end
    assert done[1] == pytest.approx(done[0] + frame_bits_worst(2) * US)
    done, _ = arbitrate([(0x040, 8, 0.0)], bus_free_at=1e-3)
    assert done[0] == pytest.approx(1e-3 + frame_bits_worst(8) * US)


def test_host_jitter_only_delays() -> None:
    rng = np.random.default_rng(0)
    done = list(np.linspace(0, 1, 1000))
    st = host_stamps(done, 20 * US, rng)
    d = np.array(st) - np.array(done)
    assert d.min() >= 0 and 10 * US < d.mean() < 25 * US
