"""Training perturbations and evaluation degradations drop what they state and add the stated noise."""

import math

import numpy as np
import pytest

from estimator.augment import (
    AugmentConfig,
    ar1_noise,
    augment_window,
    pixel_loss,
    pixel_loss_mask,
    range_noise,
    view_loss_mask,
)


def _window(rng, t=65, invalid=0.3):
    r = rng.uniform(0.2, 3.5, (t, 6, 8, 8)).astype(np.float32)
    a = np.where(rng.random(r.shape) < invalid, 0.0, np.where(rng.random(r.shape) < 0.1, 0.5, 1.0)).astype(np.float32)
    return np.where(a > 0, r, 0.0).astype(np.float32), a


@pytest.mark.parametrize("mode", ["discrete", "patch", "burst"])
@pytest.mark.parametrize("rho", [0.1, 0.3, 0.5, 0.7])
def test_pixel_loss_drops_floor_rho_of_the_valid_pixels(mode, rho):
    rng = np.random.default_rng(1)
    r, a = _window(rng)
    r2, a2 = pixel_loss(r, a, rho, mode, rng)
    valid = a > 0
    dropped = valid & (a2 == 0)
    assert dropped.sum() == math.floor(rho * valid.sum())
    assert np.all(r2[dropped] == 0)
    keep = ~dropped
    np.testing.assert_array_equal(r2[keep], r[keep])  # nothing else changes
    np.testing.assert_array_equal(a2[keep], a[keep])


def _neighbour_drop_share(mask):
    """Share of dropped pixels whose right neighbour in the grid is dropped too."""
    both = mask[..., :, :-1] & mask[..., :, 1:]
    return both.sum() / max(mask[..., :, :-1].sum(), 1)


def _next_frame_drop_share(mask):
    """Share of dropped pixels that are dropped again in the next frame."""
    return (mask[:-1] & mask[1:]).sum() / max(mask[:-1].sum(), 1)


def test_patch_masks_are_spatially_and_burst_masks_temporally_coherent():
    rng = np.random.default_rng(2)
    a = np.ones((65, 6, 8, 8), dtype=np.float32)
    rho = 0.3
    disc = pixel_loss_mask(a, rho, "discrete", rng)
    patch = pixel_loss_mask(a, rho, "patch", rng)
    burst = pixel_loss_mask(a, rho, "burst", rng)
    # Independent drops have neighbours dropped at the rate rho; coherent masks far more often.
    assert abs(_neighbour_drop_share(disc) - rho) < 0.03
    assert _neighbour_drop_share(patch) > 0.6
    assert abs(_next_frame_drop_share(disc) - rho) < 0.03
    assert _next_frame_drop_share(burst) > 0.9
    # A burst drops whole frames of a view: each (frame, view) is all-dropped or all-kept except at the cut.
    per_fv = burst.reshape(65, 6, 64).sum(-1)
    assert np.sum((per_fv > 0) & (per_fv < 64)) <= 6


def test_ar1_noise_has_the_stated_std_and_lag_one_correlation():
    rng = np.random.default_rng(3)
    n = ar1_noise((20000, 4), 0.9, 0.01, rng)
    # Effective sample size ~ N (1 - g) / (1 + g) = 4200: std known to ~1.1 %, correlation to ~0.002.
    assert n.std() == pytest.approx(0.01, rel=0.05)
    corr = np.mean(n[1:] * n[:-1]) / np.mean(n * n)
    assert corr == pytest.approx(0.9, abs=0.01)
    assert n[0].std() > 0  # stationary from the first sample, not started at zero


def test_range_noise_touches_only_retained_returns():
    rng = np.random.default_rng(4)
    r, a = _window(rng)
    r2, a2 = range_noise(r, a, 0.01, rng)
    np.testing.assert_array_equal(a2, a)
    np.testing.assert_array_equal(r2[a == 0], r[a == 0])
    assert np.std((r2 - r)[a > 0]) == pytest.approx(0.01, rel=0.1)


def test_augment_window_corrupts_with_the_configured_probability_and_is_deterministic():
    rng = np.random.default_rng(5)
    r, a = _window(rng, t=17)
    cfg = AugmentConfig()
    corrupted = 0
    for k in range(400):
        r2, a2 = augment_window(r, a, cfg, np.random.default_rng(k))
        corrupted += int((a2 == 0).sum() > (a == 0).sum())
    assert corrupted / 400 == pytest.approx(0.6, abs=0.08)  # binomial std 0.024
    x1 = augment_window(r, a, cfg, np.random.default_rng(11))
    x2 = augment_window(r, a, cfg, np.random.default_rng(11))
    np.testing.assert_array_equal(x1[0], x2[0])
    r3, a3 = augment_window(r, a, AugmentConfig(prob=0.0), np.random.default_rng(0))
    np.testing.assert_array_equal(r3, r)


@pytest.mark.parametrize("k", [1, 3, 5])
def test_view_loss_modes(k):
    rng = np.random.default_rng(6)
    pers = view_loss_mask(300, k, "persistent", rng)
    assert np.all(pers.sum(1) == k) and np.all(pers == pers[0])
    rand = view_loss_mask(300, k, "random", rng)
    assert np.all(rand.sum(1) == k) and len({tuple(row) for row in rand}) > 1
    burst = view_loss_mask(300, k, "burst", rng, burst_frames=(5, 30))
    lost = burst.sum(1)
    assert set(np.unique(lost)) <= {0, k}
    runs = np.diff(np.flatnonzero(np.diff(np.r_[0, lost > 0, 0])))[::2]  # lengths of the bursts
    assert len(runs) >= 3 and runs[1:-1].min() >= 5 and runs.max() <= 30


def test_bad_arguments_raise_naming_the_value():
    a = np.ones((3, 6, 8, 8), dtype=np.float32)
    with pytest.raises(ValueError, match="mode"):
        pixel_loss_mask(a, 0.1, "stripes", np.random.default_rng(0))
    with pytest.raises(ValueError, match="rho"):
        pixel_loss_mask(a, 1.5, "discrete", np.random.default_rng(0))
    with pytest.raises(ValueError, match="k"):
        view_loss_mask(10, 7, "random", np.random.default_rng(0))
    with pytest.raises(ValueError, match="prob"):
        AugmentConfig(prob=1.2)
