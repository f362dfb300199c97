"""Degradation strings parse into configs, and each degradation does what its string says."""

import math

import numpy as np
import pytest

from envs.degradation import (Degradation, DegradationApplier, PixelLoss, ViewLoss, parse_degradation,
                              RANGE_NOISE_GAMMA)
from envs.imu import Imu, ImuConfig
from envs.scenes import build_scene
from envs.tof import STATUS_NEW, STATUS_NO_TARGET, STATUS_VALID, ToFArray, ToFConfig

FULL_RANGE = np.full((6, 8, 8), 2000, dtype=np.uint16)  # mm, every zone a valid 2 m return
FULL_STATUS = np.zeros((6, 8, 8), dtype=np.uint8)


def _run(text: str, frames: int, seed: int = 0, range_mm=FULL_RANGE, status=FULL_STATUS):
    app = DegradationApplier(parse_degradation(text))
    app.reset(np.random.default_rng(seed))
    out = [app.apply(range_mm, status) for _ in range(frames)]
    return np.stack([o[0] for o in out]), np.stack([o[1] for o in out])


def test_design_example_parses_into_dataclasses_and_round_trips():
    d = parse_degradation("view_loss=5:persistent, pixel_loss=0.3:patch,range_noise=0.01,imu_noise=2,no_return=black+glass")
    assert d == Degradation(view_loss=ViewLoss(5, "persistent"), pixel_loss=PixelLoss(0.3, "patch"),
                            range_noise_m=0.01, imu_noise_scale=2.0, no_return=("black", "glass"))
    assert parse_degradation(d.to_string()) == d
    assert parse_degradation("") == Degradation() and parse_degradation(None).is_identity


@pytest.mark.parametrize("text, match", [
    ("view_loss=7:random", "view_loss K=7"),
    ("view_loss=2:sometimes", "view_loss MODE='sometimes'.*persistent, random, burst"),
    ("view_loss=2", "VALUE:MODE"),
    ("view_loss=two:random", "not an integer"),
    ("pixel_loss=1.5:patch", r"pixel_loss RHO=1.5.*\[0, 1\]"),
    ("pixel_loss=0.3:smear", "discrete, patch, burst"),
    ("range_noise=-0.1", "range_noise SIGMA"),
    ("range_noise=nan", "not finite"),
    ("imu_noise=abc", "not a number"),
    ("fog=1", "unknown key 'fog'.*view_loss, pixel_loss, range_noise, imu_noise, no_return"),
    ("view_loss=1:random,view_loss=2:burst", "given twice"),
    ("no_return=unobtanium", "no_return material"),
    ("view_loss=1:random,,range_noise=0.01", "stray comma"),
])
def test_malformed_strings_raise_naming_the_term(text, match):
    with pytest.raises(ValueError, match=match):
        parse_degradation(text)


def test_lost_views_and_pixels_read_as_no_target():
    r, s = _run("view_loss=2:random,pixel_loss=0.5:discrete", 5)
    lost = s == STATUS_NO_TARGET
    assert lost.any() and np.all(r[lost] == 0) and np.all(r[~lost] == 2000)


def test_persistent_view_loss_drops_the_same_views_every_frame():
    _, s = _run("view_loss=2:persistent", 40)
    lost = (s == STATUS_NO_TARGET).all(axis=(2, 3))  # (T, 6) whole views
    assert np.all(lost.sum(axis=1) == 2) and np.all(lost == lost[0])
    assert np.all((s == STATUS_NO_TARGET) == lost[:, :, None, None])


def test_random_view_loss_draws_k_views_anew_each_frame():
    _, s = _run("view_loss=3:random", 200)
    lost = (s == STATUS_NO_TARGET).all(axis=(2, 3))
    assert np.all(lost.sum(axis=1) == 3)
    assert len({tuple(row) for row in lost}) > 10  # 20 possible sets: they change from frame to frame
    np.testing.assert_allclose(lost.mean(axis=0), 0.5, atol=0.12)  # each view lost half the time (3 of 6)


def test_burst_view_loss_alternates_bursts_and_gaps_of_5_to_30_frames():
    _, s = _run("view_loss=2:burst", 600, seed=3)
    lost = (s == STATUS_NO_TARGET).all(axis=(2, 3))
    counts = lost.sum(axis=1)
    assert set(counts.tolist()) == {0, 2}
    on = counts > 0
    edges = np.flatnonzero(np.diff(on.astype(int))) + 1
    runs = np.diff(edges)  # complete bursts and gaps between the first and last switch
    assert len(runs) > 10 and runs.min() >= 5 and runs.max() <= 30
    # Within a burst the same views stay lost.
    for a, b in zip(edges[:-1], edges[1:]):
        if on[a]:
            assert np.all(lost[a:b] == lost[a])


def test_discrete_pixel_loss_drops_exactly_rho_of_the_valid_zones():
    status = FULL_STATUS.copy()
    status[0] = STATUS_NO_TARGET  # 64 zones already invalid: not counted
    status[1, :4] = STATUS_NEW  # newly valid zones count as valid
    r, s = _run("pixel_loss=0.3:discrete", 20, range_mm=np.where(status == 255, 0, FULL_RANGE), status=status)
    lost = (s == STATUS_NO_TARGET).sum(axis=(1, 2, 3)) - 64
    assert np.all(lost == math.floor(0.3 * 320))
    assert len({tuple(np.flatnonzero(x == 255)) for x in s}) == 20  # scattered anew each frame


