"""The numba runtime of the model step (estimator.runtimes.NumbaStep over estimator.network_kernel) against the eager
step: the same increments and memory through StreamingOdometry's resets and inactive envs, for the shipped model's
configuration and the gated range-flow one, and a ValueError naming a configuration it does not compute."""

import numpy as np
import pytest
import torch

from estimator import StreamingOdometry, TIOFormer, TIOFormerConfig, load_pretrained, model_step
from estimator import preprocess as pp
from estimator.checkpoint import PRETRAINED_CONFIG
from test_preprocess_kernel import SMALL, room_frames

torch.set_num_threads(1)

# The shipped checkpoint's configuration and runs/s33's gated range-flow model's, at the small test sizes.
SHIPPED = dict(imu_calibration="at_rest")
GATED = dict(imu_calibration="at_rest", view_values="per_view", geometry="range_flow_gated")


def perturbed_model(**kw) -> TIOFormer:
    """A small model of SMALL + kw from a fixed seed, every weight moved off its initialisation: phi_m's and the
    gate's output layers start at zero (estimator.memory, TIOFormer), which would leave those paths untested."""
    torch.manual_seed(0)
    m = TIOFormer(TIOFormerConfig(**{**SMALL, **kw})).eval()
    with torch.no_grad():
        for p in m.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return m


def stream_both(model: TIOFormer, t: int, b: int = 3, seed: int = 1):
    """`t` frames of `b` envs through StreamingOdometry in the torch and the numba runtime, side by side, with
    per-env resets (known IMU offsets) and envs inactive for a frame; yields both estimates and both memories."""
    rng = np.random.default_rng(seed)
    r, s = room_frames(b, t, seed)
    imu = rng.normal(0.0, 0.3, (t, b, 8, 6)).astype(np.float32)
    imu[..., 5] += 9.81
    odos = [StreamingOdometry(model, b, runtime=rt) for rt in ("torch", "numba")]
    pose = (np.zeros((b, 3)), np.tile([0.0, 0.0, 0.0, 1.0], (b, 1)))
    offsets = rng.normal(0.0, 0.02, (b, 6))
    for odo in odos:
        odo.reset(*pose, imu_offset=offsets)
    for k in range(t):
        if k % 37 == 20:  # one env restarts, the others stream on
            e = k % b
            for odo in odos:
                odo.reset(pose[0][[e]], pose[1][[e]], env_ids=[e], imu_offset=offsets[[e]] + 0.01)
        active = None if k % 11 else np.arange(b) != k % b
        est = [odo.step(r[k], s[k], imu[k], active=active) for odo in odos]
        yield est, [odo._mem for odo in odos]


@pytest.mark.parametrize("b", [1, 3])  # f_D's last layer summed over its taps at batch 1, im2col and sgemm at 3
@pytest.mark.parametrize("cfg", [SHIPPED, GATED], ids=["shipped", "gated"])
def test_the_numba_runtime_streams_the_eager_increments_and_memory(cfg, b):
    model = perturbed_model(**cfg)
    fifo_filled = moved = 0.0
    for (eager, fused), (mem_e, mem_f) in stream_both(model, t=240, b=b):
        np.testing.assert_allclose(fused.delta_p, eager.delta_p, rtol=0, atol=1e-5)  # m
        np.testing.assert_allclose(fused.delta_phi, eager.delta_phi, rtol=0, atol=1e-5)  # rad
        for name in mem_e.names():
            if name.startswith("kv_"):
                torch.testing.assert_close(mem_f[name], mem_e[name], rtol=0, atol=1e-4)
            else:
                assert torch.equal(mem_f[name], mem_e[name]), name
        fifo_filled = max(fifo_filled, float(mem_e["n_fifo"].min()))
        moved = max(moved, float(np.abs(eager.delta_p).max()))
    assert fifo_filled == model.config.memory_spec.fifo_capacity and moved > 1e-3  # the FIFO overflows; it moves


@pytest.mark.parametrize("cfg", [dict(memory="kv4", view_transformer=False, range_input="pair", views=(0, 2, 3)),
                                 dict(memory="fifo_avg", geometry="range_flow", range_input="single"),
                                 dict(memory="none", view_values="per_view", views=(1, 3, 4, 5))])
def test_the_numba_runtime_computes_the_other_supported_configurations(cfg):
    for (eager, fused), (mem_e, mem_f) in stream_both(perturbed_model(**cfg), t=40):
        np.testing.assert_allclose(fused.delta_p, eager.delta_p, rtol=0, atol=1e-5)
        np.testing.assert_allclose(fused.delta_phi, eager.delta_phi, rtol=0, atol=1e-5)
        for name in mem_e.names():
            torch.testing.assert_close(mem_f[name], mem_e[name], rtol=0, atol=1e-4)


def test_a_non_finite_increment_leaves_the_memory_as_it_was():
    model = perturbed_model(**GATED)
    with torch.no_grad():
        model.head[-1].bias[4] = float("nan")  # delta_phi y of every env
    b = 2
    r, s = room_frames(b, 3, seed=2)
    imu = torch.zeros(b, 8, 6)
    imu[..., 5] = 9.81
    step = model_step(model, b, "numba")
    impute, memory = pp.init_state(b), model.init_state(b)
    for k in range(3):
        out = step(torch.from_numpy(r[k]), torch.from_numpy(s[k]), imu, torch.zeros(b, 6), impute, memory)
        assert not out.delta_p.any() and not out.delta_phi.any()
        for name in memory.names():
            assert torch.equal(out.memory[name], memory[name]), name
        impute, memory = out.impute, out.memory
    assert impute.has_prev.all()


def test_the_numba_runtime_gives_the_shipped_checkpoints_increments():
    model = load_pretrained()
    assert model.config == PRETRAINED_CONFIG
    for (eager, fused), (mem_e, mem_f) in stream_both(model, t=60, b=2):
        np.testing.assert_allclose(fused.delta_p, eager.delta_p, rtol=0, atol=1e-5)
        np.testing.assert_allclose(fused.delta_phi, eager.delta_phi, rtol=0, atol=1e-5)
        for name in mem_e.names():
            torch.testing.assert_close(mem_f[name], mem_e[name], rtol=0, atol=1e-4)


@pytest.mark.parametrize("cfg, named", [(dict(fusion="concat"), "fusion='concat'"),
                                        (dict(inputs="imu_only"), "inputs='imu_only'"),
                                        (dict(memory="gru"), "memory='gru'")])
def test_the_numba_runtime_names_a_configuration_it_does_not_compute(cfg, named):
    with pytest.raises(ValueError, match=f"numba network kernel does not support TIOFormerConfig.{named}"):
        model_step(perturbed_model(**cfg), 2, "numba")


def test_auto_picks_the_kernel_where_it_computes_the_model_and_another_runtime_elsewhere():
    from estimator.runtimes import fastest_runtime

    assert fastest_runtime(perturbed_model(**SHIPPED)) == "numba"
    assert StreamingOdometry(perturbed_model(**GATED), 2, runtime="auto").runtime == "numba"
    concat = perturbed_model(fusion="concat")
    assert fastest_runtime(concat) in ("onnx", "torch") and model_step(concat, 1, "auto").runtime == fastest_runtime(concat)
    assert fastest_runtime(perturbed_model(**SHIPPED).double()) == "torch"  # the compiled runtimes are float32
