"""The compiled host part of a frame (estimator.preprocess_kernel) against its torch form (estimator.step.host_inputs):
the same model input, preprocessing state, view validity and range-flow features, through invalid zones, new targets,
non-finite readings, resets and a view ablation."""

import numpy as np
import pytest
import torch

from estimator import TIOFormer, TIOFormerConfig, model_step
from estimator import preprocess as pp
from estimator.preprocess_kernel import HostFrame
from estimator.rotations import quat_to_matrix, rotvec_to_quat
from estimator.step import host_inputs
from test_range_flow import box_depths

SMALL = dict(d_model=32, cnn_channels=(8, 8, 16), imu_channels=(8, 16, 16), view_ff=32, temporal_ff=48,
             summary_hidden=32, head_hidden=32, temporal_layers=2, memory="kv4_fifo2", chunk_size=2)


def model(**kw) -> TIOFormer:
    torch.manual_seed(0)
    return TIOFormer(TIOFormerConfig(**{**SMALL, **kw})).eval()


def room_frames(b: int, t: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(range_mm, status) (t, b, 6, 8, 8) float32 of envs flying through box rooms, with the sensor's defects: lost
    zones (status 255, range 0), new targets (status 10), other codes, NaN and out-of-window ranges."""
    rng = np.random.default_rng(seed)
    r = np.zeros((t, b, 6, 8, 8))
    for e in range(b):
        half = rng.uniform([1.2, 1.0, 1.0], [2.2, 1.8, 1.4])
        p, w = rng.uniform(-0.3, 0.3, 3), rng.uniform(-0.3, 0.3, 3)
        v = rng.uniform(-0.03, 0.03, 3)
        for k in range(t):
            r[k, e] = 1e3 * box_depths(p + k * v, quat_to_matrix(rotvec_to_quat(w + 0.01 * k)), half)
    r = np.round(r + rng.normal(0, 3.0, r.shape)).clip(0)
    s = np.where(r > 0, 0, 255).astype(np.float32)
    u = rng.random(r.shape)
    s[(u < 0.1) & (r > 0)] = 10
    s[(u > 0.97) & (r > 0)] = 5
    lost = u > 0.99
    r[lost], s[lost] = 0.0, 255
    r = r.astype(np.float32)
    r[rng.random(r.shape) < 0.005] = np.nan
    r[rng.random(r.shape) < 0.005] = 4500.0  # beyond Eq. 2's window
    return r, s


@pytest.mark.parametrize("cfg", [dict(geometry="range_flow_gated"), dict(geometry="range_flow", views=(0, 2, 3)),
                                 dict(fusion="mean_pool")])
def test_the_compiled_host_part_gives_the_torch_forms_numbers(cfg):
    m = model(**cfg)
    b, t = 3, 12
    r, s = room_frames(b, t, seed=4)
    host = HostFrame(m, b)
    impute = pp.init_state(b)
    used = 0.0
    for k in range(t):
        if k == 7:  # env 1 reset: no previous frame
            impute = pp.ImputeState(impute.prev_filled, impute.prev_A, torch.tensor([True, False, True]))
        ref = host_inputs(m, torch.from_numpy(r[k]), torch.from_numpy(s[k]), impute)
        host(r[k], s[k], impute.prev_filled.numpy(), impute.prev_A.numpy(), impute.has_prev.numpy())
        np.testing.assert_allclose(host.x, ref.x.numpy(), rtol=3e-7, atol=1e-7)  # float32 sums: 1 ulp
        np.testing.assert_allclose(host.filled, ref.impute.prev_filled.numpy(), rtol=3e-7, atol=1e-7)
        np.testing.assert_array_equal(host.a, ref.impute.prev_A.numpy())
        np.testing.assert_array_equal(host.view_valid, ref.view_valid.numpy())
        if m.geometry_encoder is None:
            assert ref.geometry is None and host.features.shape == (b, 0)
        else:
            # the solve in float64 on the kernel's float32 input: the torch form in float64 gives the same numbers
            want = m.geometry_encoder.features(torch.from_numpy(host.x).double()).numpy()
            ok = impute.has_prev.numpy()
            np.testing.assert_allclose(host.features[ok], want[ok], rtol=1e-5, atol=1e-6)
            views = [12 + v for v in m.config.views]
            if ok.any():
                used = max(used, float(host.features[ok][:, views].min()))
            if "views" in cfg:
                assert not host.features[:, [12 + v for v in (1, 4, 5)]].any()  # views the model does not use
        impute = ref.impute
    if m.geometry_encoder is not None:
        assert used > 0.3  # every used view of every env took part in the solve


@pytest.mark.parametrize("runtime", ["onnx", "torchscript"])
def test_a_traced_runtime_of_a_gated_model_follows_the_eager_step_in_rooms(runtime):
    if runtime == "onnx":
        pytest.importorskip("onnxruntime")
    m = model(geometry="range_flow_gated")
    b, t = 2, 10
    r, s = room_frames(b, t, seed=9)
    imu = torch.zeros(b, 8, 6)
    imu[..., 5] = 9.81
    steps = {"torch": model_step(m, b, "torch"), runtime: model_step(m, b, runtime)}
    state = {k: (pp.init_state(b), m.init_state(b)) for k in steps}
    for k in range(t):
        out = {}
        for name, step in steps.items():
            impute, memory = state[name]
            out[name] = step(torch.from_numpy(r[k]), torch.from_numpy(s[k]), imu, torch.zeros(b, 6), impute, memory)
            state[name] = (out[name].impute, out[name].memory)
        torch.testing.assert_close(out[runtime].delta_p, out["torch"].delta_p, rtol=0, atol=1e-5)
        torch.testing.assert_close(out[runtime].delta_phi, out["torch"].delta_phi, rtol=0, atol=1e-5)
    assert out["torch"].delta_p.abs().max() > 1e-3  # the solve's translation reaches the output
