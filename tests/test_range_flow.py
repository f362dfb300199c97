"""The range-flow solve (estimator.range_flow) on analytic depth grids of a box room: it recovers a known body
increment, holds what no surface constrains at the prior, and the model's geometry token goes through both forms."""

import numpy as np
import pytest
import torch

from estimator import TIOFormer, TIOFormerConfig
from estimator import preprocess as pp
from estimator.range_flow import NUM_FEATURES, PRIOR_TRANSLATION_M, range_flow, range_flow_features
from estimator.rotations import rotvec_to_quat, quat_to_matrix
from estimator.tof_icp import IcpConfig, sensor_origins, zone_rays


def box_depths(pos, rot, half_extent, axes=(0, 1, 2)) -> np.ndarray:
    """Perpendicular depths (6, 8, 8) [m] of every zone centre ray in an axis-aligned box room centred at the origin
    with walls only on `axes` (an open axis sees nothing: depth 0)."""
    rays = zone_rays(IcpConfig()) @ rot.T  # world directions, unit boresight component
    origins = sensor_origins(IcpConfig()) @ rot.T + pos
    depth = np.full(rays.shape[:-1], np.inf)
    for ax in axes:
        for sign in (-1.0, 1.0):
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (sign * half_extent[ax] - origins[:, None, None, ax]) / rays[..., ax]
            depth = np.where((t > 0) & (t < depth), t, depth)
    return np.where(np.isfinite(depth) & (depth <= 4.0), depth, 0.0)


def pair_input(d0: np.ndarray, d1: np.ndarray) -> torch.Tensor:
    """The model input X (1, 6, 4, 8, 8) of two depth frames (status 0 where a target is seen)."""
    frames = np.stack([d0, d1])
    r = torch.tensor(frames[None], dtype=torch.float64)
    a = pp.reliability(r, torch.where(r > 0, 0, 255))
    return pp.preprocess_sequence(r, a)[:, 0]


def test_translation_and_rotation_of_a_box_room_are_recovered():
    half = np.array([1.6, 1.2, 1.1])
    p0, rot0 = np.array([0.2, -0.1, 0.05]), quat_to_matrix(rotvec_to_quat(np.array([0.03, -0.02, 0.4])))
    dp, dphi = np.array([0.02, -0.015, 0.008]), np.array([0.004, -0.003, 0.02])  # body frame of frame 0
    rot1 = rot0 @ quat_to_matrix(rotvec_to_quat(dphi))
    p1 = p0 + rot0 @ dp
    out = range_flow(pair_input(box_depths(p0, rot0, half), box_depths(p1, rot1, half)))
    # One linearisation of 8x8 zones of ~5.6 deg: sub-millimetre on a frame's motion of ~2.7 cm.
    np.testing.assert_allclose(out["delta_p"][0].numpy(), dp, atol=1e-3)
    np.testing.assert_allclose(out["delta_phi"][0].numpy(), dphi, atol=1.5e-3)
    assert (out["used"] > 0.5).all()


def test_an_axis_no_surface_constrains_stays_at_the_prior():
    half = np.array([1.6, 1.2, 1.1])
    rot = np.eye(3)
    p0, dp = np.zeros(3), np.array([0.03, 0.01, -0.01])
    out = range_flow(pair_input(box_depths(p0, rot, half, axes=(1, 2)), box_depths(p0 + dp, rot, half, axes=(1, 2))))
    est = out["delta_p"][0].numpy()
    assert abs(est[0]) < 0.002  # a corridor along x: its motion is not seen
    np.testing.assert_allclose(est[1:], dp[1:], atol=1e-3)
    # Zones that straddle the corridor's wall-ceiling corners read a slanted gradient: a trace of x information,
    # two orders of magnitude below the walls' y information.
    assert out["info"][0, 0] < 1e-2 * out["info"][0, 1]


