"""Point-to-plane ToF ICP (estimator.tof_icp): its geometry against the simulator's ToF model, known motions between
two frames captured by that model in a box room recovered in both modes, a corridor's unconstrained axis held at zero
and flagged, and config checks."""

from __future__ import annotations

import numpy as np
import pytest

from envs.scenes import build_scene
from envs.tof import VIEW_BORESIGHT, ToFArray, ToFConfig
from estimator.data import relative_motion
from estimator.rotations import quat_multiply, quat_to_matrix, rotvec_to_quat
from estimator.tof_icp import IcpConfig, back_project, icp_increments, sensor_origins, zone_rays

NOISE_OFF = ToFConfig(noise=False)
# A tilted, yawed pose clear of the room's edges, and a one-frame motion of a fast flight (~1 m/s, ~1 rad/s).
START_POS = np.array([0.3, -0.2, 1.2])
START_QUAT = rotvec_to_quat(np.array([0.05, -0.08, 0.4]))
STEP_DP = np.array([0.05, -0.04, 0.02])  # m, body frame of the first pose
STEP_DPHI = np.array([0.01, -0.02, 0.06])  # rad


def capture_pair(pb_client: int, scene_name: str, size: tuple, dp: np.ndarray, dphi: np.ndarray,
                 quat0: np.ndarray = START_QUAT):
    """Two noise-free frames of the simulator's ToF model: at (START_POS, quat0) and after the body-frame motion
    (dp, dphi). Returns (range_mm (2, 6, 8, 8), status, pos (2, 3), quat (2, 4))."""
    scene = build_scene(scene_name, pb_client, seed=0, size=size)
    tof = ToFArray(NOISE_OFF)
    tof.reset()
    pos1 = START_POS + quat_to_matrix(quat0) @ dp
    quat1 = quat_multiply(quat0, rotvec_to_quat(dphi))
    frames = [tof.capture(pb_client, scene, p, q) for p, q in ((START_POS, quat0), (pos1, quat1))]
    return (np.stack([f[0] for f in frames]), np.stack([f[1] for f in frames]),
            np.stack([START_POS, pos1]), np.stack([quat0, quat1]))


def test_zone_rays_and_origins_match_the_simulator_geometry():
    tof = ToFArray(NOISE_OFF)
    rays = zone_rays()
    np.testing.assert_allclose(rays / np.linalg.norm(rays, axis=-1, keepdims=True), tof.zone_dirs_body, atol=1e-12)
    np.testing.assert_allclose((rays * VIEW_BORESIGHT[:, None, None, :]).sum(-1), 1.0, atol=1e-12)  # depth along b
    np.testing.assert_allclose(sensor_origins(), NOISE_OFF.mount_offset_m * VIEW_BORESIGHT, atol=1e-15)


def test_back_projected_zones_lie_on_the_room_walls(pb_client):
    size = (4.0, 3.0, 2.5)
    rng_mm, status, pos, quat = capture_pair(pb_client, "empty_room", size, STEP_DP, STEP_DPHI)
    pts, _, valid = back_project(rng_mm[0], status[0])
    world = pts[valid] @ quat_to_matrix(quat[0]).T + pos[0]
    half = np.array([size[0] / 2, size[1] / 2])
    # Each point's distance to the nearest face of the box [-2, 2] x [-1.5, 1.5] x [0, 2.5].
    gaps = np.stack([np.abs(np.abs(world[:, 0]) - half[0]), np.abs(np.abs(world[:, 1]) - half[1]),
                     np.abs(world[:, 2]), np.abs(world[:, 2] - size[2])], axis=1).min(axis=1)
    assert valid.mean() > 0.9
    assert gaps.max() < 2e-3  # 1 mm depth quantisation over a ray <= 1.08 x the depth, plus Bullet's 1 mm tolerance


@pytest.mark.parametrize("mode", ["tof", "true_rot"])
def test_known_motion_between_two_box_room_frames_is_recovered(pb_client, mode):
    rng_mm, status, pos, quat = capture_pair(pb_client, "empty_room", (4.0, 3.0, 2.5), STEP_DP, STEP_DPHI)
    true_dp, true_dphi = relative_motion(pos, quat_to_matrix(quat))
    np.testing.assert_allclose(true_dp[0], STEP_DP, atol=1e-12)
    prior = None if mode == "tof" else true_dphi
    dp, dphi, info = icp_increments(rng_mm, status, prior)
    assert dp.shape == dphi.shape == (1, 3)
    assert not info["degenerate"].any()
    assert info["pairs"][0] > 200
    # 1 mm depth quantisation averaged over ~300 pairs (measured: 0.05 mm, 0.006 deg); 10x margin.
    np.testing.assert_allclose(dp[0], true_dp[0], atol=5e-4)
    np.testing.assert_allclose(dphi[0], true_dphi[0], atol=np.radians(0.05))


def test_corridor_axis_without_a_surface_is_held_at_zero_and_flagged(pb_client):
    # 20 m corridor along world x, the drone yawed 0: its front and back views see nothing within 4 m, so body x is
    # unconstrained; the lateral and vertical motion are seen by the walls, floor and ceiling.
    dp_true = np.array([0.08, 0.03, -0.02])
    rng_mm, status, _, _ = capture_pair(pb_client, "corridor", (20.0, 2.0, 2.6), dp_true, np.zeros(3),
                                        quat0=np.array([0.0, 0.0, 0.0, 1.0]))
    for prior in (None, np.zeros((1, 3))):
        dp, _, info = icp_increments(rng_mm, status, prior)
        assert info["degenerate"][0].tolist() == [True, False, False]
        assert abs(dp[0, 0]) < 1e-3  # held at the zero prior, no explosion
        np.testing.assert_allclose(dp[0, 1:], dp_true[1:], atol=2e-3)


def test_a_still_pair_gives_zero_motion_and_rejects_bad_shapes(pb_client):
    rng_mm, status, _, _ = capture_pair(pb_client, "empty_room", (4.0, 3.0, 2.5), np.zeros(3), np.zeros(3))
    dp, dphi, _ = icp_increments(rng_mm, status)
    np.testing.assert_allclose(dp, 0.0, atol=1e-4)
    np.testing.assert_allclose(dphi, 0.0, atol=1e-4)
    with pytest.raises(ValueError, match="T-1, 3"):
        icp_increments(rng_mm, status, np.zeros((2, 3)))
    with pytest.raises(ValueError, match="6, 8, 8"):
        icp_increments(rng_mm[:, :5], status[:, :5])
    with pytest.raises(ValueError, match="at least 2 frames"):
        icp_increments(rng_mm[:1], status[:1])


@pytest.mark.parametrize("field, value", [("iterations", 0), ("huber_m", 0.0), ("max_planarity", 1.0),
                                          ("min_neighbours", 2), ("fov_deg", 180.0), ("gate_m", float("nan"))])
def test_config_rejects_out_of_range_values(field, value):
    with pytest.raises(ValueError, match=field):
        IcpConfig(**{field: value})
