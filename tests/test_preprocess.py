"""Reliability mask (Eq. 2), causal imputation and the bilateral gated difference (Eq. 3)."""

import numpy as np
import pytest
import torch

from estimator import preprocess as pp


def _grid(value=2.0, status=0):
    """One env, six views: (range_m (1,6,8,8), status (1,6,8,8))."""
    return torch.full((1, 6, 8, 8), value, dtype=torch.float32), torch.full((1, 6, 8, 8), status, dtype=torch.int64)


def test_reliability_follows_eq2_bounds_and_status_weights():
    d = torch.tensor([0.010, 0.015, 2.0, 4.0, 4.001, 2.0, 2.0, 2.0, float("nan")])
    s = torch.tensor([0, 0, 0, 0, 0, 10, 4, 255, 0])
    a = pp.reliability(d, s)
    assert a.tolist() == [0.0, 1.0, 1.0, 1.0, 0.0, 0.5, 0.0, 0.0, 0.0]


def test_reliability_reads_float_codes_and_a_nan_code_as_no_target():
    d = torch.full((5,), 2.0)
    s = torch.tensor([0.0, 10.0, 255.0, float("nan"), float("inf")])
    assert pp.reliability(d, s).tolist() == [1.0, 0.5, 0.0, 0.0, 0.0]
    r, a = pp.metric_reliability(torch.tensor([1500.0, float("inf"), float("nan")]), torch.zeros(3))
    assert r.tolist() == pytest.approx([1.5, 0.0, 0.0]) and a.tolist() == [1.0, 0.0, 0.0]


def test_raw_to_metric_converts_millimetres_and_rejects_non_finite():
    r_mm = np.full((1, 6, 8, 8), 1234, dtype=np.uint16)
    st = np.zeros((1, 6, 8, 8), dtype=np.uint8)
    r, a = pp.raw_to_metric(r_mm, st)
    assert r.dtype == torch.float32 and torch.allclose(r, torch.tensor(1.234)) and bool((a == 1).all())
    f = r_mm.astype(np.float32)
    f[0, 0, 0, 0] = np.nan
    r, a = pp.raw_to_metric(f, st)
    assert r[0, 0, 0, 0] == 0 and a[0, 0, 0, 0] == 0 and bool(torch.isfinite(r).all())


def test_invalid_pixel_takes_mean_of_status0_neighbours_only():
    r, s = _grid(0.0, 255)
    r[0, 2, 2, 2], s[0, 2, 2, 2] = 1.0, 0
    r[0, 2, 2, 3], s[0, 2, 2, 3] = 2.0, 0
    r[0, 2, 4, 4], s[0, 2, 4, 4] = 3.0, 10  # neighbour of (3,3), newly valid: not a donor
    a = pp.reliability(r, s)
    filled = pp.impute(r, a, prev_filled=None)
    assert filled[0, 2, 3, 3].item() == pytest.approx(1.5)
    assert filled[0, 2, 4, 4].item() == pytest.approx(3.0)  # valid pixels keep their range
    assert filled[0, 2, 2, 2].item() == pytest.approx(1.0)


def test_pixel_without_donors_keeps_its_previous_filled_value():
    r0, s0 = _grid(3.0)
    r0[0, 0, 0, 0] = 2.5
    a0 = pp.reliability(r0, s0)
    _, state = pp.preprocess_step(r0, a0, None)
    r1, s1 = _grid(3.0)
    r1[0, 0, 0, 0], s1[0, 0, 0, 0] = 0.0, 255
    r1[0, 0, 1, 0], s1[0, 0, 1, 0] = 0.0, 255
    r1[0, 0, 1, 1], s1[0, 0, 1, 1] = 0.0, 4
    s1[0, 0, 0, 1] = 10  # valid itself, but no donor
    x, state = pp.preprocess_step(r1, pp.reliability(r1, s1), state)
    assert x[0, 0, 1, 0, 0].item() == pytest.approx(2.5)  # previous frame's value
    # (1,0) has status-0 neighbours (2,0), (2,1) at 3.0 m.
    assert x[0, 0, 1, 1, 0].item() == pytest.approx(3.0)


def test_first_frame_without_donors_takes_grid_mean_or_zero():
    r, s = _grid(0.0, 255)
    r[0, 1, 5:, 5:], s[0, 1, 5:, 5:] = 0.25 * torch.arange(9, dtype=torch.float32).reshape(3, 3) + 1.0, 0
    filled = pp.impute(r, pp.reliability(r, s), None)
    assert filled[0, 1, 0, 0].item() == pytest.approx(2.0)  # mean of 1.0, 1.25, ..., 3.0 m
    assert filled[0, 0].abs().max().item() == 0.0  # a view with no valid pixel at all reads 0 m


def test_gated_difference_zero_where_either_endpoint_invalid_and_halved_for_status10():
    r0, s0 = _grid(2.0)
    r1, s1 = _grid(2.1)
    s0[0, 0, 4, 4] = 255  # invalid at t-1
    s1[0, 0, 2, 2] = 4  # invalid at t
    s1[0, 0, 6, 6] = 10  # reduced reliability at t
    s0[0, 3, 1, 1], s1[0, 3, 1, 1] = 10, 10  # reduced at both endpoints
    _, state = pp.preprocess_step(r0, pp.reliability(r0, s0), None)
    x, _ = pp.preprocess_step(r1, pp.reliability(r1, s1), state)
    assert x.shape == (1, 6, 4, 8, 8)
    diff = x[0, :, 2]
    assert diff[0, 4, 4].item() == 0.0 and diff[0, 2, 2].item() == 0.0
    assert diff[0, 6, 6].item() == pytest.approx(0.05, abs=1e-6)
    assert diff[3, 1, 1].item() == pytest.approx(0.025, abs=1e-6)
    assert diff[5, 0, 0].item() == pytest.approx(0.1, abs=1e-6)
    assert torch.allclose(x[0, :, 0], torch.tensor(2.0)) and torch.allclose(x[0, :, 1], torch.tensor(2.1))


def test_sequence_form_equals_step_loop():
    g = torch.Generator().manual_seed(0)
    r = 0.5 + 3 * torch.rand(2, 5, 6, 8, 8, generator=g)
    s = torch.where(torch.rand(2, 5, 6, 8, 8, generator=g) < 0.3, 255, 0)
    a = pp.reliability(r, s)
    x = pp.preprocess_sequence(r, a)
    assert x.shape == (2, 4, 6, 4, 8, 8)
    state = None
    for t in range(5):
        xt, state = pp.preprocess_step(r[:, t], a[:, t], state)
        if t:
            assert torch.equal(xt, x[:, t - 1])
    xr, ar = pp.preprocess_raw_sequence((r[0] * 1000).round().to(torch.int32), s[0])
    assert xr.shape == (1, 4, 6, 4, 8, 8) and ar.shape == (1, 5, 6, 8, 8)


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match="range_m"):
        pp.preprocess_step(torch.zeros(1, 5, 8, 8), torch.zeros(1, 5, 8, 8), None)
    with pytest.raises(ValueError, match="T >= 2"):
        pp.preprocess_sequence(torch.zeros(1, 1, 6, 8, 8), torch.zeros(1, 1, 6, 8, 8))