def test_unseen_zones_carry_no_information_and_a_still_scene_reads_zero():
    half = np.array([1.6, 1.2, 1.1])
    d = box_depths(np.zeros(3), np.eye(3), half)
    still = range_flow(pair_input(d, d))  # exactly repeated ranges: zero motion, full information
    assert torch.allclose(still["delta_p"], torch.zeros(1, 3, dtype=torch.float64), atol=1e-9)
    assert (still["info"][0, :3] > 1e2 / PRIOR_TRANSLATION_M**2).all()  # the data, not the prior, decide
    blind = range_flow(pair_input(np.zeros_like(d), np.zeros_like(d)))
    assert torch.equal(blind["info"], torch.zeros_like(blind["info"])) and (blind["used"] == 0).all()
    feats = range_flow_features(pair_input(d, d), 0.05, 0.05)
    assert feats.shape == (1, NUM_FEATURES) and torch.isfinite(feats).all()


@pytest.mark.parametrize("inputs,geometry", [("tof_imu", "range_flow"), ("tof_only", "range_flow"),
                                             ("tof_imu", "range_flow_gated")])
def test_the_geometry_token_streams_as_it_trains(inputs, geometry):
    torch.manual_seed(0)
    cfg = TIOFormerConfig(inputs=inputs, geometry=geometry, memory="kv4_fifo2", chunk_size=2, d_model=32,
                          cnn_channels=(8, 8, 16), imu_channels=(8, 16, 16), view_ff=32, temporal_ff=48,
                          summary_hidden=32, head_hidden=32, temporal_layers=2)
    model = TIOFormer(cfg).eval()
    if model.gate is not None:  # a gate that depends on its input, not the constant of its initialisation
        torch.nn.init.normal_(model.gate[-1].weight, std=0.5)
    r = 1.0 + torch.rand(1, 9, 6, 8, 8, generator=torch.Generator().manual_seed(1))
    x = pp.preprocess_sequence(r, pp.reliability(r, torch.zeros_like(r)))
    imu = torch.zeros(1, 8, 8, 6)
    imu[..., 5] = 9.81
    with torch.no_grad():
        whole = model(x, imu)["delta_p"][0]
        state, steps = None, []
        for t in range(x.shape[1]):
            out, state = model.step(x[:, t], imu[:, t], state)
            steps.append(out["delta_p"][0])
    torch.testing.assert_close(torch.stack(steps), whole, atol=1e-6, rtol=1e-5)


def test_an_open_gate_passes_the_range_flow_translation_through():
    cfg = TIOFormerConfig(geometry="range_flow_gated", memory="kv4_fifo2", chunk_size=2, d_model=32,
                          cnn_channels=(8, 8, 16), imu_channels=(8, 16, 16), view_ff=32, temporal_ff=48,
                          summary_hidden=32, head_hidden=32, temporal_layers=2)
    model = TIOFormer(cfg).eval()
    half = np.array([2.0, 1.5, 1.2])
    p0, rot = np.array([0.1, -0.2, 0.0]), np.eye(3)
    x = pair_input(box_depths(p0, rot, half), box_depths(p0 + np.array([0.02, -0.01, 0.005]), rot, half))
    x = x.float()
    imu = torch.zeros(1, 8, 6)
    imu[..., 5] = 9.81
    with torch.no_grad():
        torch.nn.init.constant_(model.gate[-1].bias, 50.0)  # g = 1: the solve's translation alone
        out, _ = model.step(x, imu, None)
        torch.testing.assert_close(out["delta_p"], range_flow(x)["delta_p"], atol=1e-6, rtol=1e-5)
        torch.nn.init.constant_(model.gate[-1].bias, -50.0)  # g = 0: the head alone
        closed, _ = model.step(x, imu, None)
        assert not torch.allclose(closed["delta_p"], out["delta_p"], atol=1e-4)


def test_geometry_needs_tof_input():
    with pytest.raises(ValueError, match="geometry"):
        TIOFormerConfig(inputs="imu_only", geometry="range_flow")