def test_patch_pixel_loss_is_square_blind_regions_around_fixed_centres():
    _, s = _run("pixel_loss=0.25:patch", 30, seed=1)
    lost = s == STATUS_NO_TARGET
    assert np.all(lost.sum(axis=(1, 2, 3)) == 96)
    # The centres are fixed: frames agree except where ties at the patch border are broken at random.
    agree = (lost == lost[0]).mean()
    assert agree > 0.97
    # Each view's lost zones are compact: within the smallest square holding them, most zones are lost.
    for v in range(6):
        ii, jj = np.nonzero(lost[0, v])
        if len(ii) >= 4:
            box = (ii.max() - ii.min() + 1) * (jj.max() - jj.min() + 1)
            assert len(ii) / box > 0.5


def test_burst_pixel_loss_loses_rho_on_average_in_whole_view_runs():
    rho, mean_run = 0.3, 10.0
    _, s = _run(f"pixel_loss={rho}:burst", 3000, seed=2)
    lost = (s == STATUS_NO_TARGET).all(axis=(2, 3))
    assert np.all((s == STATUS_NO_TARGET) == lost[:, :, None, None])  # whole views
    # Stationary loss probability rho; 6 chains x 3000 frames with correlation time ~L / (1 - rho) frames.
    assert abs(lost.mean() - rho) < 0.04
    runs = []
    for v in range(6):
        x = np.concatenate([[0], lost[:, v].astype(int), [0]])
        d = np.diff(x)
        runs += (np.flatnonzero(d == -1) - np.flatnonzero(d == 1)).tolist()
    assert abs(np.mean(runs) - mean_run) < 0.2 * mean_run  # geometric runs, ~500 of them


def test_range_noise_is_ar1_with_the_given_std():
    sigma = 0.02  # m
    r, s = _run(f"range_noise={sigma}", 400, seed=4)
    n = (r.astype(np.float64) - 2000.0) * 1e-3  # m
    assert np.all(s == STATUS_VALID)
    # Effective samples ~ N (1 - gamma) / (1 + gamma) = 400 * 384 * 0.053 ~ 8000: 1.5 % std error on sigma.
    assert abs(n.std() - sigma) < 0.06 * sigma
    lag1 = np.mean(n[1:] * n[:-1]) / np.mean(n * n)
    assert abs(lag1 - RANGE_NOISE_GAMMA) < 0.03


def test_range_noise_pushing_a_return_out_of_the_window_reads_as_no_target():
    r, s = _run("range_noise=0.05", 50, seed=5, range_mm=np.full((6, 8, 8), 3990, dtype=np.uint16))
    over = s == STATUS_NO_TARGET
    assert 0.2 < over.mean() < 0.8 and np.all(r[over] == 0) and np.all(r[~over] <= 4000)


def test_same_seed_same_degradation_bit_for_bit():
    a = _run("view_loss=1:burst,pixel_loss=0.2:patch,range_noise=0.01", 50, seed=9)
    b = _run("view_loss=1:burst,pixel_loss=0.2:patch,range_noise=0.01", 50, seed=9)
    c = _run("view_loss=1:burst,pixel_loss=0.2:patch,range_noise=0.01", 50, seed=10)
    assert all(np.array_equal(x, y) for x, y in zip(a, b)) and not np.array_equal(a[0], c[0])


@pytest.mark.parametrize("material, size", [("black", (0.8, 0.8, 2.0)), ("glass", (2.0, 2.0, 2.0))])
def test_no_return_materials_give_status_255(pb_client, material, size):
    # Black walls 0.38 m away and glass walls seen at normal incidence do return without the term.
    scene = build_scene("empty_room", pb_client, 0, size=size, wall_material=material)
    tof = ToFArray(ToFConfig(noise=False))
    pos, quat = np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 0.0, 1.0])
    _, status = tof.capture(pb_client, scene, pos, quat)
    walls = [0, 1, 2, 4]  # front, right, back, left face the walls
    assert np.isin(status[walls, 3:5, 3:5], (STATUS_VALID, STATUS_NEW)).all()
    parse_degradation(f"no_return={material}").apply_to_scene(scene)
    tof.reset()
    _, status = tof.capture(pb_client, scene, pos, quat)
    assert np.all(status[walls] == STATUS_NO_TARGET)
    assert np.isin(status[3, 3:5, 3:5], (STATUS_VALID, STATUS_NEW)).all()  # the floor still returns


def test_imu_noise_scales_the_measured_noise():
    cfg = parse_degradation("imu_noise=3").imu_config(ImuConfig())
    assert cfg.noise_scale == 3.0
    imu = Imu(ImuConfig(gyro_turn_on_bias_std=0.0, gyro_bias_random_walk=0.0, noise_scale=cfg.noise_scale))
    rng = np.random.default_rng(0)
    imu.reset(rng)
    gyro = np.concatenate([imu.measure(np.zeros((1, 3)), np.array([[0.0, 0.0, 9.81]]), rng)[0] for _ in range(3000)])
    expect = 3.0 * 2.44e-4 * math.sqrt(200.0)  # rad/s per sample
    assert abs(gyro.std() - expect) < 0.05 * expect  # 9000 samples: 0.75 % std error
