"""The EKF: measurement Jacobians against finite differences, gating, late samples,
health, initialization, closed-loop accuracy and bit-for-bit determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest

from estimator import ekf_cycle as cyc
from estimator import ekf_kernel as kern
from estimator.baselines import AhrsFilter, ComplementaryFilter, OriginalKrangKf
from estimator.ekf import N_STATE, EkfTuning, KrangEkf, StandingInit
from estimator.online import EkfStateSource
from estimator.params import DriveTrain, ImuParams, RobotParams
from krang_hw.sim.scenarios import SCENARIOS, run_closed_loop
from krang_hw.sim.sensors import ImuModel

ROBOT, IMU, DRIVE = RobotParams.reference(), ImuParams.reference(), DriveTrain.reference()


def moving_ekf(seed: int = 0) -> KrangEkf:
    rng = np.random.default_rng(seed)
    ekf = KrangEkf(ROBOT, IMU)
    ekf.initialize(0.0, 0.02, np.zeros(3))
    ekf.x[:6] = [0.3, 0.2, rng.normal(0, 0.1), 0.8, 0.5, -0.4]
    ekf.x[6:12] = rng.normal(0, 0.01, 6)
    ekf.x[12:18] = [0.95, 0.4, 12.0, -0.02, 0.03, -0.04]
    ekf.x[18:20] = [3e-4, -2e-4]  # latency errors, s
    ekf.tau = np.array([10.0, -4.0])
    ekf._linearize()
    return ekf


def central_difference(fn, x0: np.ndarray) -> np.ndarray:
    """Jacobian of ``fn`` (state -> vector) at ``x0`` by central differences."""
    cols = []
    for i in range(N_STATE):
        step = 1e-6 * max(1.0, abs(x0[i]))
        e = np.zeros(N_STATE)
        e[i] = step
        cols.append((fn(x0 + e) - fn(x0 - e)) / (2 * step))
    return np.array(cols).T


@pytest.mark.parametrize("sensor", ["encoders", "encoder_rates", "gyro", "accel",
                                    "encoder_left", "encoder_right"])
def test_measurement_jacobians_match_finite_differences(sensor: str) -> None:
    ekf = moving_ekf()
    x0 = ekf.x.copy()
    H = ekf.measurement_model(sensor)[1]

    def h(x: np.ndarray) -> np.ndarray:
        ekf.x = x.copy()
        ekf._linearize()
        return ekf.measurement_model(sensor)[0]

    np.testing.assert_allclose(H, central_difference(h, x0), rtol=1e-4, atol=1e-6)


def test_process_jacobian_matches_finite_differences() -> None:
    """F of one predict step against finite differences of the mean propagation."""
    ekf = moving_ekf(1)
    x0, P0 = ekf.x.copy(), ekf.P.copy()
    ekf._predict_step(1e-3)
    F = ekf.F.copy()

    def step(x: np.ndarray) -> np.ndarray:
        ekf.x = x.copy()
        ekf.P = P0.copy()
        ekf._linearize()
        ekf._predict_step(1e-3)
        return ekf.x.copy()

    # F is the exact Jacobian of the step's mean (acceleration held over the step)
    np.testing.assert_allclose(F, central_difference(step, x0), rtol=1e-5, atol=1e-8)


def test_standing_initialization() -> None:
    rng = np.random.default_rng(3)
    plant_phi = math.radians(2.0)
    from krang_hw.sim.plant import Plant

    plant = Plant(ROBOT, DRIVE)
    plant.set_pitch(plant_phi)
    imu = ImuModel(IMU, ROBOT, rng)
    init = StandingInit(IMU, ROBOT, duration_s=1.0)
    for k in range(1001):
        r = imu.read(plant)
        init.add(k * 1e-3, r.gyro, r.accel)
    assert init.ready
    phi, bias = init.result()
    # pitch from gravity: off by the accelerometer bias only (σ 0.003 g → 0.17°)
    assert abs(phi - plant_phi) < math.radians(0.6)
    np.testing.assert_allclose(bias, imu.gyro_bias, atol=math.radians(0.02))
    with pytest.raises(ValueError, match=r"needs 1\.0 s"):
        StandingInit(IMU, ROBOT).result()


def test_gating_counts_an_outlier() -> None:
    ekf = KrangEkf(ROBOT, IMU)
    ekf.initialize(0.0, 0.0, np.zeros(3))
    r = ekf.update(0.001, encoders=(0.5, 0.5))  # half a radian in 1 ms: impossible
    assert r is not None and not r["encoders"].accepted and r["encoders"].nis > 100
    assert ekf.sensor_counts["encoders"] == {"updates": 0, "gated": 1}
    assert abs(ekf.x[0]) < 1e-12  # not applied (the predict alone moved it by ~1e-21)
    r = ekf.update(0.002, encoders=(0.0, 0.0))
    assert r["encoders"].accepted


def test_late_and_out_of_order_samples() -> None:
    ekf = KrangEkf(ROBOT, IMU)
    ekf.initialize(0.0, 0.0, np.zeros(3))
    ekf.update(0.010, encoders=(0.0, 0.0))
    assert ekf.update(0.008, gyro=(0.0, 0.0, 0.0)) is not None  # 2 ms late: applied
    assert ekf.counts["late_applied"] == 1
    assert ekf.update(0.001, gyro=(0.0, 0.0, 0.0)) is None  # 9 ms late: dropped
    assert ekf.counts["late_dropped"] == 1
    # a 30 ms gap (missing samples) is integrated in steps of max_step_s
    n = ekf.counts["predicts"]
    ekf.update(0.040, encoders=(0.0, 0.0))
    assert ekf.counts["predicts"] - n == 15
    with pytest.raises(TypeError, match="sonar"):
        ekf.update(0.041, sonar=(1.0,))
    with pytest.raises(ValueError, match="'gyro' needs 3 values"):
        ekf.update(0.041, gyro=(1.0, 2.0))
    with pytest.raises(ValueError, match="unknown measurement 'sonar'"):
        ekf.measurement_model("sonar")


def test_health_flags() -> None:
    ekf = KrangEkf(ROBOT, IMU)
    ekf.initialize(0.0, 0.0, np.zeros(3))
    for k in range(1, 101):
        ekf.update(k * 1e-3, encoders=(0.0, 0.0), gyro=(0.0, 0.0, 0.0))
    h = ekf.health(0.1)
    assert h["ok"], h
    assert ekf.health(0.3)["stale"] == ["encoders", "gyro"]
    for k in range(101, 200):
        ekf.update(k * 1e-3, encoders=(0.0, 0.0), gyro=(1.0, 1.0, 1.0))
    assert "gyro" in ekf.health(0.2)["gated_often"]


def _closed_loop(scenario: str, seed: int, duration: float | None = None, **kw):
    src = EkfStateSource(ROBOT, IMU, DRIVE, **kw)
    log = run_closed_loop(SCENARIOS[scenario], estimator=src, init_s=1.0, seed=seed,
                          duration=duration).arrays()
    return src, log


def test_closed_loop_accuracy_on_a_tilt_recovery() -> None:
    src, log = _closed_loop("recover_tilt", seed=2, duration=3.0)
    err = log["est"] - log["truth"]
    rmse = np.sqrt(np.mean(err**2, axis=0))
    assert math.degrees(rmse[2]) < 0.1  # φ
    assert math.degrees(rmse[5]) < 0.2  # φ̇
    assert rmse[3] < 0.005 and rmse[4] < 0.005  # ẋ, ψ̇
    assert sum(c["gated"] for c in src.ekf.sensor_counts.values()) == 0


def test_closed_loop_is_bit_for_bit_repeatable() -> None:
    _, a = _closed_loop("balance_push", seed=5, duration=2.5)
    _, b = _closed_loop("balance_push", seed=5, duration=2.5)
    assert np.array_equal(a["est"], b["est"]) and np.array_equal(a["truth"], b["truth"])


@pytest.mark.parametrize("make", [OriginalKrangKf, ComplementaryFilter,
                                  lambda: AhrsFilter("madgwick", IMU),
                                  lambda: AhrsFilter("mahony", IMU)])
def test_baselines_share_the_conventions(make) -> None:
    """Static tilt: started 3° off, each baseline moves to the true pitch φ = 4°."""
    m = ImuModel(IMU, ROBOT, np.random.default_rng(0), noise=False)
    phi = math.radians(4.0)
    q = ROBOT.q_imu_from_phi(phi)
    w, a = m.ideal(q, np.zeros(3), np.zeros(3))
    _, a_start = m.ideal(ROBOT.q_imu_from_phi(math.radians(1.0)), np.zeros(3), np.zeros(3))
    f = make()
    f.start(ROBOT.q_imu_from_phi(math.radians(1.0)), a_start)
    w = w + 1e-9  # ahrs skips an update whose gyro norm is exactly 0
    for _ in range(3000):
        q_est, _ = f.step(1e-3, w, a)
    err0 = abs(math.radians(1.0) - phi)
    err = abs(ROBOT.phi_from_q_imu(q_est) - phi)
    assert err < 0.5 * err0


def test_torque_input_falls_back_to_measured_currents() -> None:
    """Commands drive the EKF while they flow; 0.1 s after the last one the drives'
    measured currents take over; a new command takes back over at once."""
    from estimator.online import TorqueInput

    ekf = KrangEkf(ROBOT, IMU)
    ekf.initialize(0.0, 0.0, np.zeros(3))
    k = DRIVE.wheel_torque_per_amp()
    src = TorqueInput(ekf, k, command_timeout_s=0.1)
    assert src.measured(0.001, (2.0, 2.0))  # no command yet: measured
    np.testing.assert_allclose(ekf.tau_latest, [2.0 * k, 2.0 * k])
    src.commanded(0.002, (5.0, -5.0))
    assert not src.measured(0.050, (1.0, 1.0))  # command fresh: ignored
    np.testing.assert_array_equal(ekf.tau_latest, [5.0, -5.0])
    assert src.source == "commanded"
    assert src.measured(0.103, (1.0, -1.0))  # 101 ms since the command
    np.testing.assert_allclose(ekf.tau_latest, [k, -k])
    assert src.source == "measured" and ekf.t == 0.0  # held until a measurement comes
    src.commanded(0.104, (0.0, 0.0))
    assert src.source == "commanded"
    assert src.counts == {"commanded": 2, "measured": 2, "measured_ignored": 1}


def test_bad_numbers_are_gated_not_applied() -> None:
    """A NaN measurement or a covariance gone indefinite is gated (NIS = inf) and counted;
    the state is left as it was."""
    ekf = KrangEkf(ROBOT, IMU)
    ekf.initialize(0.0, 0.01, np.zeros(3))
    ekf.update(0.001, encoders=(0.0, 0.0))
    x0 = ekf.x.copy()
    r = ekf.update(0.001, gyro=(math.nan, 0.0, 0.0), encoders=(0.0, 0.0))
    assert r is not None and not r["gyro"].accepted and r["gyro"].nis == math.inf
    assert r["encoders"].accepted  # the good sensor of the batch still applies
    assert np.all(np.isfinite(ekf.x)) and np.all(np.isfinite(ekf.P))
    ekf.x[:] = x0
    ekf.P = -np.eye(N_STATE)
    r = ekf.update(0.001, encoders=(0.0, 0.0))
    assert not r["encoders"].accepted and r["encoders"].nis == math.inf
    np.testing.assert_array_equal(ekf.x, x0)
    assert ekf.sensor_counts["gyro"] == {"updates": 0, "gated": 1}
    assert ekf.health(0.001)["diverging"]  # a negative variance is a broken filter


def test_batched_update_equals_the_textbook_joseph_update() -> None:
    """The compiled update against plain numpy: stacked H and R of the three sensors,
    K = P Hᵀ S⁻¹, x + K y, (I - KH) P (I - KH)ᵀ + K R Kᵀ, and each sensor's NIS."""
    ekf = moving_ekf(2)
    ekf.t = 0.0
    ekf.P = ekf.P + 1e-6 * np.eye(N_STATE)  # moving_ekf's P: the initial one, plus a little
    x0, P0 = ekf.x.copy(), ekf.P.copy()
    models = {s: ekf.measurement_model(s) for s in ("encoders", "gyro", "accel")}
    z = {s: m[0] + np.linspace(-1, 1, len(m[0])) * math.sqrt(m[2][0, 0])
         for s, m in models.items()}
    H = np.vstack([m[1] for m in models.values()])
    R = np.zeros((8, 8))
    R[:2, :2], R[2:5, 2:5], R[5:, 5:] = (m[2] for m in models.values())
    y = np.concatenate([z[s] - models[s][0] for s in models])
    S = H @ P0 @ H.T + R
    K = P0 @ H.T @ np.linalg.inv(S)
    IKH = np.eye(N_STATE) - K @ H
    P_ref = IKH @ P0 @ IKH.T + K @ R @ K.T
    r = ekf.update(0.0, **z)  # same time: no predict
    assert r is not None and all(v.accepted for v in r.values())
    np.testing.assert_allclose(ekf.x, x0 + K @ y, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(ekf.P, P_ref, rtol=1e-7, atol=1e-14)
    for sl, s in ((slice(0, 2), "encoders"), (slice(2, 5), "gyro"), (slice(5, 8), "accel")):
        Sb = S[sl, sl]
        assert r[s].nis == pytest.approx(float(y[sl] @ np.linalg.solve(Sb, y[sl])), rel=1e-9)
        np.testing.assert_allclose(r[s].S, Sb, rtol=1e-12)


def test_one_wheel_at_a_time_equals_both_together() -> None:
    """Each drive's position comes in its own frame: two one-wheel updates at the same time
    give what one two-wheel update gives, up to the relinearization between them (the
    encoders' model is linear but for the latency term ω δ, bilinear: measured 2e-9 m/s
    on ẋ, 4e-7 of δ)."""
    a, b = moving_ekf(4), moving_ekf(4)
    a.t = b.t = 0.0
    z = a.measurement_model("encoders")[0] + np.array([4e-5, -3e-5])
    a.update(0.0, encoders=z)
    b.update(0.0, encoder_left=z[0])
    b.update(0.0, encoder_right=float(z[1]))
    np.testing.assert_allclose(b.x, a.x, rtol=1e-5, atol=1e-8)
    np.testing.assert_allclose(b.P, a.P, rtol=1e-4, atol=1e-15)
    assert b.sensor_counts == {"encoder_left": {"updates": 1, "gated": 0},
                               "encoder_right": {"updates": 1, "gated": 0}}


def test_standing_initialization_waits_for_the_robot_to_be_still() -> None:
    """Rocking (rates 10x the gyro noise) restarts the window; 1 s of stillness then
    initializes."""
    rng = np.random.default_rng(5)
    init = StandingInit(IMU, ROBOT, duration_s=1.0)
    f = (6.9, 6.9, 0.1)
    for k in range(1500):
        rock = 0.05 * math.sin(2 * math.pi * 2.0 * k * 1e-3)  # 2 Hz, 0.05 rad/s ≈ 3 °/s
        init.add(k * 1e-3, (rock, 0.0, 0.0), f)
        assert not init.ready
    assert init.restarts >= 1 and init.motion()[0] > 3.0
    sd = math.radians(IMU.gyro_noise_dps)
    for k in range(1500, 2502):
        init.add(k * 1e-3, tuple(rng.normal(0.0, sd, 3)), f)
    assert init.ready and init.motion()[0] < 1.5


def test_standing_initialization_with_jittery_timestamps() -> None:
    """Real frames do not arrive on a grid: 100 Hz with ±3 ms jitter still gives a full
    window after about a second."""
    rng = np.random.default_rng(6)
    init = StandingInit(IMU, ROBOT, duration_s=1.0)
    t, n = 0.0, 0
    while not init.ready and n < 200:
        t += 0.01 + rng.uniform(-0.003, 0.003)
        init.add(t, (0.0, 0.0, 0.0), (6.9, 6.9, 0.1))
        n += 1
    assert init.ready and 95 <= n <= 106 and init.span_s() >= 1.0


def test_a_command_ahead_of_the_filter_waits_for_its_time() -> None:
    """A command stamped after the filter's time (sent while older feedback is still on its
    way) acts from its own time: a measurement taken before it is predicted with the old
    torque, and the same result comes out as when the two arrive in time order."""
    def run(order: str) -> np.ndarray:
        ekf = KrangEkf(ROBOT, IMU)
        ekf.initialize(0.0, 0.0, np.zeros(3))
        ekf.update(0.001, encoder_left=0.0)
        if order == "command first":
            ekf.set_torque(0.003, (20.0, 20.0))
            ekf.update(0.002, encoder_left=1e-5)
        else:
            ekf.update(0.002, encoder_left=1e-5)
            ekf.set_torque(0.003, (20.0, 20.0))
        np.testing.assert_array_equal(ekf.tau_latest, [20.0, 20.0])
        ekf.update(0.004, encoder_right=0.0)
        return np.concatenate([ekf.x, ekf.P.ravel()])

    np.testing.assert_array_equal(run("command first"), run("in time order"))


def _imu_sample(ekf: KrangEkf, t: float, accel_offset: float = 0.0):
    """The gyro and accelerometer the filter predicts at ``t`` s, the accelerometer's x
    axis ``accel_offset`` m/s² off (a shove the model does not know of)."""
    assert ekf.predict_to(t)
    gyro = ekf.measurement_model("gyro")[0]
    accel = ekf.measurement_model("accel")[0] + np.array([accel_offset, 0.0, 0.0])
    return ekf.update_imu(t, gyro, accel)


def test_a_push_alarm_holds_the_parameters_through_the_shove() -> None:
    """While the alarm is raised, and push_alarm_hold_s after, no update moves the biases,
    η or b (a Schmidt update: the shove is the push state's and the torque disturbances'),
    though the alarm itself may have fallen; then they learn again."""
    ekf = KrangEkf(ROBOT, IMU)
    ekf.initialize(0.0, 0.0, np.zeros(3))
    t = 0.0
    for _ in range(50):  # quiet: the model and the IMU agree
        t += 1e-3
        _imu_sample(ekf, t)
    assert not ekf.push_alarm
    while not ekf.push_alarm:  # 0.2 m/s² the model cannot explain (4 σ, not gated)
        t += 1e-3
        _imu_sample(ekf, t, 0.2)
        assert t < 0.1
    held = ekf.x[6:14].copy()
    f0 = ekf.x[14]
    t_alarm = t
    for _ in range(30):
        t += 1e-3
        _imu_sample(ekf, t, 0.2)
        if ekf.push_alarm:
            t_alarm = t
    assert abs(ekf.x[14] - f0) > 1.0  # the push force took the shove (N)
    assert np.linalg.eigvalsh(ekf.P).min() > -1e-15  # still a covariance (Joseph form)
    hold = ekf.tuning.push_alarm_hold_s
    moved_at = None
    while moved_at is None:  # small disagreements, no alarm: held, then learning
        t += 1e-3
        _imu_sample(ekf, t, 0.05)
        if ekf.push_alarm:
            t_alarm = t
        if np.any(ekf.x[6:14] != held):
            moved_at = t
        assert t < 1.0
    assert t_alarm + hold < moved_at <= t_alarm + hold + 2e-3


def test_a_push_alarm_rising_adds_the_shoves_first_interval() -> None:
    """When the alarm rises the shove has moved the states since the IMU sample before,
    unknown to the filter: P gains σ² v vᵀ for a step of the push and of each wheel's
    torque disturbance (a side shove's yaw), v the states' response to that unit step held
    over the interval, (J τ²/2, J τ) on (q, q̇) and 1 on the input, J its column of
    ∂q̈/∂state."""
    ekf = moving_ekf(3)
    tn = ekf.tuning
    assert (tn.push_onset_sigma, tn.push_onset_torque_sigma) == (50.0, 5.0)  # N, N·m
    tau = 1e-3
    J = ekf._lin[kern.LIN_J:kern.LIN_QDD].reshape(3, N_STATE)
    want = np.zeros((N_STATE, N_STATE))
    for col, sigma in ((cyc.PUSH, tn.push_onset_sigma), (16, tn.push_onset_torque_sigma),
                       (17, tn.push_onset_torque_sigma)):
        assert np.all(np.abs(J[:, col]) > 0.0)
        v = np.zeros(N_STATE)
        v[0:3], v[3:6], v[col] = J[:, col] * tau * tau / 2, J[:, col] * tau, 1.0
        want += sigma**2 * np.outer(v, v)
    P = ekf.P.copy()
    cyc._push_onset(ekf._cc, P, ekf._lin, tau)
    np.testing.assert_allclose(P - ekf.P, want, rtol=1e-12, atol=1e-18)
    assert np.linalg.matrix_rank(P - ekf.P, tol=1e-9) == 3
    off = KrangEkf(ROBOT, IMU, EkfTuning(push_onset_sigma=0.0, push_onset_torque_sigma=0.0))
    P0 = off.P.copy()
    cyc._push_onset(off._cc, P0, off._lin, tau)
    np.testing.assert_array_equal(P0, off.P)


def test_the_push_stays_free_while_the_parameters_hold() -> None:
    """The push's process noise is push_alarm_gain × its own while the alarm is raised,
    push_hold_gain × while the parameters are held after it fell (a shove's force stays
    while the model's fades), and its own after that."""
    ekf = KrangEkf(ROBOT, IMU)
    ekf.initialize(0.0, 0.0, np.zeros(3))
    tn = ekf.tuning
    own = ekf._fs[cyc.FS_PUSH_Q]
    q = kern.Q_RATE + cyc.PUSH
    t = 0.0
    for _ in range(20):
        t += 1e-3
        _imu_sample(ekf, t)
    assert ekf._tc[q] == own
    while not ekf.push_alarm:
        t += 1e-3
        _imu_sample(ekf, t, 0.0 if t < 0.03 else 1.0)
        assert t < 0.1
    assert ekf._tc[q] == own * tn.push_alarm_gain
    while ekf.push_alarm:  # the model agrees again
        t += 1e-3
        _imu_sample(ekf, t)
        assert t < 0.5
    t_fell = t
    assert ekf._tc[q] == own * tn.push_hold_gain
    while t < t_fell + tn.push_alarm_hold_s + 2e-3:
        t += 1e-3
        _imu_sample(ekf, t)
    assert not ekf.push_alarm and ekf._tc[q] == own


def test_the_torque_noise_follows_a_noisier_drive_train() -> None:
    """Gyro and encoder NIS above their dimension raise the factor k on the torque
    disturbances' process noise, log k += (NIS / dof − 1 − 0.1) Δt / torque_noise_adapt_s;
    at their dimension it stays at 1, and it ignores the accelerometer, the first second of
    a start and the push alarm's hold."""
    def run(slot: int, nis: float, t0: float = 1.5, hold: bool = False) -> float:
        ekf = KrangEkf(ROBOT, IMU)
        ekf.initialize(0.0, 0.0, np.zeros(3))
        if hold:
            ekf._fs[cyc.FS_ALARM_UNTIL] = 10.0
        ekf._fs[cyc.FS_LAST_OUT_T + slot] = t0 - 1e-3
        for k in range(1000):
            t = t0 + 1e-3 * k
            cyc._adapt_torque_noise(ekf._tc, ekf._cc, ekf._fs, t, slot, nis)
            ekf._fs[cyc.FS_LAST_OUT_T + slot] = t
        return ekf.torque_noise_scale

    tn = EkfTuning()
    assert tn.torque_noise_adapt_s == 0.25 and tn.torque_noise_scale_range == (1.0, 100.0)
    want = math.exp((2.0 - 1.1) * 1.0 / tn.torque_noise_adapt_s)  # 1 s at twice the dof
    assert run(cyc.GYRO, 6.0) == pytest.approx(want, rel=1e-9)
    assert run(cyc.ENC_L, 2.0) == pytest.approx(want, rel=1e-9)
    assert run(cyc.GYRO, 3.0) == 1.0  # consistent: at its floor
    assert run(cyc.GYRO, 1e9) == 100.0  # capped
    assert run(cyc.ACCEL, 6.0) == 1.0
    assert run(cyc.GYRO, 6.0, t0=0.0) == 1.0  # the start's first second (0-0.999 s)
    assert run(cyc.GYRO, 6.0, hold=True) == 1.0
    # k multiplies the disturbances' process noise
    ekf = moving_ekf(1)
    tau = np.array([5.0, -3.0])  # N·m
    Q = [np.zeros((N_STATE, N_STATE)) for _ in range(2)]
    for scale, q in zip((1.0, 4.0), Q, strict=True):
        tc = ekf._tc.copy()
        tc[kern.TORQUE_SCALE] = scale
        kern._process_noise(ekf._mc, tc, ekf.x, tau, 1e-3, 0.6, q)
    np.testing.assert_allclose(Q[1][16:18, 16:18], 4.0 * Q[0][16:18, 16:18], rtol=1e-12)
    np.testing.assert_array_equal(Q[1][:16, :16], Q[0][:16, :16])


def test_a_steady_wheel_holds_its_latency_error() -> None:
    """An encoder reads its angle (ω − ω₀) δ off, which x absorbs while ω stays: while a
    wheel turns within latency_hold_below_rad_s of its average rate, no update moves its
    drive's latency error δ; the other wheel, just sped up, learns its own. With the hold
    off (0), both move."""
    def run(below: float) -> np.ndarray:
        ekf = KrangEkf(ROBOT, IMU, EkfTuning(latency_hold_below_rad_s=below))
        ekf.initialize(0.0, 0.0, np.zeros(3))  # at rest: the average starts at 0
        br, bl = ekf.wheel_geometry()
        # left wheel at 0.2 rad/s to the body, right at 2.2: br ẋ ∓ bl ψ̇ = 0.2, 2.2
        ekf.x[3], ekf.x[4] = 1.2 / br, 1.0 / bl
        for k in range(1, 6):
            t = 1e-3 * k
            assert ekf.predict_to(t)
            h = ekf.measurement_model("encoders")[0]
            ekf.update(t, encoders=h + 1e-4)  # both read 0.1 mrad ahead of the model
        return ekf.x[18:20].copy()

    tn = EkfTuning()
    assert (tn.latency_hold_below_rad_s, tn.latency_hold_avg_s) == (0.5, 1.0)
    held = run(tn.latency_hold_below_rad_s)
    assert held[0] == 0.0 and abs(held[1]) > 1e-6  # s: left held, right learned
    free = run(0.0)
    assert abs(free[0]) > 1e-6 and abs(free[1]) > 1e-6


def test_the_latency_hold_follows_each_wheels_average_rate() -> None:
    """The average the hold compares with follows a wheel's rate over latency_hold_avg_s
    (1 s), by the time passed: a wheel spun up from rest to a steady 2 rad/s is learned
    from until its average is within 0.5 rad/s (2 e^(-t/1 s) < 0.5: t > ln 4 s), then held;
    a later change of one wheel's rate by 1 rad/s lets that one learn again."""
    ekf = KrangEkf(ROBOT, IMU)
    ekf.initialize(0.0, 0.0, np.zeros(3))
    br, bl = ekf.wheel_geometry()
    both = kern.HOLD_SLOW_L | kern.HOLD_SLOW_R
    fs = cyc.new_state()[0]
    x = ekf.x.copy()
    x[3] = 2.0 / br  # both wheels at 2 rad/s to the body

    def holds(t: float) -> int:
        return int(cyc._holds(ekf._mc, ekf._tc, ekf._cc, x, fs, t)) & both

    ts = 1e-3 * np.arange(1, 3001)
    bits = [holds(t) for t in ts]
    first_held = ts[bits.index(both)]
    assert bits[0] == 0 and all(b == both for b in bits[bits.index(both):])
    assert abs(first_held - (1e-3 + math.log(4.0))) < 2e-3  # s
    assert holds(ts[-1]) == both  # a second call at the same instant moves nothing
    # the left wheel 1 rad/s slower, the right as it was: br Δẋ ∓ bl Δψ̇ = -1, 0
    x[3] -= 0.5 / br
    x[4] += 0.5 / bl
    assert holds(ts[-1] + 1e-3) == kern.HOLD_SLOW_R


def test_the_torque_disturbances_hold_through_a_shove() -> None:
    """A shove's yaw moment (carried by d_L, d_R) lasts as long as the shove: while the push
    alarm is raised the disturbances decay with the push's correlation time, not their own
    20 ms."""
    def decay_over(ekf: KrangEkf, t: float, dt: float) -> float:
        ekf.x[16:18] = (1.0, -1.0)  # N·m
        ekf.predict_to(t + dt)
        return float(ekf.x[16])

    tn = KrangEkf(ROBOT, IMU).tuning
    calm = KrangEkf(ROBOT, IMU)
    calm.initialize(0.0, 0.0, np.zeros(3))
    t_calm = 0.0
    for _ in range(50):
        t_calm += 1e-3
        _imu_sample(calm, t_calm)
    shoved = KrangEkf(ROBOT, IMU)
    shoved.initialize(0.0, 0.0, np.zeros(3))
    t = 0.0
    while not shoved.push_alarm:
        t += 1e-3
        _imu_sample(shoved, t, 0.0 if t < 0.05 else 0.2)
        assert t < 0.2
    d_calm = decay_over(calm, t_calm, 1e-3)
    d_shoved = decay_over(shoved, t, 1e-3)
    assert d_calm == pytest.approx(math.exp(-1e-3 / tn.torque_corr_s), rel=1e-9)
    assert d_shoved == pytest.approx(math.exp(-1e-3 / tn.push_time_s), rel=1e-9)


def test_a_lockout_recovery_adds_independent_variance() -> None:
    """The recovery grows the variances of the states the locked-out sensor sees by λ (its
    last NIS over its dimension) and leaves every covariance between states as it was: an
    unforeseen kick, independent of what the filter knew, so a precise update afterwards
    cannot turn old correlations into certainty."""

    ekf = moving_ekf(3)
    P = ekf.P + 1e-4 * np.ones((N_STATE, N_STATE)) + 1e-3 * np.eye(N_STATE)  # correlated
    slot = 2  # the gyro (ekf_kernel.SENSORS)
    ekf._fs[cyc.FS_LAST_NIS + slot] = 3.0 * 40.0  # λ = 40
    before = P.copy()
    cyc._recover(ekf._cc, P, ekf._fs, ekf._is, 1.0, slot)
    mask = ekf._cc[cyc.CC_RECOVER_MASK + slot * N_STATE:
                   cyc.CC_RECOVER_MASK + (slot + 1) * N_STATE] != 0.0
    cap = ekf._cc[cyc.CC_RECOVER_MAX_SIGMA:cyc.CC_RECOVER_MAX_SIGMA + N_STATE] ** 2
    off = ~np.eye(N_STATE, dtype=bool)
    np.testing.assert_array_equal(P[off], before[off])
    d, d0 = np.diag(P), np.diag(before)
    np.testing.assert_array_equal(d[~mask], d0[~mask])
    grown = np.maximum(d0[mask], np.minimum(40.0 * d0[mask], cap[mask]))
    np.testing.assert_allclose(d[mask], grown)
    assert mask.sum() >= 3 and np.all(d[mask] > d0[mask])
    assert np.linalg.eigvalsh(P).min() > 0.0
    assert ekf._is[cyc.IS_RECOVERIES + slot] == 1


def test_the_common_torque_error_moves_the_pitch_not_the_yaw() -> None:
    """torque_common_sigma: one factor ε for both wheels (d_i = ε τ_i, the model's error):
    with equal wheel torques the difference d_L − d_R (a yaw moment) gets none of it and
    the sum (pitch and forward) all of it; with unequal ones the two covary as τ_L τ_R."""
    def q(common: float, tau: tuple[float, float]) -> np.ndarray:
        ekf = KrangEkf(ROBOT, IMU, tuning=EkfTuning(torque_common_sigma=common))
        x = np.zeros(N_STATE)
        Q = np.zeros((N_STATE, N_STATE))
        kern._process_noise(ekf._mc, ekf._tc, x, np.array(tau), 1e-3, 0.95, Q)
        return Q[16:18, 16:18]

    g = 1.0 - 0.95**2
    base, with_c = q(0.0, (10.0, 10.0)), q(0.02, (10.0, 10.0))
    diff = np.array([1.0, -1.0])
    total = np.array([1.0, 1.0])
    assert diff @ with_c @ diff == pytest.approx(diff @ base @ diff, rel=1e-12)
    assert total @ (with_c - base) @ total == pytest.approx(4 * (0.02 * 10.0)**2 * g)
    unequal = q(0.02, (10.0, -4.0)) - q(0.0, (10.0, -4.0))
    assert unequal[0, 1] == unequal[1, 0] == pytest.approx(0.02**2 * 10.0 * -4.0 * g)
    assert np.all(np.linalg.eigvalsh(q(0.02, (10.0, -4.0))) > 0.0)


def _d_variance_after(t_end: float, torque_times: tuple[float, ...],
                      currents_at: tuple[float, ...] = ()) -> float:
    """P of d_L after predicting from 0 to ``t_end`` s in 1-ms steps, with torque commands
    (and measured currents, through ``TorqueInput``) at the given times (s)."""
    from estimator.online import TorqueInput

    ekf = KrangEkf(ROBOT, IMU)
    ekf.initialize(0.0, 0.0, np.zeros(3))
    torque = TorqueInput(ekf, DRIVE.wheel_torque_per_amp())
    ekf.set_torque(0.0, (1.0, 1.0))
    torque.commanded(0.0, (1.0, 1.0))
    for k in range(1, round(t_end * 1000) + 1):
        t = k * 1e-3
        ekf.predict_to(t)
        if any(abs(t - s) < 1e-9 for s in torque_times):
            torque.commanded(t, (1.0, 1.0))
        if any(abs(t - s) < 1e-9 for s in currents_at):
            # as on the bus: the current's frame just after the position's, dated after
            # the filter's time
            torque.measured(t + 2e-5, (0.8, 0.8))
    return float(ekf.P[16, 16])


def test_a_torque_not_seen_for_torque_stale_s_becomes_unknown() -> None:
    """Commands every millisecond keep the torque disturbance's spread at its quiet level;
    with none for 50 ms (the bus silent) it grows to torque_unknown_sigma; measured currents
    that say the drive still applies the held command keep it known."""
    tn = EkfTuning()
    quiet = _d_variance_after(0.05, tuple(k * 1e-3 for k in range(1, 51)))
    assert quiet < (3 * tn.torque_abs_sigma) ** 2
    silent = _d_variance_after(0.05, ())
    assert silent > 0.5 * tn.torque_unknown_sigma ** 2
    held = _d_variance_after(0.05, (), currents_at=tuple(k * 1e-3 for k in range(1, 51)))
    assert held == pytest.approx(quiet, rel=0.05)


def test_the_reported_sigma_carries_the_time_base() -> None:
    """An error ε of the IMU's latency shifts the whole estimate in time: the published σ of
    each of (x, ψ, φ, ẋ, ψ̇, φ̇) adds its rate times σ_t (the rates' rates are the model's
    qdd), and at rest it is P's."""
    ekf = moving_ekf()
    st = ekf.tuning.imu_latency_sigma_s
    assert st > 0.0
    sig, P = ekf.reported_sigma(), ekf.P
    acc = np.empty(3)
    kern.qdd_first_order(ekf.x, ekf._lin, acc)
    rates = np.concatenate([ekf.x[3:6], acc])
    np.testing.assert_allclose(sig ** 2, np.diag(P)[:6] + (rates * st) ** 2, rtol=1e-12)
    # ψ̇ 0.5 rad/s: ψ's σ grows by 0.5 σ_t in quadrature, more than its own σ here
    assert sig[1] ** 2 - P[1, 1] == pytest.approx((0.5 * st) ** 2, rel=1e-9)
    C = ekf.reported_covariance()
    np.testing.assert_allclose(np.diag(C), sig ** 2, rtol=1e-12)
    assert np.all(np.linalg.eigvalsh(C - P[:6, :6]) > -1e-18)  # only adds
    # x and ψ count from the pose where the filter started, which the same shift dated ε
    # off: started at these rates (a flying start), theirs move off only as the rates change
    ekf.pose_zero_rates = (0.8, 0.5)
    moved = ekf.reported_sigma()
    np.testing.assert_array_equal(moved[:2], np.sqrt(np.diag(P)[:2]))
    np.testing.assert_array_equal(moved[2:], sig[2:])

    still = KrangEkf(ROBOT, IMU, EkfTuning(imu_latency_sigma_s=0.0))
    still.initialize(0.0, 0.02, np.zeros(3))
    still._linearize()
    np.testing.assert_array_equal(still.reported_sigma(), np.sqrt(np.diag(still.P)[:6]))
