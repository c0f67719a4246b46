"""A sample the filter applies without predicting to its own time (closer than
min_predict_s, or late) is modelled at that time: the encoders read their angle moved by
the wheel's rate over the difference (ekf_kernel.SAMPLE_AHEAD)."""

from __future__ import annotations

import numpy as np
import pytest

from estimator.ekf import KrangEkf
from estimator.params import ImuParams, RobotParams


def _rolling() -> tuple[KrangEkf, float]:
    """At rest pose, rolling forward at 1 m/s: the left wheel turns at 1/R rad/s (to the
    body). Returns the filter and that rate."""
    ekf = KrangEkf(RobotParams.reference(), ImuParams.reference())
    ekf.initialize(0.0, 0.0, np.zeros(3))
    ekf.x[3] = 1.0
    ekf._linearize()
    per_m, _ = ekf.wheel_geometry()
    return ekf, per_m * 1.0


@pytest.mark.parametrize("ahead_s", [1e-4, 1.9e-4, -5e-4])
def test_an_encoder_sample_off_the_filters_time_is_read_at_its_own_time(
        ahead_s: float) -> None:
    ekf, rate = _rolling()
    if ahead_s < 0:  # late: the filter is already past the sample
        ekf.update_gyro(1e-3, ekf.measurement_model("gyro")[0])
    t_f = 0.0 if ahead_s > 0 else 1e-3
    h, _, _ = ekf.measurement_model("encoder_left")  # at the filter's time
    assert ekf.tuning.min_predict_s > ahead_s  # applied without a predict
    r = ekf.update(t_f + ahead_s, encoder_left=float(h[0]) + rate * ahead_s)
    assert r is not None
    u = r["encoder_left"]
    # the wheel's motion over the difference is 3.3e-4 rad per 0.1 ms, 11 σ of the
    # quantization: read at the filter's time the sample would be gated
    assert abs(float(u.y[0])) < 1e-8 and u.accepted
    assert abs(rate * ahead_s) > 10 * ekf.tuning.encoder_sigma
    # and the next model evaluation is at the filter's time again
    h2, _, _ = ekf.measurement_model("encoder_left")
    assert abs(float(h2[0]) - float(h[0])) < 1e-6
