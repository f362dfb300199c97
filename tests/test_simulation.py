"""The simulation clock: IMU truth against finite differences, frame timing, crash detection."""

import numpy as np
import pytest

from envs.simulation import GRAVITY, SimConfig, Simulation
from envs.controller import CascadedController, ControllerConfig, Setpoint
from estimator.rotations import quat_to_matrix, quat_to_rotvec, quat_multiply, quat_conjugate


def _hover_controller(sim, target, yaw_rate=0.0, vel=np.zeros(3)):
    ctrl = CascadedController(sim.config.quad, ControllerConfig())

    def control(t, gyro, acc, truth):
        sp = Setpoint(pos=target + vel * max(t, 0.0), vel=vel, acc=np.zeros(3),
                      yaw=yaw_rate * max(t, 0.0), yaw_rate=yaw_rate)
        return ctrl.compute(truth.pos, truth.vel, truth.quat, gyro, sp, 1.0 / 200)

    return control


@pytest.fixture
def quiet_sim():
    sim = Simulation("empty_room", seed=3, config=SimConfig().without_noise())
    yield sim
    sim.close()


def test_frames_are_15hz_and_imu_window_spans_previous_frame(quiet_sim):
    sim = quiet_sim
    start = np.array([0.0, 0.0, 1.0])
    control = _hover_controller(sim, start)
    f0 = sim.reset(start, 0.0, control, record=True)
    frames = [f0] + [sim.step_frame(control) for _ in range(5)]
    assert [f.index for f in frames] == list(range(6))
    np.testing.assert_allclose([f.t for f in frames], np.arange(6) / 15.0, atol=1e-12)
    log = sim.log.arrays()
    # The IMU stream starts with the still start-up period (SimConfig.rest_s = 5 s) and samples at k / 200 s;
    # rest_imu holds exactly its samples up to frame 0 (t <= 0).
    assert sim.config.rest_s == 5.0 and log["t"][0] == pytest.approx(-5.0)
    np.testing.assert_allclose(np.diff(log["t"]), 1.0 / 200.0, atol=1e-12)
    rest = log["t"] <= 1e-12
    assert rest.sum() == 1001
    np.testing.assert_array_equal(sim.rest_imu, np.concatenate([log["gyro"], log["acc"]], 1)[rest])
    assert frames[3].imu.shape == (8, 6) and frames[3].imu.dtype == np.float32
    # Window of frame 3: the stream interpolated on linspace(tau_2, tau_3, 8), holding the last sample
    # at the end (the stream is not read ahead of the frame time).
    ts = np.linspace(2 / 15, 3 / 15, 8)
    expect = np.stack([np.interp(ts, log["t"][log["t"] <= 3 / 15 + 1e-12],
                                 np.concatenate([log["gyro"], log["acc"]], 1)[log["t"] <= 3 / 15 + 1e-12][:, c])
                       for c in range(6)], 1)
    np.testing.assert_allclose(frames[3].imu, expect, atol=1e-5)


def test_noise_free_imu_matches_finite_differenced_truth(quiet_sim):
    sim = quiet_sim
    start = np.array([0.0, 0.0, 1.0])
    # Climb, translate and yaw so that every axis of both sensors sees signal.
    control = _hover_controller(sim, start, yaw_rate=0.8, vel=np.array([0.3, -0.2, 0.1]))
    sim.reset(start, 0.0, control, record=True)
    for _ in range(30):
        sim.step_frame(control)
    log = sim.log.arrays()
    # Accelerometer: specific force R^T (a - g) with a the acceleration over the last physics step;
    # compared with the IMU-rate finite difference of the true velocity, the two agree to the
    # velocity change within one 5 ms IMU interval.
    dt = 1.0 / 200.0
    a_fd = np.diff(log["vel"], axis=0) / dt
    rot = quat_to_matrix(log["quat"][1:])
    f_fd = np.einsum("nji,nj->ni", rot, a_fd - GRAVITY)
    np.testing.assert_allclose(log["acc"][1:], f_fd, atol=0.05)
    assert np.abs(log["acc"][1:] - f_fd).mean() < 0.01
    # Gyro: equal to the true body rate, and to the finite-differenced attitude.
    np.testing.assert_allclose(log["gyro"], log["omega"], atol=1e-12)
    dq = quat_multiply(quat_conjugate(log["quat"][:-1]), log["quat"][1:])
    omega_fd = quat_to_rotvec(dq) / dt
    mid = 0.5 * (log["omega"][1:] + log["omega"][:-1])
    steady = log["t"][1:] > 0.5  # past the yaw-rate step at t = 0, where the rate changes within a sample
    np.testing.assert_allclose(omega_fd[steady], mid[steady], atol=0.02)


