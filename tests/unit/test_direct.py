"""``estimator.direct``: a compiled kernel called through its entry point gives the
dispatcher's results, bit for bit, on the daemon's own kernel."""

from __future__ import annotations

import numpy as np
from numba import njit

from estimator.direct import direct
from krang_hw.app import feed_kernel as fk


@njit(cache=False)
def _axpy(a: float, x: np.ndarray, y: np.ndarray) -> float:
    y += a * x
    return float(y.sum())


def test_the_entry_point_runs_the_dispatchers_machine_code() -> None:
    x, y1, y2 = np.arange(5.0), np.ones(5), np.ones(5)
    fn = direct(_axpy, 0.5, x, y1)
    assert fn is not _axpy
    assert fn(0.5, x, y1) == _axpy(0.5, x, y2)
    assert np.array_equal(y1, y2)


def test_a_plain_function_is_returned_as_it_is() -> None:
    def f(a: float) -> float:
        return a

    assert direct(f, 1.0) is f


def test_the_estimators_ok_flag_agrees_with_its_dispatcher() -> None:
    from krang_hw.app.config import KrangConfig

    feed = KrangConfig.default().estimator_feed(start="flying")
    e = feed.ekf.kernel_arrays()
    ok = direct(fk.ok_flag, e, feed.ff)
    assert bool(ok(e, feed.ff)) == bool(fk.ok_flag(e, feed.ff))
