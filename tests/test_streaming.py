"""StreamingOdometry: Eq. 1 integration, reset semantics, invalid readings, per-env reset, inputs."""

import numpy as np
import pytest
import torch

from estimator import Estimate, StreamingOdometry, TIOFormer, TIOFormerConfig
from estimator.imu_calibration import IMU_AT_REST

torch.set_num_threads(1)

SMALL = dict(d_model=32, cnn_channels=(8, 8, 16), imu_channels=(8, 16, 16), view_ff=32, temporal_ff=48,
             summary_hidden=32, head_hidden=32, temporal_layers=2)


def small_model(**kw) -> TIOFormer:
    torch.manual_seed(0)
    return TIOFormer(TIOFormerConfig(**{**SMALL, **kw})).eval()


def constant_model(dp, dphi) -> TIOFormer:
    """A real model whose pose head is set to output fixed increments (zero last-layer weights)."""
    m = small_model()
    with torch.no_grad():
        m.head[-1].weight.zero_()
        m.head[-1].bias.copy_(torch.tensor([*dp, *dphi]) / m.out_scale)
    return m


def frames(b: int, t: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    r = rng.integers(300, 3500, size=(t, b, 6, 8, 8)).astype(np.uint16)
    s = np.where(rng.random((t, b, 6, 8, 8)) < 0.2, 255, 0).astype(np.uint8)
    r[s == 255] = 0
    imu = rng.normal(0, 0.3, size=(t, b, 8, 6)).astype(np.float32)
    imu[..., 5] += 9.81
    return r, s, imu


def test_first_step_after_reset_returns_the_reset_pose():
    odo = StreamingOdometry(small_model(), num_envs=2)
    pos = np.array([[1.0, 2.0, 0.5], [-1.0, 0.0, 1.0]])
    quat = np.array([[0.0, 0.0, np.sin(0.3), np.cos(0.3)], [0.0, 0.0, 0.0, 1.0]])
    odo.reset(pos, quat)
    r, s, imu = frames(2, 2)
    est = odo.step(r[0], s[0], imu[0])
    assert isinstance(est, Estimate) and est.pos.dtype == np.float64
    np.testing.assert_array_equal(est.pos, pos)
    np.testing.assert_allclose(est.quat, quat, atol=1e-15)
    assert not est.delta_p.any() and not est.delta_phi.any()
    est = odo.step(r[1], s[1], imu[1])
    assert np.abs(est.pos - pos).max() > 0


def test_integration_of_known_increments_follows_eq1():
    dp, w = 0.01, 0.02  # m and rad per frame: forward motion while yawing, a circle of radius ~dp / w
    odo = StreamingOdometry(constant_model((dp, 0.0, 0.0), (0.0, 0.0, w)), num_envs=1)
    yaw0 = 0.4
    odo.reset(np.array([[0.5, 0.0, 1.0]]), np.array([[0.0, 0.0, np.sin(yaw0 / 2), np.cos(yaw0 / 2)]]))
    r, s, imu = frames(1, 101)
    for k in range(101):
        est = odo.step(r[k], s[k], imu[k])
    n = 100
    np.testing.assert_allclose(est.delta_p[0], [dp, 0, 0], atol=1e-8)
    np.testing.assert_allclose(est.delta_phi[0], [0, 0, w], atol=1e-8)
    dp, w = est.delta_p[0, 0], est.delta_phi[0, 2]  # the float32 increments actually integrated
    yaws = yaw0 + w * np.arange(n)  # p_t = p_{t-1} + R_{t-1} dp uses the orientation before the step
    want = np.array([0.5, 0.0, 1.0]) + dp * np.stack([np.cos(yaws).sum(), np.sin(yaws).sum(), 0.0])
    np.testing.assert_allclose(est.pos[0], want, atol=1e-9)
    yaw = 2 * np.arctan2(est.quat[0, 2], est.quat[0, 3])
    assert yaw == pytest.approx(yaw0 + w * n, abs=1e-9)


def test_streaming_estimates_equal_the_whole_sequence_forward():
    from estimator import preprocess
    from estimator.pose import integrate_step

    m = small_model(memory="kv4_fifo2", chunk_size=2, fusion="mean_pool")
    r, s, imu = frames(2, 60)
    odo = StreamingOdometry(m, num_envs=2)
    odo.reset(np.zeros((2, 3)), np.tile([0.0, 0.0, 0.0, 1.0], (2, 1)))
    est = [odo.step(r[k], s[k], imu[k]) for k in range(60)]
    range_m, a = preprocess.raw_to_metric(r.swapaxes(0, 1), s.swapaxes(0, 1))
    with torch.no_grad():
        out = m(preprocess.preprocess_sequence(range_m, a), torch.from_numpy(imu.swapaxes(0, 1)[:, 1:]),
                preprocess.view_validity(a[:, 1:]))
    dp, dphi = out["delta_p"].double().numpy(), out["delta_phi"].double().numpy()
    np.testing.assert_allclose(np.stack([e.delta_p for e in est[1:]], 1), dp, atol=1e-5)
    pos, quat = np.zeros((2, 3)), np.tile([0.0, 0.0, 0.0, 1.0], (2, 1))
    for k in range(59):
        pos, quat = integrate_step(pos, quat, dp[:, k], dphi[:, k])
    np.testing.assert_allclose(est[-1].pos, pos, atol=1e-5)


def test_nan_and_inf_readings_never_enter_the_state():
    odo = StreamingOdometry(small_model(), num_envs=2)
    odo.reset(np.zeros((2, 3)), np.tile([0.0, 0.0, 0.0, 1.0], (2, 1)))
    r, s, imu = frames(2, 30)
    r = r.astype(np.float32)
    r[5:10, 0, 2] = np.nan
    r[12, 1, :, 3:5] = np.inf
    imu[0] = np.nan  # before any finite sample: held at rest
    imu[7, 1, 2:6, 1] = np.nan
    imu[8, 0, :, 4] = -np.inf
    for k in range(30):
        est = odo.step(r[k], s[k], imu[k])
        assert np.isfinite(est.pos).all() and np.isfinite(est.quat).all()
    tensors = list(odo._mem.tensors.values()) + [odo._pre.prev_filled, odo._pre.prev_A, odo._last_imu]
    assert all(bool(torch.isfinite(t.float()).all()) for t in tensors)


@pytest.mark.parametrize("runtime", ["torch", "onnx", "torchscript"])
def test_a_non_finite_model_output_leaves_pose_and_memory_unchanged(runtime):
    if runtime == "onnx":
        pytest.importorskip("onnxruntime")
    model = small_model()
    with torch.no_grad():  # env-independent: every key, value and increment is NaN
        model.temporal.blocks[0].attn.qkv.bias.fill_(float("nan"))
    odo = StreamingOdometry(model, num_envs=2, runtime=runtime)
    start = np.array([[1.0, 2.0, 0.5], [0.0, -1.0, 1.0]])
    odo.reset(start, np.tile([0.0, 0.0, 0.0, 1.0], (2, 1)))
    r, s, imu = frames(2, 6)
    for k in range(6):
        est = odo.step(r[k], s[k], imu[k])
        assert (est.delta_p == 0).all() and (est.delta_phi == 0).all()
    np.testing.assert_array_equal(est.pos, start)
    assert all(bool((t == 0).all()) for t in odo._mem.tensors.values())  # still the empty memory


def test_nan_imu_sample_is_replaced_by_a_zero_order_hold():
    r, s, imu = frames(1, 6)
    bad = imu.copy()
    bad[3, 0, 2:5, 0] = np.nan
    held = imu.copy()
    held[3, 0, 2:5, 0] = imu[3, 0, 1, 0]
    outs = []
    for stream in (bad, held):
        odo = StreamingOdometry(small_model(), num_envs=1)
        odo.reset(np.zeros((1, 3)), np.array([[0.0, 0.0, 0.0, 1.0]]))
        outs.append([odo.step(r[k], s[k], stream[k]).pos for k in range(6)])
    np.testing.assert_array_equal(np.array(outs[0]), np.array(outs[1]))


def test_per_env_reset_restarts_only_that_env():
    m = small_model()
    r, s, imu = frames(2, 20)
    odo = StreamingOdometry(m, num_envs=2)
    odo.reset(np.zeros((2, 3)), np.tile([0.0, 0.0, 0.0, 1.0], (2, 1)))
    solo = StreamingOdometry(m, num_envs=1)
    solo.reset(np.zeros((1, 3)), np.array([[0.0, 0.0, 0.0, 1.0]]))
    for k in range(20):
        if k == 10:
            odo.reset(np.array([[3.0, 3.0, 3.0]]), np.array([[0.0, 0.0, 0.0, 1.0]]), env_ids=[1])
        est = odo.step(r[k], s[k], imu[k])
        ref = solo.step(r[k, :1], s[k, :1], imu[k, :1])
        np.testing.assert_allclose(est.pos[0], ref.pos[0], atol=1e-6)
        if k == 10:
            np.testing.assert_array_equal(est.pos[1], [3.0, 3.0, 3.0])


@pytest.mark.parametrize("rotation", ["model", "gyro"])
def test_an_inactive_env_keeps_its_state_as_if_the_step_had_not_happened(rotation):
    m = small_model(imu_calibration="at_rest")
    r, s, imu = frames(2, 12, seed=3)
    # each env's first active frame (env 0's 0, env 1's 1) taken at rest with turn-on offsets: its calibration
    imu[:2] = IMU_AT_REST + np.array([0.01, -0.01, 0.005, 0.1, -0.05, 0.08])
    imu[7, 1, 0, 0] = np.nan  # held from the last sample env 1 saw: frame 4, not the skipped 5 and 6
    odo = StreamingOdometry(m, num_envs=2, rotation=rotation)
    solo = StreamingOdometry(m, num_envs=1, rotation=rotation)
    start = np.array([[0.0, 0.0, 0.0, 1.0]])
    odo.reset(np.zeros((2, 3)), np.tile(start, (2, 1)))
    solo.reset(np.zeros((1, 3)), start)
    held = np.zeros(3)
    for k in range(12):
        active = np.array([True, k not in (0, 5, 6)])  # env 1 skips its first frame (the calibration) too
        est = odo.step(r[k], s[k], imu[k], active=active)
        if active[1]:
            ref = solo.step(r[k, 1:], s[k, 1:], imu[k, 1:])
            np.testing.assert_allclose(est.pos[1], ref.pos[0], atol=1e-6)
            np.testing.assert_allclose(est.delta_p[1], ref.delta_p[0], atol=1e-6)
        else:
            assert not est.delta_p[1].any() and not est.delta_phi[1].any()
            np.testing.assert_array_equal(est.pos[1], held)
        held = est.pos[1].copy()
    assert np.abs(est.pos[1]).max() > 0
    with pytest.raises(ValueError, match="active"):
        odo.step(r[0], s[0], imu[0], active=np.array([1, 0]))


def test_numpy_and_torch_inputs_give_the_same_estimate_and_state_is_fixed_size():
    m = small_model()
    r, s, imu = frames(1, 40)
    a, b = StreamingOdometry(m, 1), StreamingOdometry(m, 1)
    for o in (a, b):
        o.reset(np.zeros((1, 3)), np.array([[0.0, 0.0, 0.0, 1.0]]))
    n0 = a.state_nbytes()
    for k in range(40):
        ea = a.step(r[k], s[k], imu[k])
        eb = b.step(torch.from_numpy(r[k].astype(np.int32)), torch.from_numpy(s[k]), torch.from_numpy(imu[k]))
    np.testing.assert_array_equal(ea.pos, eb.pos)
    assert a.state_nbytes() == n0


def test_wrong_shapes_raise():
    odo = StreamingOdometry(small_model(), num_envs=2)
    r, s, imu = frames(2, 1)
    with pytest.raises(ValueError, match="range_mm"):
        odo.step(r[0, :1], s[0], imu[0])
    with pytest.raises(ValueError, match="imu"):
        odo.step(r[0], s[0], imu[0, :, :4])
    with pytest.raises(ValueError, match="reset needs"):
        odo.reset(np.zeros((1, 3)), np.zeros((1, 4)) + [0, 0, 0, 1])
    with pytest.raises(ValueError, match="out of range"):
        odo.reset(np.zeros((1, 3)), np.array([[0.0, 0.0, 0.0, 1.0]]), env_ids=[2])


@pytest.mark.parametrize("runtime", ["onnx", "torchscript"])
@pytest.mark.parametrize("fusion", ["cross_attention", "mean_pool"])
def test_compiled_runtimes_track_the_torch_runtime_through_resets(fusion, runtime):
    if runtime == "onnx":
        pytest.importorskip("onnxruntime")
    model = small_model(fusion=fusion)
    r, s, imu = frames(2, 40, seed=3)
    s[10:, 1, 2] = 255  # a view lost for good in env 1 (the mean-pool mask input)
    r[s == 255] = 0
    runs = {}
    for rt in ("torch", runtime):
        odo = StreamingOdometry(model, num_envs=2, runtime=rt)
        odo.reset(np.zeros((2, 3)), np.tile([0.0, 0.0, 0.0, 1.0], (2, 1)))
        pos = []
        for k in range(40):
            if k == 25:
                odo.reset(np.ones((1, 3)), np.array([[0.0, 0.0, 0.0, 1.0]]), env_ids=[1])
            est = odo.step(r[k], s[k], imu[k])
            pos.append(est.pos)
            assert (est.view_attn is None) == (rt != "torch" or fusion != "cross_attention")
        runs[rt] = np.array(pos)
    assert np.abs(runs["torch"]).max() > 1e-3  # the stream moves
    np.testing.assert_allclose(runs[runtime], runs["torch"], rtol=0, atol=1e-5)


@pytest.mark.parametrize("rotation", ["model", "gyro"])
def test_the_numba_runtimes_fused_frame_gives_the_numbers_of_its_parts(rotation):
    """estimator.frame_kernel (the step and Eq. 1 in one call) against the numba step and the pose update called one
    by one, to float32 rounding, through a reset, an inactive env and a lost reading, with the gated range-flow token
    and the IMU calibration."""
    model = small_model(imu_calibration="at_rest", view_values="per_view", geometry="range_flow_gated")
    r, s, imu = frames(2, 30, seed=4)
    imu[:2] = IMU_AT_REST
    imu[9, 0, 3, 4] = np.nan
    runs = {}
    for fused in (True, False):
        odo = StreamingOdometry(model, num_envs=2, runtime="numba", rotation=rotation)
        if not fused:
            odo.model_step.advance = None  # StreamingOdometry then calls the step and advance_poses apart
        odo.reset(np.zeros((2, 3)), np.tile([0.0, 0.0, 0.0, 1.0], (2, 1)))
        out = []
        for k in range(30):
            if k == 18:
                odo.reset(np.ones((1, 3)), np.array([[0.0, 0.0, 0.0, 1.0]]), env_ids=[1], imu_offset=np.zeros((1, 6)))
            est = odo.step(r[k], s[k], imu[k], active=np.array([True, k != 12]))
            out.append(np.concatenate([est.pos, est.quat, est.delta_p, est.delta_phi], axis=1))
        runs[fused] = (np.array(out), {n: odo._mem[n].numpy().copy() for n in odo._mem.names()})
    assert np.abs(runs[True][0][:, :, :3]).max() > 1e-3  # the stream moves
    np.testing.assert_allclose(runs[True][0], runs[False][0], rtol=0, atol=1e-6)
    for name, value in runs[True][1].items():
        np.testing.assert_allclose(value, runs[False][1][name], rtol=0, atol=1e-5)


def test_the_envs_name_the_runtimes_the_estimator_has():
    from envs.state_source import ESTIMATOR_RUNTIMES
    from estimator.streaming import RUNTIMES

    assert ESTIMATOR_RUNTIMES == RUNTIMES


def test_unknown_runtime_is_refused():
    with pytest.raises(ValueError, match="runtime='tensorrt'"):
        StreamingOdometry(small_model(), num_envs=1, runtime="tensorrt")
    with pytest.raises(ValueError, match="rotation='compass'"):
        StreamingOdometry(small_model(), num_envs=1, rotation="compass")


def test_gyro_rotation_integrates_the_calibrated_gyro_and_the_models_translation():
    from estimator.imu_calibration import imu_rest_offset

    dp, w_model = 0.01, 0.02  # m and rad per frame from the model; the gyro says otherwise
    model = constant_model((dp, 0.0, 0.0), (0.0, 0.0, w_model))
    bias, rate = np.array([0.01, -0.02, 0.015]), 0.6  # rad/s turn-on offset; rad/s true yaw rate
    rest = np.tile(np.r_[bias, 0.0, 0.0, 9.81], (1000, 1))[None]  # the start-up period's samples (1, n, 6)
    imu = np.tile(np.r_[bias + [0.0, 0.0, rate], 0.0, 0.0, 9.81], (8, 1)).astype(np.float32)[None]
    r, s, _ = frames(1, 31)
    est = {}
    for rotation in ("gyro", "model"):
        odo = StreamingOdometry(model, 1, rotation=rotation)
        odo.reset(np.zeros((1, 3)), np.array([[0.0, 0.0, 0.0, 1.0]]), imu_offset=imu_rest_offset(rest))
        assert not odo.step(r[0], s[0], imu).delta_phi.any()  # the first frame after a reset: the reset pose
        for k in range(1, 31):
            est[rotation] = odo.step(r[k], s[k], imu)
    step = rate / 15.0  # rad per frame, the window less the at-rest offset
    g, m = est["gyro"], est["model"]
    np.testing.assert_allclose(g.delta_phi[0], [0.0, 0.0, step], atol=1e-7)  # float32 window, float64 sums
    np.testing.assert_allclose(g.delta_p, m.delta_p)  # the model's translation either way
    assert 2 * np.arctan2(g.quat[0, 2], g.quat[0, 3]) == pytest.approx(30 * step, abs=1e-6)
    assert 2 * np.arctan2(m.quat[0, 2], m.quat[0, 3]) == pytest.approx(30 * m.delta_phi[0, 2], abs=1e-9)
    yaws = step * np.arange(30)  # p_t = p_{t-1} + R_{t-1} dp, on the gyro's attitude
    want = g.delta_p[0, 0] * np.array([np.cos(yaws).sum(), np.sin(yaws).sum(), 0.0])
    np.testing.assert_allclose(g.pos[0], want, atol=1e-6)


def test_the_envs_name_the_rotations_the_estimator_has():
    from envs.state_source import ESTIMATOR_ROTATIONS
    from estimator.streaming import ROTATIONS

    assert ESTIMATOR_ROTATIONS == ROTATIONS