def test_accelerometer_reads_plus_g_at_hover(quiet_sim):
    sim = quiet_sim
    start = np.array([0.5, -0.5, 1.2])
    control = _hover_controller(sim, start)
    f = sim.reset(start, 0.3, control)
    for _ in range(20):
        f = sim.step_frame(control)
    np.testing.assert_allclose(f.imu[:, 3:].mean(0), [0.0, 0.0, 9.81], atol=0.02)
    np.testing.assert_allclose(f.truth.pos, start, atol=0.01)


def test_flying_into_a_wall_is_reported_as_a_crash(quiet_sim):
    sim = quiet_sim
    start = np.array([2.5, 0.0, 1.0])
    control = _hover_controller(sim, start, vel=np.array([1.0, 0.0, 0.0]))  # room wall at x = 3 m
    f = sim.reset(start, 0.0, control)
    for _ in range(30):
        f = sim.step_frame(control)
        if f.crashed:
            break
    assert f.crashed and sim.crash_body in sim.scene.body_ids


def test_reset_rejects_a_pose_inside_an_obstacle(quiet_sim):
    with pytest.raises(ValueError, match="free space"):
        quiet_sim.reset(np.array([10.0, 0.0, 1.0]), 0.0, _hover_controller(quiet_sim, np.zeros(3)))


def test_staggered_views_record_their_capture_times():
    from dataclasses import replace
    from envs.tof import ToFConfig

    cfg = replace(SimConfig().without_noise(), tof=ToFConfig(noise=False, stagger=True, stagger_dt_s=0.008))
    with Simulation("empty_room", seed=0, config=cfg) as sim:
        start = np.array([0.0, 0.0, 1.0])
        control = _hover_controller(sim, start)
        f = sim.reset(start, 0.0, control)
        f = sim.step_frame(control)
        assert f.view_t is not None and f.view_t[-1] == pytest.approx(f.t)
        # Views 8 ms apart ending at the frame time, each on the nearest physics step (1/600 s).
        np.testing.assert_allclose(f.view_t, f.t - 0.008 * np.arange(5, -1, -1), atol=0.5 / 600 + 1e-12)


def test_rest_period_is_configurable_and_validated():
    # One frame of rest: the stream starts at the last IMU sample at or before tau_{-1} = -1/15 s.
    cfg = SimConfig(rest_s=1.0 / 15.0).without_noise()
    with Simulation("empty_room", seed=0, config=cfg) as sim:
        start = np.array([0.0, 0.0, 1.0])
        sim.reset(start, 0.0, _hover_controller(sim, start), record=True)
        assert sim.log.arrays()["t"][0] == pytest.approx(-0.07)
        assert sim.rest_imu.shape == (15, 6)
    for bad in (0.0, 0.05, 11.0, float("nan")):
        with pytest.raises(ValueError, match="rest_s"):
            SimConfig(rest_s=bad)


def test_interp_columns_is_np_interp_per_column():
    from envs.imu_window import interp_columns

    rng = np.random.default_rng(0)
    for n in (1, 2, 3, 5, 32):
        bt = np.cumsum(rng.uniform(0.001, 0.01, n)) - 0.05
        samples = rng.standard_normal((n, 6)) * rng.uniform(0.1, 20.0, 6)
        samples[0, 2] = samples[min(1, n - 1), 2]  # a flat stretch
        if n > 3:
            samples[2, 4] = np.inf  # a non-finite sample: np.interp's NaN retry
        ts = np.concatenate([np.linspace(bt[0] - 0.01, bt[-1] + 0.01, 40), bt, [np.nan]])
        for dtype in (np.float64, np.float32):
            out = np.empty((len(ts), 6), dtype=dtype)
            interp_columns(ts, bt, samples, out)
            expect = np.stack([np.interp(ts, bt, samples[:, c]) for c in range(6)], axis=1).astype(dtype)
            np.testing.assert_array_equal(out, expect)
    with pytest.raises(ValueError, match="no samples"):
        interp_columns(np.zeros(2), np.zeros(0), np.zeros((0, 6)), np.zeros((2, 6)))
