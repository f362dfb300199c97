"""Open-loop metrics (docs/design.md section 10) on hand-made trajectories with known answers, and ATE against evo."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from estimator.data import relative_motion
from estimator.metrics import aggregate, ate_p, ate_p_aligned, edr_pct, rigid_alignment, rpe, trajectory_metrics
from estimator.pose import integrate, integrate_step
from estimator.rotations import quat_left, quat_multiply, quat_right, quat_to_matrix


def _line(n=51, step=0.1):
    pos = np.zeros((n, 3))
    pos[:, 0] = step * np.arange(n)
    rot = np.repeat(np.eye(3)[None], n, axis=0)
    return pos, rot


def _random_flight(rng, n=80):
    dp = rng.normal(0, 0.02, (n - 1, 3))
    dphi = rng.normal(0, 0.05, (n - 1, 3))
    return integrate(dp, dphi, rng.normal(0, 1, 3), Rotation.random(random_state=1).as_matrix())


def test_constant_offset_gives_its_norm_as_ate_and_no_relative_error():
    pos, rot = _line()
    est = pos + np.array([0.3, 0.4, 0.0])
    m = trajectory_metrics(est, rot, pos, rot)
    assert m["ate_p"] == pytest.approx(0.5, rel=1e-12)
    assert m["rpe_p"] == pytest.approx(0.0, abs=1e-12)
    assert m["rpe_r_deg"] == pytest.approx(0.0, abs=1e-9)
    assert m["edr_pct"] == pytest.approx(0.5 / 5.0 * 100.0, rel=1e-12)  # 0.5 m drift over a 5 m line
    assert m["path_length_m"] == pytest.approx(5.0)


def test_aligned_ate_removes_a_rigid_motion_and_keeps_what_is_not_rigid():
    rng = np.random.default_rng(3)
    pos, _ = _random_flight(rng)
    rot = Rotation.from_euler("zyx", [25.0, -8.0, 4.0], degrees=True).as_matrix()
    moved = pos @ rot.T + np.array([0.7, -0.2, 1.1])
    assert ate_p(moved, pos) > 0.1
    assert ate_p_aligned(moved, pos) == pytest.approx(0.0, abs=1e-9)
    r, t = rigid_alignment(moved, pos)
    assert np.allclose(r @ rot, np.eye(3), atol=1e-9) and np.linalg.det(r) == pytest.approx(1.0)
    # A mirror image is not a rigid motion: the reflection stays in the error.
    assert ate_p_aligned(pos * np.array([1.0, -1.0, 1.0]), pos) > 0.05
    # A scale error is not removed either (no scale in the alignment): on a line through the origin
    # scaled by 1.1 the best rigid fit leaves the residual of the centred 10 %.
    line, _ = _line()
    centred = line - line.mean(axis=0)
    assert ate_p_aligned(1.1 * line, line) == pytest.approx(np.sqrt(np.mean(np.sum((0.1 * centred) ** 2, -1))), rel=1e-9)
    assert ate_p_aligned(moved, pos) <= ate_p(moved, pos)
    with pytest.raises(ValueError, match="equal shape"):
        ate_p_aligned(pos[:5], pos[:6])


def test_ten_percent_scale_error_on_a_line():
    pos, rot = _line(n=51, step=0.1)
    est = 1.1 * pos
    m = trajectory_metrics(est, rot, pos, rot)
    assert m["ate_p"] == pytest.approx(np.sqrt(np.mean((0.1 * pos[:, 0]) ** 2)), rel=1e-12)
    assert m["rpe_p"] == pytest.approx(0.01, rel=1e-9)  # 1 cm too far every frame
    assert m["edr_pct"] == pytest.approx(10.0, rel=1e-9)
    assert not m["failed"]
    assert trajectory_metrics(1.25 * pos, rot, pos, rot)["failed"]  # EDR 25 % > 20 %


def test_constant_yaw_rate_error_gives_rpe_r_in_degrees():
    pos, rot = _line(n=31)
    rate = np.radians(0.5)  # rad per frame
    rot_est = Rotation.from_rotvec(np.outer(np.arange(31) * rate, [0, 0, 1])).as_matrix()
    _, rpe_r = rpe(pos, rot_est, pos, rot)
    assert rpe_r == pytest.approx(0.5, rel=1e-9)


def test_integrate_inverts_relative_motion():
    rng = np.random.default_rng(0)
    pos, rot = _random_flight(rng)
    dp, dphi = relative_motion(pos, rot)
    p2, r2 = integrate(dp, dphi, pos[0], rot[0])
    np.testing.assert_allclose(p2, pos, atol=1e-10)
    np.testing.assert_allclose(r2, rot, atol=1e-10)
    q0 = Rotation.from_matrix(rot[0]).as_quat()  # xyzw
    p3, _ = integrate(dp, dphi, pos[0], q0)
    np.testing.assert_allclose(p3, pos, atol=1e-10)


def test_the_per_frame_step_follows_the_whole_sequence_integration():
    rng = np.random.default_rng(1)
    pos, rot = _random_flight(rng)
    dp, dphi = relative_motion(pos, rot)
    p, q = pos[:1], Rotation.from_matrix(rot[0]).as_quat()[None]
    for k in range(len(dp)):
        p, q = integrate_step(p, q, dp[k][None], dphi[k][None])
        np.testing.assert_allclose(p[0], pos[k + 1], atol=1e-10)
        np.testing.assert_allclose(quat_to_matrix(q[0]), rot[k + 1], atol=1e-10)
        assert q[0, 3] >= 0.0


def test_the_product_matrices_give_the_hamilton_product():
    a, b = Rotation.random(50, random_state=2).as_quat(), Rotation.random(50, random_state=3).as_quat()
    ab = quat_multiply(a, b)
    np.testing.assert_allclose((quat_left(a) @ b[..., None])[..., 0], ab, atol=1e-15)
    np.testing.assert_allclose((quat_right(b) @ a[..., None])[..., 0], ab, atol=1e-15)


def test_aggregate_means_and_failure_rate():
    pos, rot = _line()
    ms = [trajectory_metrics(pos + [0.1, 0, 0], rot, pos, rot), trajectory_metrics(1.3 * pos, rot, pos, rot)]
    agg = aggregate(ms)
    assert agg["num_sequences"] == 2
    assert agg["ate_p"] == pytest.approx((ms[0]["ate_p"] + ms[1]["ate_p"]) / 2)
    assert agg["edr_pct"] == pytest.approx((2.0 + 30.0) / 2)
    assert agg["failure_rate_pct"] == pytest.approx(50.0)


def test_ate_matches_evo_ape_without_and_with_alignment():
    from evo.core import metrics as evo_metrics
    from evo.core.trajectory import PosePath3D

    rng = np.random.default_rng(7)
    pos_gt, rot_gt = _random_flight(rng)
    pos_est, rot_est = _random_flight(rng)
    wxyz = lambda r: np.roll(Rotation.from_matrix(r).as_quat(), 1, axis=-1)  # evo wants (w, x, y, z)
    ref = PosePath3D(positions_xyz=pos_gt, orientations_quat_wxyz=wxyz(rot_gt))
    est = PosePath3D(positions_xyz=pos_est, orientations_quat_wxyz=wxyz(rot_est))
    ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    assert ate_p(pos_est, pos_gt) == pytest.approx(ape.get_statistic(evo_metrics.StatisticsType.rmse), rel=1e-10)
    est.align(ref, correct_scale=False)  # evo_ape --align
    ape.process_data((ref, est))
    assert ate_p_aligned(pos_est, pos_gt) == pytest.approx(ape.get_statistic(evo_metrics.StatisticsType.rmse),
                                                           rel=1e-9)


def test_edr_of_zero_length_path_is_infinite_and_mismatched_shapes_raise():
    pos = np.zeros((5, 3))
    assert edr_pct(pos + 1, pos) == float("inf")
    with pytest.raises(ValueError, match="match"):
        trajectory_metrics(pos[:4], np.zeros((4, 3, 3)), pos, np.zeros((5, 3, 3)))


def test_increment_agreement_reads_the_gain_and_correlation_of_summed_increments():
    from estimator.metrics import increment_agreement

    rng = np.random.default_rng(0)
    true = [rng.normal(0.0, 0.01, (47, 3)), rng.normal(0.0, 0.01, (30, 3))]
    half = [0.5 * t for t in true]
    a = increment_agreement(half, true, 4)
    assert a["num_windows"] == 47 // 4 + 30 // 4
    np.testing.assert_allclose(a["slope"], 0.5, atol=1e-12)
    np.testing.assert_allclose(a["corr"], 1.0, atol=1e-12)
    # Window sums by hand for the x axis: sum of frames 4k..4k+3 in each sequence (the tail dropped).
    sums_t = np.concatenate([t[: len(t) // 4 * 4, 0].reshape(-1, 4).sum(1) for t in true])
    noisy = [t + rng.normal(0.0, 0.01, t.shape) for t in true]
    b = increment_agreement(noisy, true, 4)
    sums_p = np.concatenate([p[: len(p) // 4 * 4, 0].reshape(-1, 4).sum(1) for p in noisy])
    assert b["corr"][0] == pytest.approx(np.corrcoef(sums_p, sums_t)[0, 1], abs=1e-12)
    assert b["slope"][0] == pytest.approx(sums_p @ sums_t / (sums_t @ sums_t), abs=1e-12)
    zero = increment_agreement([np.zeros_like(t) for t in true], true, 1)
    assert np.isnan(zero["corr"]).all() and zero["slope"] == [0.0, 0.0, 0.0]
    with pytest.raises(ValueError, match="horizon"):
        increment_agreement(half, true, 0)
    with pytest.raises(ValueError, match="no sequence"):
        increment_agreement(half, true, 100)


def test_conditional_agreement_keeps_only_the_windows_of_its_bin():
    from estimator.metrics import conditional_agreement

    rng = np.random.default_rng(1)
    true = [rng.normal(0.0, 0.01, (40, 3))]
    # Frames 0-19 well seen (condition 0.9): the motion is read in full; frames 20-39 blind (0.1): halved.
    cond = [np.concatenate([np.full((20, 3), 0.9), np.full((20, 3), 0.1)])]
    pred = [np.concatenate([true[0][:20], 0.5 * true[0][20:]])]
    seen = conditional_agreement(pred, true, cond, 0.8, 1.0, 5)
    blind = conditional_agreement(pred, true, cond, 0.0, 0.5, 5)
    assert seen["num_windows"] == [4, 4, 4] and blind["num_windows"] == [4, 4, 4]
    np.testing.assert_allclose(seen["slope"], 1.0, atol=1e-12)
    np.testing.assert_allclose(blind["slope"], 0.5, atol=1e-12)
    # A window straddling both halves averages its condition: with horizon 8, window 2 (frames 16-23) has
    # mean 0.5 and falls in neither bin.
    assert conditional_agreement(pred, true, cond, 0.8, 1.0, 8)["num_windows"] == [2, 2, 2]
    empty = conditional_agreement(pred, true, cond, 2.0, 3.0, 5)
    assert empty["num_windows"] == [0, 0, 0] and np.isnan(empty["slope"]).all()
    with pytest.raises(ValueError, match="condition"):
        conditional_agreement(pred, true, [np.zeros((39, 3))], 0.0, 1.0, 5)


def test_frame_conditions_read_view_validity_per_axis_and_the_yaw_rate():
    from estimator.data import FlightSequence
    from estimator.evaluate import frame_conditions

    n = 4
    status = np.full((n, 6, 8, 8), 255, dtype=np.uint8)
    status[:, 0, :4] = 0  # front: half its zones valid
    status[:, 4, :2] = 10  # left: a quarter valid (newly acquired still counts)
    status[:, 3] = 0  # down: all valid
    yaw = 0.1 * np.arange(n)  # rad, 0.1 rad per frame = 1.5 rad/s
    seq = FlightSequence(range_mm=np.where(status == 255, 0, 1000).astype(np.uint16), status=status,
                         imu=np.zeros((n, 8, 6), np.float32), pos=np.zeros((n, 3)),
                         quat=Rotation.from_euler("z", yaw[:, None]).as_quat(), vel=np.zeros((n, 3)), name="c",
                         scene="empty_room", trajectory="line")
    c = frame_conditions(seq.status, seq.targets()[1])
    np.testing.assert_allclose(c["views"], np.tile([0.5, 0.25, 1.0], (n - 1, 1)))
    np.testing.assert_allclose(c["yaw"], 1.5, atol=1e-9)


def test_input_ablations_remove_one_modality_and_leave_the_other():
    import torch

    from estimator.evaluate import ablate_inputs
    from estimator.constants import GRAVITY_MPS2

    g = torch.Generator().manual_seed(0)
    x = torch.rand(2, 5, 6, 4, 8, 8, generator=g)  # (B, T, views, [D_{t-1}, D_t, gated difference, gate], 8, 8)
    imu = torch.randn(2, 5, 8, 6, generator=g)
    x0, imu0 = x.clone(), imu.clone()
    still, same_imu = ablate_inputs(x, imu, "tof_static")
    assert torch.equal(still[:, :, :, 0], x[:, :, :, 1]) and torch.equal(still[:, :, :, 1], x[:, :, :, 1])
    assert not still[:, :, :, 2].any() and same_imu is imu
    same_x, rest = ablate_inputs(x, imu, "imu_at_rest")
    assert same_x is x and not rest[..., :5].any() and torch.all(rest[..., 5] == GRAVITY_MPS2)
    assert torch.equal(x, x0) and torch.equal(imu, imu0)  # the inputs are left as they were
    with pytest.raises(ValueError, match="input ablation 'bogus'"):
        ablate_inputs(x, imu, "bogus")


def test_evaluate_refuses_an_ablation_of_a_reference_or_an_unknown_one():
    from estimator.evaluate import evaluate
    from estimator.model import TIOFormer, TIOFormerConfig

    with pytest.raises(ValueError, match="apply to a model"):
        evaluate("strapdown", [], ablate="imu_at_rest")
    with pytest.raises(ValueError, match="input ablation 'imu_off'"):
        evaluate(TIOFormer(TIOFormerConfig()), [], ablate="imu_off")
