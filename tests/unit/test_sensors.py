"""Sensor models: IMU kinematics against sympy, the original stack's mounting formulas,
noise statistics, quantization, encoders relative to the body."""

from __future__ import annotations

import math

import numpy as np
import pytest
import sympy as sp
from sympy.physics import mechanics as me

from estimator.ekf import EkfTuning
from estimator.imu_kinematics import body_rate, point_acceleration, specific_force
from estimator.params import DriveTrain, ImuParams, RobotParams
from estimator.readings import G0
from krang_hw.sim.plant import IX, Plant
from krang_hw.sim.sensors import SIM_JITTER_S, EncoderModel, FrameTiming, ImuModel

REF = RobotParams.reference()
IMU = ImuParams.reference()


def sympy_point_acceleration():
    """a_P in x1y1z1 components from sympy.physics: frames as in estimator.derivation."""
    psi, q, _X0, _Y0 = me.dynamicsymbols("psi q X0 Y0")
    u1, u2, u3 = me.dynamicsymbols("u1 u2 u3")
    t = me.dynamicsymbols._t
    rx, ry, rz = sp.symbols("rx ry rz", real=True)
    N = me.ReferenceFrame("N")
    F0 = N.orientnew("F0", "Axis", (psi, N.z))
    Fi = F0.orientnew("Fi", "Axis", (-sp.pi / 2, F0.z))
    B = Fi.orientnew("B", "Axis", (sp.pi / 2 - q, Fi.x))
    O = me.Point("O")  # noqa: E741
    O.set_vel(N, u1 * F0.x)
    P = O.locatenew("P", rx * B.x + ry * B.y + rz * B.z)
    P.v2pt_theory(O, N, B)
    kd = {psi.diff(t): u2, q.diff(t): -u3}
    kd2 = {psi.diff(t, 2): u2.diff(t), q.diff(t, 2): -u3.diff(t)}
    a = P.acc(N).subs(kd2).subs(kd)
    comps = [a.dot(B.x), a.dot(B.y), a.dot(B.z)]
    w = [B.ang_vel_in(N).subs(kd).dot(e) for e in (B.x, B.y, B.z)]
    acc = sp.symbols("a1 a2 a3")
    rep = {u1.diff(t): acc[0], u2.diff(t): acc[1], u3.diff(t): acc[2]}
    syms = (q, u1, u2, u3, *acc, rx, ry, rz)
    plain = sp.symbols("q_ xd psid phid xdd psidd phidd rx_ ry_ rz_")
    f = [sp.lambdify(plain, sp.sympify(c).subs(rep).subs(dict(zip(syms, plain, strict=True))))
         for c in comps]
    g = [sp.lambdify(plain, sp.sympify(c).subs(dict(zip(syms, plain, strict=True)))) for c in w]
    return f, g


