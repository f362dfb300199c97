"""The onboard Mahony attitude filter: start-up calibration, tilt convergence, and its two code paths."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from envs.attitude import AttitudeConfig, AttitudeFilter
from envs.rotations import quat_to_tilt
from estimator.constants import GRAVITY_MPS2
from estimator.rotations import quat_to_matrix

DT = 1.0 / 200.0  # s, the IMU period (docs/design.md section 5)


def test_one_env_float_path_equals_the_batched_array_path():
    rng = np.random.default_rng(3)
    gyro = rng.normal(0.0, 0.5, (400, 3))
    acc = np.array([0.0, 0.0, GRAVITY_MPS2]) + rng.normal(0.0, 2.0, (400, 3))
    acc[50] = [0.0, 0.0, 0.1]  # an untrusted (free-fall) sample skips the tilt correction
    q0 = np.array([0.1, -0.05, 0.3, 1.0])
    single = AttitudeFilter(num_envs=1)
    batch = AttitudeFilter(num_envs=3)
    single.reset(q0[None])
    batch.reset(np.tile(q0, (3, 1)))
    for g, a in zip(gyro, acc):
        qs = single.update(g[None], a[None], DT)
        qb = batch.update(np.tile(g, (3, 1)), np.tile(a, (3, 1)), DT)
    np.testing.assert_allclose(qb, np.tile(qs, (3, 1)), atol=1e-12)
    np.testing.assert_allclose(batch.bias, np.tile(single.bias, (3, 1)), atol=1e-12)


def test_calibration_takes_the_mean_gyro_as_the_bias():
    cfg = AttitudeConfig(bias_calibration_s=10 * DT)
    f = AttitudeFilter(cfg)
    f.reset(np.array([[0.0, 0.0, 0.0, 1.0]]))
    gyro = np.random.default_rng(0).normal(0.01, 0.002, (10, 3))
    for g in gyro:
        assert f.calibrating[0]
        f.update(g[None], np.array([[0.0, 0.0, GRAVITY_MPS2]]), DT)
    assert not f.calibrating[0]
    np.testing.assert_allclose(f.bias[0], gyro.mean(axis=0), atol=1e-15)


def test_a_wrong_initial_tilt_converges_to_the_accelerometers_gravity_at_rate_kp():
    cfg = AttitudeConfig(kp=1.0, ki=0.0, bias_calibration_s=0.0)
    f = AttitudeFilter(cfg)
    tilt = 0.2  # rad about x
    f.reset(np.array([[np.sin(tilt / 2), 0.0, 0.0, np.cos(tilt / 2)]]))
    level_acc = np.array([[0.0, 0.0, GRAVITY_MPS2]])  # truly level and still
    errors = []
    for k in range(int(5.0 / DT)):
        q = f.update(np.zeros((1, 3)), level_acc, DT)
        up = quat_to_matrix(q[0])[2]  # world z in body coordinates
        errors.append(np.arccos(np.clip(up[2], -1.0, 1.0)))
    # First-order decay with time constant 1/kp = 1 s (small-angle): after 1 s about e^-1 of the tilt.
    assert abs(errors[int(1.0 / DT) - 1] / tilt - np.exp(-1.0)) < 0.03
    assert errors[-1] < 0.01 * tilt


def test_quat_to_tilt_is_the_angle_between_body_and_world_z():
    q = Rotation.from_euler("ZYX", [[1.2, 0.0, 0.0], [0.3, math.radians(20.0), 0.0],
                                    [-2.0, 0.0, math.radians(-35.0)], [0.0, math.pi, 0.0]]).as_quat()
    np.testing.assert_allclose(quat_to_tilt(q), [0.0, math.radians(20.0), math.radians(35.0), math.pi], atol=1e-7)
    assert float(quat_to_tilt(2.0 * q[1])) == pytest.approx(math.radians(20.0))  # unnormalised input


def test_one_env_yaw_correction_gives_the_batched_forms_bits():
    """AttitudeFilter.correct_yaw of one env (Python floats) against its batched form on the same filter states."""
    rng = np.random.default_rng(4)
    for _ in range(300):
        q = rng.normal(size=4)
        one, batched = AttitudeFilter(num_envs=1), AttitudeFilter(num_envs=1)
        one.quat[:] = batched.quat[:] = q / np.linalg.norm(q)
        yaw = rng.uniform(-4.0, 4.0, 1)
        one.correct_yaw(yaw)
        batched.correct_yaw(yaw, env_ids=np.array([0]))  # env_ids given: the batched form
        np.testing.assert_array_equal(one.quat, batched.quat)
