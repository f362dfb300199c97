"""Open-loop metrics (DESIGN section 10) on hand-made trajectories with known answers, and ATE against evo."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from estimator.data import relative_motion
from estimator.metrics import aggregate, ate_p, edr_pct, integrate, rpe, trajectory_metrics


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


def test_aggregate_means_and_failure_rate():
    pos, rot = _line()
    ms = [trajectory_metrics(pos + [0.1, 0, 0], rot, pos, rot), trajectory_metrics(1.3 * pos, rot, pos, rot)]
    agg = aggregate(ms)
    assert agg["num_sequences"] == 2
    assert agg["ate_p"] == pytest.approx((ms[0]["ate_p"] + ms[1]["ate_p"]) / 2)
    assert agg["edr_pct"] == pytest.approx((2.0 + 30.0) / 2)
    assert agg["failure_rate_pct"] == pytest.approx(50.0)


def test_ate_matches_evo_ape_without_alignment():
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