def test_imu_kinematics_match_sympy() -> None:
    f, g = sympy_point_acceleration()
    rng = np.random.default_rng(0)
    for _ in range(10):
        q = rng.uniform(-1.5, 1.5)
        qd, qdd, r = rng.normal(0, 2, 3), rng.normal(0, 3, 3), rng.normal(0, 0.5, 3)
        args = (q, *qd, *qdd, *r)
        np.testing.assert_allclose(point_acceleration(q, qd, qdd, r),
                                   [fi(*args) for fi in f], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(body_rate(q, qd), [gi(*args) for gi in g], atol=1e-12)


def test_static_tilt_reproduces_the_original_formulas() -> None:
    """At rest the DMU model satisfies the original stack's mounting formulas (krang-
    hardware.md): q_imu = atan2((ax + ay)/√2, az), q̇_imu = (ωx - ωy)/√2."""
    model = ImuModel(IMU, REF, np.random.default_rng(0), noise=False)
    for q in np.linspace(-0.6, 0.9, 7):
        w, a = model.ideal(q, np.zeros(3), np.zeros(3))
        assert math.atan2((a[0] + a[1]) / math.sqrt(2), a[2]) == pytest.approx(q, abs=1e-12)
        assert np.linalg.norm(a) == pytest.approx(REF.g)  # specific force: +1 g, up
    for phid in (-1.0, 0.5):
        w, _ = model.ideal(0.3, np.array([0.0, 0.0, phid]), np.zeros(3))
        assert (w[0] - w[1]) / math.sqrt(2) == pytest.approx(-phid)  # q̇_imu = -φ̇


def test_specific_force_includes_dynamics() -> None:
    """Forward acceleration shows up on the accelerometer: not a gravity-only sensor."""
    r = np.array(IMU.position)
    f0 = specific_force(0.3, np.zeros(3), np.zeros(3), r, 9.81)
    f1 = specific_force(0.3, np.zeros(3), np.array([2.0, 0.0, 0.0]), r, 9.81)
    # ẍ = 2 m/s² along i0 = (0, sin q, -cos q) in x1y1z1
    np.testing.assert_allclose(f1 - f0, 2.0 * np.array([0, math.sin(0.3), -math.cos(0.3)]),
                               atol=1e-12)


def test_noise_bias_and_quantization_statistics() -> None:
    plant = Plant(REF, DriveTrain.reference())
    gyro_biases, accel_biases = [], []
    for seed in range(400):
        m = ImuModel(IMU, REF, np.random.default_rng(seed))
        gyro_biases.append(m.gyro_bias)
        accel_biases.append(m.accel_bias)
    gb = np.degrees(np.array(gyro_biases))
    assert gb.std() == pytest.approx(IMU.gyro_bias_dps, rel=0.1)
    assert (np.array(accel_biases) / G0).std() == pytest.approx(IMU.accel_bias_g, rel=0.1)
    m = ImuModel(IMU, REF, np.random.default_rng(1))
    samples = np.array([m.read(plant).gyro for _ in range(5000)])
    assert np.degrees(samples.std(axis=0)) == pytest.approx([IMU.gyro_noise_dps] * 3, rel=0.1)
    lsb = math.radians(IMU.gyro_lsb_dps)
    np.testing.assert_allclose(samples / lsb, np.round(samples / lsb), atol=1e-6)
    acc = np.array([m.read(plant).accel for _ in range(200)])
    alsb = IMU.accel_lsb_g * G0
    np.testing.assert_allclose(acc / alsb, np.round(acc / alsb), atol=1e-6)


def test_encoders_measure_the_wheel_relative_to_the_body() -> None:
    plant = Plant(REF, DriveTrain.reference())
    enc = EncoderModel(DriveTrain.reference())
    assert enc.read(plant).angle == (0.0, 0.0)
    # tilt the body alone by 0.1 rad (φ += 0.1): the wheels have not turned on the ground,
    # but relative to the body they have turned by +0.1 rad
    plant.state[IX.Q_IMU] -= 0.1
    r = enc.read(plant)
    k = enc.rad_per_count
    assert r.angle[0] == pytest.approx(0.1, abs=k) and r.angle[1] == pytest.approx(0.1, abs=k)
    assert k == pytest.approx(2 * math.pi / 60000)
    assert r.angle[0] / k == pytest.approx(round(r.angle[0] / k))


def test_frame_timing_reads_each_wheel_where_its_frame_was_sampled() -> None:
    """A drive whose frames are dated 0.3 ms too late reads its wheel 0.3 ms behind (θ − ω e),
    its jitter spreads the reading by ω σ_t; at rest timing changes nothing."""
    drive = DriveTrain.reference()
    plant = Plant(REF, drive)
    timing = FrameTiming((3e-4, 0.0), jitter_s=1e-4)
    enc = EncoderModel(drive, timing=timing, rng=np.random.default_rng(1))
    exact = EncoderModel(drive)
    assert enc.read(plant).angle == exact.read(plant).angle == (0.0, 0.0)  # still: no effect
    plant.state[IX.XD] = 1.0  # driving straight at 1 m/s
    w = plant.model.wheel_rates(1.0, 0.0, 0.0)
    err = np.array([np.subtract(enc.read(plant).angle, exact.read(plant).angle)
                    for _ in range(4000)])
    k = enc.rad_per_count
    assert np.mean(err[:, 0]) == pytest.approx(-w[0] * 3e-4, abs=0.05 * abs(w[0]) * 3e-4 + k)
    assert abs(np.mean(err[:, 1])) < 3 * abs(w[1]) * 1e-4 / math.sqrt(4000) + k
    sd = np.sqrt(abs(w[1] * 1e-4) ** 2 + k * k / 6)  # jitter and two quantizations
    assert np.std(err[:, 1]) == pytest.approx(sd, rel=0.1)
    a = FrameTiming.drawn(np.random.default_rng(7))
    assert a == FrameTiming.drawn(np.random.default_rng(7)) and a.jitter_s == SIM_JITTER_S
    assert a.latency_walk_s == EkfTuning().latency_walk


def test_frame_timing_latency_walks_at_its_rate() -> None:
    """A latency walk of 1 ms/√s: after 4 s each drive's reading trails by an error spread
    2 ms over many robots (θ − ω e, e ~ N(0, walk² t)), both drives independently; without
    a walk the error stays 0. A walk needs an rng."""
    drive = DriveTrain.reference()
    walk, T, dt = 1e-3, 4.0, 0.01
    ends = []
    for seed in range(400):
        plant = Plant(REF, drive)
        plant.state[IX.XD] = 1.0
        w = plant.model.wheel_rates(1.0, 0.0, 0.0)
        enc = EncoderModel(drive, timing=FrameTiming(latency_walk_s=walk),
                           rng=np.random.default_rng(seed))
        exact = EncoderModel(drive)
        for k in range(round(T / dt) + 1):
            plant.t = k * dt
            a, b = enc.read(plant).angle, exact.read(plant).angle
        ends.append(-np.subtract(a, b) / w)  # the error e of each drive, s
    e = np.array(ends)
    assert np.std(e[:, 0]) == pytest.approx(walk * math.sqrt(T), rel=0.12)
    assert np.std(e[:, 1]) == pytest.approx(walk * math.sqrt(T), rel=0.12)
    assert abs(np.corrcoef(e[:, 0], e[:, 1])[0, 1]) < 0.15
    with pytest.raises(ValueError, match="rng"):
        EncoderModel(drive, timing=FrameTiming(latency_walk_s=walk))


def test_specific_force_partials_match_finite_differences() -> None:
    from estimator.imu_kinematics import specific_force_partials

    rng = np.random.default_rng(11)
    r = np.array(IMU.position) + rng.normal(0, 0.1, 3)
    for _ in range(10):
        q = rng.uniform(-1, 1)
        qd, qdd = rng.normal(0, 2, 3), rng.normal(0, 3, 3)
        d_q, d_qd, d_qdd = specific_force_partials(q, qd, qdd, r, 9.81)
        h = 1e-6
        fd_q = (specific_force(q + h, qd, qdd, r, 9.81)
                - specific_force(q - h, qd, qdd, r, 9.81)) / (2 * h)
        np.testing.assert_allclose(d_q, fd_q, atol=1e-6)
        for j in range(3):
            e = np.zeros(3)
            e[j] = h
            fd = (specific_force(q, qd + e, qdd, r, 9.81)
                  - specific_force(q, qd - e, qdd, r, 9.81)) / (2 * h)
            np.testing.assert_allclose(d_qd[:, j], fd, atol=1e-6)
            fd = (specific_force(q, qd, qdd + e, r, 9.81)
                  - specific_force(q, qd, qdd - e, r, 9.81)) / (2 * h)
            np.testing.assert_allclose(d_qdd[:, j], fd, atol=1e-6)
