"""The compiled pose update (estimator.pose_kernel) agrees with its numpy forms, gyro_delta_phi and integrate_step."""

import numpy as np

from estimator.constants import FRAME_DT_S
from estimator.pose import integrate_step
from estimator.pose_kernel import advance_poses
from estimator.streaming import gyro_delta_phi


def _batch(n: int, rng: np.random.Generator):
    pos = rng.normal(size=(n, 3))
    quat = rng.normal(size=(n, 4))  # not unit: normalised by both forms
    dp, dphi = 0.05 * rng.normal(size=(n, 3)), 0.2 * rng.normal(size=(n, 3))
    imu = rng.normal(scale=[3.0, 3.0, 3.0, 2.0, 2.0, 10.0], size=(n, 8, 6)).astype(np.float32)
    offset = 0.01 * rng.normal(size=(n, 6))
    dphi[0] = 0.0  # the small-angle branch of the exponential
    imu[1, :, :3] = offset[1, :3]  # a still gyro: a zero increment
    return pos, quat, dp, dphi, imu, offset


def _advance(pos, quat, dp, dphi, imu, offset, has_prev, gyro):
    n = len(pos)
    out = np.empty((n, 3)), np.empty((n, 4)), np.empty((n, 3))
    advance_poses(pos, quat, dp, dphi, imu, offset, has_prev, gyro, FRAME_DT_S, *out)
    return out


def test_the_model_rotation_is_integrate_step():
    pos, quat, dp, dphi, imu, offset = _batch(64, np.random.default_rng(0))
    got_pos, got_quat, got_dphi = _advance(pos, quat, dp, dphi, imu, offset, np.ones(64, bool), False)
    want_pos, want_quat = integrate_step(pos, quat, dp, dphi)
    np.testing.assert_array_equal(got_dphi, dphi)
    np.testing.assert_allclose(got_pos, want_pos, rtol=0, atol=1e-14)
    np.testing.assert_allclose(got_quat, want_quat, rtol=0, atol=1e-14)
    assert (got_quat[:, 3] >= 0).all()


def test_the_gyro_rotation_is_gyro_delta_phi_and_zero_without_a_previous_frame():
    pos, quat, dp, dphi, imu, offset = _batch(64, np.random.default_rng(1))
    has_prev = np.arange(64) % 5 != 0
    got_pos, got_quat, got_dphi = _advance(pos, quat, dp, dphi, imu, offset, has_prev, True)
    want_dphi = np.where(has_prev[:, None], gyro_delta_phi(imu.astype(np.float64) - offset[:, None]), 0.0)
    np.testing.assert_allclose(got_dphi, want_dphi, rtol=0, atol=1e-14)
    np.testing.assert_array_equal(got_dphi[~has_prev], 0.0)
    want_pos, want_quat = integrate_step(pos, quat, dp, want_dphi)
    np.testing.assert_allclose(got_pos, want_pos, rtol=0, atol=1e-14)
    np.testing.assert_allclose(got_quat, want_quat, rtol=0, atol=1e-14)
