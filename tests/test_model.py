"""TIO-Former: size, streaming/sequence equivalence for every memory variant, fixed state, variants, errors."""

import itertools

import pytest
import torch

from estimator.memory import MEMORY_VARIANTS, MemorySpec, context_index
from estimator.model import TIOFormer, TIOFormerConfig

torch.set_num_threads(1)

SMALL = dict(d_model=32, cnn_channels=(8, 8, 16), imu_channels=(8, 16, 16), view_ff=32, temporal_ff=48,
             summary_hidden=32, head_hidden=32, temporal_layers=2)
PAPER_PARAMS = 1_117_000  # the paper's reported 1.117 M parameters


def small(**kw) -> TIOFormer:
    torch.manual_seed(0)
    m = TIOFormer(TIOFormerConfig(**{**SMALL, **kw})).eval()
    with torch.no_grad():  # non-zero recency biases, so slot bookkeeping errors would show
        for name, p in m.named_parameters():
            if name.endswith("slot_bias"):
                p.normal_(0.0, 1.0)
    return m


def inputs(b: int, t: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    x = 0.5 + 2.0 * torch.rand(b, t, 6, 4, 8, 8, generator=g)
    x[:, :, :, 2] = 0.02 * torch.randn(b, t, 6, 8, 8, generator=g)
    imu = torch.randn(b, t, 8, 6, generator=g)
    return x, imu


def run_steps(m, x, imu, state=None):
    outs = []
    for t in range(x.shape[1]):
        o, state = m.step(x[:, t], imu[:, t], state)
        outs.append(torch.cat([o["delta_p"], o["delta_phi"]], -1))
    return torch.stack(outs, 1), state


def test_default_model_has_about_the_papers_1_1M_parameters():
    n = TIOFormer().num_parameters()
    print(f"default TIO-Former parameters: {n}")
    assert abs(n - PAPER_PARAMS) / PAPER_PARAMS < 0.10


@pytest.mark.parametrize("c,g,s", [(8, 4, 4), (4, 2, 2), (5, 2, 3), (6, 3, 1), (8, 1, 0), (1, 1, 0)])
def test_context_index_matches_a_literal_cache_simulation(c, g, s):
    spec = MemorySpec("attention", c, g, s, True)
    t_len = 60
    slot, ok = context_index(t_len, spec)
    local, fifo, chunks = [], [], []
    for t in range(t_len):
        if len(local) == c:
            evicted, local = local[:g], local[g:]
            chunks.append(tuple(evicted))
            if s:
                fifo = (fifo + [len(chunks) - 1])[-s:]
        local.append(t)
        want = {tok: t - tok for tok in local}
        want.update({t_len + j: c + len(fifo) - 1 - i for i, j in enumerate(fifo)})
        got = {int(col): int(slot[t, col]) for col in torch.nonzero(ok[t]).flatten()}
        assert got == want, f"step {t}"
    assert all(ch == tuple(range(j * g, j * g + g)) for j, ch in enumerate(chunks))
    if (c, g, s) == (8, 4, 4):
        assert spec.tokens == 12 and spec.history == 24 and int(ok[-1].sum()) == 12


@pytest.mark.parametrize("memory", MEMORY_VARIANTS + ("kv4_fifo2",))
def test_streaming_step_equals_sequence_forward(memory):
    m = small(memory=memory, chunk_size=2 if memory == "kv4_fifo2" else 4)
    x, imu = inputs(2, 110)
    with torch.no_grad():
        seq = m(x, imu)
        stream, _ = run_steps(m, x, imu)
    ref = torch.cat([seq["delta_p"], seq["delta_phi"]], -1)
    assert (stream - ref).abs().max().item() < 1e-5


def test_default_model_streams_like_its_sequence_forward():
    torch.manual_seed(0)
    m = TIOFormer().eval()
    x, imu = inputs(1, 100)
    with torch.no_grad():
        seq = m(x, imu)
        stream, state = run_steps(m, x, imu)
    assert (stream - torch.cat([seq["delta_p"], seq["delta_phi"]], -1)).abs().max().item() < 1e-5
    assert state.names() == ("kv_0", "kv_1", "kv_2", "n_local", "n_fifo") and state["kv_0"].shape == (1, 2, 4, 12, 32)


def test_streaming_state_size_is_constant_over_a_long_flight():
    m = small()
    x, imu = inputs(3, 60)
    state = m.init_state(3)
    shapes, nbytes = {k: v.shape for k, v in state.tensors.items()}, state.nbytes()
    with torch.no_grad():
        _, state = run_steps(m, x, imu, state)
    assert {k: v.shape for k, v in state.tensors.items()} == shapes and state.nbytes() == nbytes


def test_resetting_one_env_leaves_the_others_unchanged():
    m = small()
    x, imu = inputs(2, 40)
    with torch.no_grad():
        both, state = run_steps(m, x[:, :30], imu[:, :30])
        state = m.reset_state(state, [0])
        after, _ = run_steps(m, x[:, 30:], imu[:, 30:], state)
        env1_alone, _ = run_steps(m, x[1:], imu[1:])
        env0_fresh, _ = run_steps(m, x[:1, 30:], imu[:1, 30:])
    assert (after[1] - env1_alone[0, 30:]).abs().max().item() < 1e-5
    assert (after[0] - env0_fresh[0]).abs().max().item() < 1e-5


@pytest.mark.parametrize("fusion,inp,rng_in", list(itertools.product(
    ("cross_attention", "concat", "mean_pool"), ("tof_imu", "imu_only", "tof_only"), ("single", "pair", "pair_gated"))))
def test_every_fusion_input_and_range_variant_runs(fusion, inp, rng_in):
    m = small(fusion=fusion, inputs=inp, range_input=rng_in)
    x, imu = inputs(2, 5)
    out = m(x, imu)
    assert out["delta_p"].shape == (2, 5, 3) and out["delta_phi"].shape == (2, 5, 3)
    if fusion == "cross_attention" and inp != "imu_only":
        a = out["view_attn"]
        assert a.shape == (2, 5, 4, 6) and torch.allclose(a.sum(-1), torch.ones(2, 5, 4), atol=1e-5)
    else:
        assert out["view_attn"] is None
    out["delta_p"].sum().backward()


def test_view_subsets_and_no_view_transformer_run():
    m = small(views=(0, 1, 2, 4), view_transformer=False)
    x, imu = inputs(1, 3)
    assert m(x, imu)["view_attn"].shape == (1, 3, 4, 4)


def test_mean_pool_ignores_views_marked_invalid():
    m = small(fusion="mean_pool", view_transformer=False)  # the view Transformer would mix views first
    x, imu = inputs(1, 4)
    valid = torch.ones(1, 4, 6, dtype=torch.bool)
    valid[..., 3] = False
    x2 = x.clone()
    x2[:, :, 3] += 1.0
    with torch.no_grad():
        a, b = m(x, imu, view_valid=valid), m(x2, imu, view_valid=valid)
    assert torch.allclose(a["delta_p"], b["delta_p"], atol=1e-6)


def test_bad_inputs_raise_value_errors_naming_the_problem():
    m = small()
    x, imu = inputs(2, 4)
    with pytest.raises(ValueError, match="x must have shape"):
        m(x[:, :, :5], imu)
    with pytest.raises(ValueError, match="imu must have shape"):
        m(x, imu[..., :5])
    with pytest.raises(ValueError, match="floating-point"):
        m(x.to(torch.int32), imu)
    bad = imu.clone()
    bad[0, 1, 2, 3] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        m(x, bad)
    with pytest.raises(ValueError, match="leading dims"):
        m(x, imu[:1])
    with pytest.raises(ValueError, match="x must have shape"):
        m.step(x, imu[:, 0], None)


@pytest.mark.parametrize("kw,field", [
    (dict(fusion="sum"), "fusion"), (dict(memory="kv8_fifo0"), "FIFO"), (dict(memory="lstm"), "memory"),
    (dict(inputs="rgb"), "inputs"), (dict(range_input="triple"), "range_input"), (dict(views=(0, 0)), "views"),
    (dict(d_model=30), "d_model"), (dict(dropout=1.0), "dropout"), (dict(memory="kv4_fifo2", chunk_size=5), "chunk_size"),
])
def test_invalid_config_raises_naming_the_field(kw, field):
    with pytest.raises(ValueError, match=field):
        TIOFormerConfig(**kw)


def test_config_round_trips_through_a_plain_dict():
    cfg = TIOFormerConfig(memory="kv12", views=[0, 3])
    assert TIOFormerConfig.from_dict(cfg.to_dict()) == cfg and cfg.views == (0, 3)


@pytest.mark.parametrize("inp", ["tof_imu", "tof_only"])
def test_per_view_values_stream_like_the_sequence_forward(inp):
    m = small(view_values="per_view", inputs=inp, memory="kv4_fifo2", chunk_size=2)
    x, imu = inputs(2, 20)
    with torch.no_grad():
        seq = m(x, imu)
        steps, _ = run_steps(m, x, imu)
    torch.testing.assert_close(steps, torch.cat([seq["delta_p"], seq["delta_phi"]], -1), atol=1e-5, rtol=1e-4)


def test_shared_values_cancel_opposite_views_and_per_view_values_keep_them():
    """Moving forward shortens the front range as much as it lengthens the back one: with one W_V and
    even attention the two token changes cancel in the fused feature; per-view values keep them."""
    from estimator.model import Fusion

    n, d = 3, SMALL["d_model"]
    g = torch.Generator().manual_seed(1)
    f0 = torch.randn(n, 6, d, generator=g)
    delta = 0.1 * torch.randn(n, d, generator=g)
    f1 = f0.clone()
    f1[:, 0] += delta  # front
    f1[:, 2] -= delta  # back
    h = torch.randn(n, d, generator=g)
    change = {}
    for values in ("shared", "per_view"):
        torch.manual_seed(0)
        fusion = Fusion(TIOFormerConfig(**SMALL, view_values=values)).eval()
        with torch.no_grad():
            fusion.w_k.weight.zero_()
            fusion.w_k.bias.zero_()  # even attention over the six views
            change[values] = float((fusion(h, f1, None)[0] - fusion(h, f0, None)[0]).abs().max())
    assert change["shared"] < 1e-5
    assert change["per_view"] > 1e-2
