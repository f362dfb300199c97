"""The paper's training objective on hand-made trajectories with known values."""

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from estimator.losses import LossConfig, tio_loss


def _straight(b=2, t=40, step=(0.02, 0.0, 0.0)):
    dp = torch.tensor(step, dtype=torch.float64).expand(b, t, 3).clone()
    dphi = torch.zeros(b, t, 3, dtype=torch.float64)
    rot0 = torch.eye(3, dtype=torch.float64).expand(b, 3, 3).clone()
    return dp, dphi, rot0


def _sl1(x, beta):
    x = abs(x)
    return 0.5 * x * x / beta if x < beta else x - 0.5 * beta


def test_loss_is_zero_when_the_prediction_equals_the_truth():
    g = torch.Generator().manual_seed(0)
    dp = 0.03 * torch.randn(3, 40, 3, generator=g, dtype=torch.float64)
    dphi = 0.05 * torch.randn(3, 40, 3, generator=g, dtype=torch.float64)
    rot0 = torch.linalg.qr(torch.randn(3, 3, 3, generator=g, dtype=torch.float64))[0]
    rot0 = rot0 * torch.linalg.det(rot0)[:, None, None]  # proper rotations
    pred_dp, pred_dphi = dp.clone().requires_grad_(), dphi.clone().requires_grad_()
    out = tio_loss(pred_dp, pred_dphi, dp, dphi, rot0)
    for key, val in out.items():
        assert abs(float(val.detach())) < 1e-9, key
    out["loss"].backward()
    assert torch.isfinite(pred_dp.grad).all() and torch.isfinite(pred_dphi.grad).all()


def test_constant_translation_offset_gives_the_known_terms():
    dp, dphi, rot0 = _straight(t=40)
    c = 0.01  # m offset on x, below beta_p = 0.05 (quadratic branch)
    out = tio_loss(dp + torch.tensor([c, 0.0, 0.0], dtype=torch.float64), dphi, dp, dphi, rot0)
    assert float(out["step"]) == pytest.approx(_sl1(c, 0.05) / 3, rel=1e-9)
    # Identity rotations: the h-step position error is h * c on x; each horizon is component-averaged.
    mh = np.mean([_sl1(h * c, 0.05) / 3 for h in (4, 8, 16, 32)])
    assert float(out["mh_p"]) == pytest.approx(mh, rel=1e-9)
    assert float(out["mh_r"]) == pytest.approx(0.0, abs=1e-12)
    assert float(out["res"]) == pytest.approx(0.0, abs=1e-15)  # constant error: no jitter
    # Path ratio 0.03 / 0.02 = 1.5 -> SL1_0.1(0.5) = 0.45.
    assert float(out["scale"]) == pytest.approx(0.45, rel=1e-9)
    total = out["step"] + 0.02 * out["mh_p"] + 0.005 * (out["mh_r"] + out["scale"] + out["res"])
    assert float(out["loss"]) == pytest.approx(float(total), rel=1e-12)


def test_scale_term_of_a_twice_as_long_path():
    dp, dphi, rot0 = _straight(t=20)
    out = tio_loss(2.0 * dp, dphi, dp, dphi, rot0)
    assert float(out["scale"]) == pytest.approx(1.0 - 0.05, rel=1e-9)  # SL1_0.1(2 - 1)


def test_scale_term_leaves_out_windows_that_barely_move():
    dp, dphi, rot0 = _straight(b=2, t=20)  # 0.4 m of true path per window
    dp[1] = 1e-4  # window 1 hovers: 3.5 mm of true path
    pred = dp.clone()
    pred[0] *= 2.0  # window 0: twice its path, ratio 2
    pred[1] = 0.01  # window 1: 0.35 m of predicted jitter, ratio 100
    out = tio_loss(pred, dphi, dp, dphi, rot0)
    assert float(out["scale"]) == pytest.approx(1.0 - 0.05, rel=1e-9)  # window 0 alone
    paper = tio_loss(pred, dphi, dp, dphi, rot0, LossConfig(scale_min_path_m=0.0))
    assert float(paper["scale"]) == pytest.approx(((1.0 - 0.05) + (100.0 - 1.0 - 0.05)) / 2, rel=1e-9)
    hover = tio_loss(pred[1:], dphi[1:], dp[1:], dphi[1:], rot0[1:])
    assert float(hover["scale"]) == 0.0 and torch.isfinite(hover["loss"])
    with pytest.raises(ValueError, match="scale_min_path_m"):
        LossConfig(scale_min_path_m=-0.1)


def test_multi_horizon_terms_equal_a_hand_computed_sum():
    rng = np.random.default_rng(3)
    t_len = 6
    dp = rng.normal(0, 0.03, (1, t_len, 3))
    dphi = rng.normal(0, 0.1, (1, t_len, 3))
    pdp = dp + rng.normal(0, 0.02, dp.shape)
    pdphi = dphi + rng.normal(0, 0.05, dphi.shape)
    r0 = Rotation.from_rotvec([0.3, -0.2, 1.0])
    cfg = LossConfig(horizons_p=(2, 4, 8), horizons_r=(3, 5))  # 8 > T: skipped as an invalid horizon

    def poses(d_p, d_phi):
        r, p = [r0], [np.zeros(3)]
        for k in range(t_len):
            p.append(p[-1] + r[-1].apply(d_p[0, k]))
            r.append(r[-1] * Rotation.from_rotvec(d_phi[0, k]))
        return r, np.array(p)

    r_hat, p_hat = poses(pdp, pdphi)
    r_gt, p_gt = poses(dp, dphi)
    mh_p = []
    for h in (2, 4):
        vals = [_sl1(e, 0.05) for t in range(t_len + 1 - h) for e in (p_hat[t + h] - p_hat[t]) - (p_gt[t + h] - p_gt[t])]
        mh_p.append(np.mean(vals))
    mh_r = []
    for h in (3, 5):
        vals = []
        for t in range(t_len + 1 - h):
            d_hat = r_hat[t].inv() * r_hat[t + h]
            d_gt = r_gt[t].inv() * r_gt[t + h]
            vals.append(np.linalg.norm((d_hat.inv() * d_gt).as_rotvec()))
        mh_r.append(np.mean(vals))
    t = lambda a: torch.tensor(a, dtype=torch.float64)
    out = tio_loss(t(pdp), t(pdphi), t(dp), t(dphi), t(r0.as_matrix())[None], cfg)
    assert float(out["mh_p"]) == pytest.approx(np.mean(mh_p), rel=1e-9)
    assert float(out["mh_r"]) == pytest.approx(np.mean(mh_r), rel=1e-6)
    e = pdp - dp
    res = np.mean([_sl1(v, 0.02) for v in (e[0, 1:] - e[0, :-1]).ravel()])
    assert float(out["res"]) == pytest.approx(res, rel=1e-9)


def test_rotation_error_enters_the_step_and_rotation_horizon_terms():
    dp, dphi, rot0 = _straight(b=1, t=16)
    w = 0.01  # rad per frame of extra yaw
    out = tio_loss(dp, dphi + torch.tensor([0.0, 0.0, w], dtype=torch.float64), dp, dphi, rot0)
    assert float(out["step"]) == pytest.approx(_sl1(w, 0.02) / 3, rel=1e-9)
    # Over h frames the extra yaw is h * w: horizons 4, 8, 16 give 0.04, 0.08, 0.16 rad.
    assert float(out["mh_r"]) == pytest.approx(np.mean([4 * w, 8 * w, 16 * w]), rel=1e-6)


def test_config_validation_names_the_bad_value():
    with pytest.raises(ValueError, match="beta_p"):
        LossConfig(beta_p=0.0)
    with pytest.raises(ValueError, match="horizons_r"):
        LossConfig(horizons_r=(0, 4))
