"""Reference trajectories (policies/trajectories.py and the modules it builds from): derivatives, rest at both
ends, limits, clearance in real scenes, the paper's pace for random flights, determinism, input validation."""

from __future__ import annotations

import math

import numpy as np
import pybullet as p
import pytest

from envs.scenes import build_scene
from policies.trajectories import PAPER_MEAN_SPEED_MPS, TRAJECTORY_KINDS, make_trajectory
from policies.trajectory_base import Trajectory, TrajectoryPoint

CANONICAL = ("circle", "figure_eight", "square", "line")
RANDOM_S = 60.0  # s, random flights in the per-kind tests (300 s only for the pace test)


@pytest.fixture(scope="module")
def client():
    cid = p.connect(p.DIRECT)
    yield cid
    p.disconnect(physicsClientId=cid)


@pytest.fixture(scope="module")
def scenes(client):
    cache: dict[tuple[str, int], object] = {}

    def get(name: str, seed: int = 0, **params):
        key = (name, seed) + tuple(sorted(params.items()))
        if key not in cache:
            cache[key] = build_scene(name, client, seed, **params)
        return cache[key]

    return get


def _make(kind, scene, seed, **params):
    if kind == "random":
        params.setdefault("duration_s", RANDOM_S)
    return make_trajectory(kind, scene, np.random.default_rng(seed), **params)


def _dense_t(traj, step_s=0.005):
    return np.arange(0.0, traj.duration_s + step_s, step_s)


@pytest.mark.parametrize("kind", TRAJECTORY_KINDS)
def test_sampled_velocity_acceleration_and_yaw_rate_are_the_derivatives(scenes, kind):
    traj = _make(kind, scenes("office"), seed=4)
    t = np.random.default_rng(0).uniform(0.0, traj.duration_s, 400)
    h = 1e-5  # s
    lo, mid, hi = traj.sample(t - h), traj.sample(t), traj.sample(t + h)
    # Central differences err by h^2/6 * (third derivative) on smooth pieces and by ~h * (jump of the
    # next derivative) across a knot: the B-spline jerk is below 4 a_max / knot_dt = 12 m/s^3.
    np.testing.assert_allclose((hi.pos - lo.pos) / (2 * h), mid.vel, atol=1e-6)
    np.testing.assert_allclose((hi.vel - lo.vel) / (2 * h), mid.acc, atol=2e-4)
    np.testing.assert_allclose((hi.yaw - lo.yaw) / (2 * h), mid.yaw_rate, atol=1e-6)


@pytest.mark.parametrize("kind", ("circle", "figure_eight", "square"))
def test_yaw_along_velocity_follows_the_path_tangent(scenes, kind):
    traj = _make(kind, scenes("empty_room"), seed=2, yaw="velocity")
    t = np.linspace(0.0, traj.duration_s, 4001)
    pt = traj.sample(t)
    moving = np.linalg.norm(pt.vel, axis=-1) > 1e-3
    heading = np.arctan2(pt.vel[moving, 1], pt.vel[moving, 0])
    np.testing.assert_allclose(np.angle(np.exp(1j * (pt.yaw[moving] - heading))), 0.0, atol=1e-9)
    assert np.all(np.abs(np.diff(pt.yaw)) < 0.05)  # continuous, no 2 pi wraps
    h = 1e-5
    np.testing.assert_allclose((traj.sample(t + h).yaw - traj.sample(t - h).yaw) / (2 * h), pt.yaw_rate,
                               atol=1e-6)


@pytest.mark.parametrize("kind", TRAJECTORY_KINDS)
def test_flight_starts_from_hover_and_holds_the_final_pose(scenes, kind):
    traj = _make(kind, scenes("meeting_room"), seed=1)
    T = traj.duration_s
    ends = traj.sample(np.array([0.0, T]))
    np.testing.assert_allclose(ends.vel, 0.0, atol=1e-9)
    np.testing.assert_allclose(ends.acc, 0.0, atol=1e-9)
    np.testing.assert_allclose(ends.yaw_rate, 0.0, atol=1e-9)
    after = traj.sample(np.array([T + 0.5, T + 100.0]))
    np.testing.assert_allclose(after.pos, ends.pos[[1, 1]], atol=1e-12)
    np.testing.assert_allclose(after.yaw, ends.yaw[[1, 1]], atol=1e-12)
    assert np.all(after.vel == 0.0) and np.all(after.acc == 0.0) and np.all(after.yaw_rate == 0.0)
    before = traj.sample(-1.0)
    np.testing.assert_allclose(before.pos, ends.pos[0], atol=1e-12)
    # Velocity ramps up from zero: small shortly after the start.
    assert np.linalg.norm(traj.sample(0.05).vel) < 0.01


@pytest.mark.parametrize("kind", TRAJECTORY_KINDS)
def test_speed_acceleration_and_yaw_rate_stay_within_limits(scenes, kind):
    if kind == "random":
        limits = dict(v_max=1.0, a_max=1.5, yaw_rate_max=0.6)
    else:
        # Yaw along the path on the smooth curves (the square's corners would cap the speed at ~0.1 m/s).
        yaw = "velocity" if kind in ("circle", "figure_eight") else "oscillate"
        limits = dict(v_max=0.8, a_max=1.2, yaw_rate_max=0.5, yaw=yaw, yaw_period_s=20.0)
    traj = _make(kind, scenes("office", 2), seed=7, **limits)
    pt = traj.sample(_dense_t(traj))
    speed = np.linalg.norm(pt.vel, axis=-1)
    assert speed.max() <= limits["v_max"] * (1 + 1e-9)
    assert np.linalg.norm(pt.acc, axis=-1).max() <= limits["a_max"] * (1 + 1e-6)
    assert np.abs(pt.yaw_rate).max() <= limits["yaw_rate_max"] * (1 + 1e-6)
    assert speed.max() > 0.3 * limits["v_max"]  # and it does move
    assert np.abs(pt.yaw_rate).max() > 0.05  # with yaw motion


@pytest.mark.parametrize("scene_name", ("empty_room", "office", "meeting_room"))
@pytest.mark.parametrize("seed", (0, 1))
def test_every_kind_stays_clear_of_obstacles_by_the_margin(scenes, scene_name, seed):
    scene = scenes(scene_name, seed)
    for kind in TRAJECTORY_KINDS:
        traj = _make(kind, scene, seed=seed + 10)
        # 5 ms steps at <= 1 m/s: 5 mm between samples.
        pos = traj.sample(_dense_t(traj)).pos
        assert scene.is_free(pos, 0.3).all(), (kind, scene_name, seed)


def test_larger_margin_is_respected(scenes):
    scene = scenes("office", 3)
    for kind in ("circle", "random"):
        traj = _make(kind, scene, seed=0, margin=0.5)
        assert scene.is_free(traj.sample(_dense_t(traj)).pos, 0.5).all()


def test_circle_has_the_requested_radius_altitude_and_length(scenes):
    traj = _make("circle", scenes("empty_room"), seed=3, size_m=1.2, altitude_m=1.1, laps=2)
    pt = traj.sample(_dense_t(traj))
    centre = np.array(traj.params["centre"])
    np.testing.assert_allclose(np.linalg.norm(pt.pos[:, :2] - centre[:2], axis=1), 1.2, atol=1e-12)
    np.testing.assert_allclose(pt.pos[:, 2], 1.1, atol=1e-12)
    assert traj.length_m() == pytest.approx(2 * 2 * math.pi * 1.2, rel=1e-4)
    np.testing.assert_allclose(pt.pos[-1], pt.pos[0], atol=1e-9)  # whole laps end where they began


def test_canonical_path_shrinks_to_fit_a_small_room(scenes):
    room = scenes("empty_room", 0, size=(2.0, 2.0, 2.5))
    traj = _make("circle", room, seed=0, size_m=1.5)
    # Free disc: half side 1.0 minus margin 0.3 -> radius <= 0.7 m.
    assert 0.5 < traj.params["size_m"] <= 0.7
    assert room.is_free(traj.sample(_dense_t(traj)).pos, 0.3).all()


def test_line_flies_min_jerk_legs_between_two_points(scenes):
    traj = _make("line", scenes("empty_room"), seed=5, size_m=2.0, laps=1, v_max=0.5, a_max=1.5)
    a, b = np.array(traj.params["a"]), np.array(traj.params["b"])
    assert np.linalg.norm(b - a) == pytest.approx(2.0)
    pt = traj.sample(_dense_t(traj))
    # Peak speed of a min-jerk leg is 1.875 L / T_leg, and T_leg is set so it equals v_max here.
    assert np.linalg.norm(pt.vel, axis=-1).max() == pytest.approx(0.5, rel=1e-3)
    assert traj.length_m() == pytest.approx(4.0, rel=1e-4)  # one round trip
    np.testing.assert_allclose(pt.pos[-1], a, atol=1e-12)


def test_duration_is_honoured(scenes):
    for kind in ("figure_eight", "line", "random"):
        traj = _make(kind, scenes("office"), seed=0, duration_s=45.0)
        assert traj.duration_s == pytest.approx(45.0)


def test_random_flight_mean_speed_matches_the_paper_pace(scenes):
    scene = scenes("office")
    means = []
    for seed in (0, 1):
        traj = make_trajectory("random", scene, np.random.default_rng(seed), duration_s=300.0)
        assert traj.duration_s == pytest.approx(300.0)
        means.append(traj.length_m() / traj.duration_s)
    # Paper: 2,195.22 m in 9,492.01 s = 0.231 m/s; the default target is 0.25 m/s.
    assert PAPER_MEAN_SPEED_MPS == pytest.approx(0.231, abs=1e-3)
    assert all(0.2 <= m <= 0.3 for m in means), means


def test_random_flight_is_three_dimensional_with_yaw_turns(scenes):
    traj = _make("random", scenes("empty_room"), seed=3, duration_s=120.0)
    pt = traj.sample(_dense_t(traj, 0.05))
    assert np.ptp(pt.pos[:, 2]) > 0.5  # m of altitude change (z_range 0.5-2.0 m)
    assert np.sum(np.abs(np.diff(pt.yaw))) > math.pi  # rad of yaw turned in total


def _turning_fraction(traj) -> float:
    """Fraction of the flight spent turning on a radius under 2.5 m at over 0.25 m/s (horizontal)."""
    pt = traj.sample(_dense_t(traj, 0.02))
    v, a = pt.vel[:, :2], pt.acc[:, :2]
    speed = np.linalg.norm(v, axis=1)
    curvature = np.abs(v[:, 0] * a[:, 1] - v[:, 1] * a[:, 0]) / np.maximum(speed, 1e-9) ** 3
    return float(np.mean((speed > 0.25) & (curvature > 1 / 2.5)))


@pytest.mark.parametrize("scene_name", ("office", "meeting_room"))
def test_arc_legs_turn_for_long_within_the_limits_and_clear_of_obstacles(scenes, scene_name):
    scene = scenes(scene_name, 2)
    limits = dict(v_max=1.0, a_max=1.5, yaw_rate_max=0.6)
    straight = [_make("random", scene, seed, duration_s=82.0, **limits) for seed in (0, 1)]
    # An arc needs room: in a furnished room only some flights find one. The two with the most arcs, of eight.
    flights = [_make("random", scene, seed, duration_s=82.0, arc_prob=0.5, mean_speed=0.35, cruise_frac_min=0.3,
                     **limits) for seed in range(8)]
    curved = sorted(flights, key=lambda t: -t.params["n_arcs"])[:2]
    for traj in curved:
        pt = traj.sample(_dense_t(traj))
        assert np.linalg.norm(pt.vel, axis=-1).max() <= limits["v_max"] * (1 + 1e-9)
        assert np.linalg.norm(pt.acc, axis=-1).max() <= limits["a_max"] * (1 + 1e-6)
        assert np.abs(pt.yaw_rate).max() <= limits["yaw_rate_max"] * (1 + 1e-6)
        assert scene.is_free(pt.pos, 0.3).all()
    assert all(t.params["n_arcs"] == 0 for t in straight)
    # Straight legs turn only at the waypoints; the arcs hold a turn for most of their length.
    assert min(map(_turning_fraction, curved)) > 2 * max(map(_turning_fraction, straight))


def test_same_rng_seed_gives_the_same_trajectory(scenes):
    scene = scenes("office")
    t = np.linspace(0.0, 60.0, 777)
    for kind in TRAJECTORY_KINDS:
        a = _make(kind, scene, seed=11).sample(t)
        b = _make(kind, scene, seed=11).sample(t)
        c = _make(kind, scene, seed=12).sample(t)
        for field in ("pos", "vel", "acc", "yaw", "yaw_rate"):
            np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
        assert not np.array_equal(a.pos, c.pos)


def test_sample_is_vectorised_over_any_shape_of_t(scenes):
    traj = _make("square", scenes("empty_room"), seed=0)
    assert isinstance(traj, Trajectory)
    one = traj.sample(3.0)
    assert isinstance(one, TrajectoryPoint)
    assert one.pos.shape == (3,) and one.yaw.shape == ()
    grid = traj.sample(np.linspace(0.0, 10.0, 20).reshape(4, 5))
    assert grid.pos.shape == (4, 5, 3) and grid.acc.shape == (4, 5, 3) and grid.yaw_rate.shape == (4, 5)
    np.testing.assert_array_equal(grid.pos[1, 2], traj.sample(np.linspace(0.0, 10.0, 20)[7]).pos)


@pytest.mark.parametrize("kind, params, match", [
    ("spiral", {}, "unknown trajectory kind"),
    ("circle", {"v_max": -1.0}, "v_max"),
    ("random", {"a_max": 0.0}, "a_max"),
    ("circle", {"speed": 1.0}, "unknown parameter"),
    ("circle", {"laps": 2, "duration_s": 30.0}, "not both"),
    ("line", {"yaw": "velocity"}, "velocity"),
    ("circle", {"yaw": "spin"}, "yaw"),
    ("circle", {"dwell_s": 1.0}, "line"),
    ("random", {"mean_speed": 2.0}, "mean_speed"),
    ("random", {"z_range": (2.0, 1.0)}, "z_range"),
    ("random", {"z_range": (2.9, 3.5)}, "altitude band"),
    ("circle", {"yaw_amplitude_rad": 3.0, "yaw_period_s": 2.0}, "yaw_rate_max"),
    ("random", {"arc_prob": 1.5}, "arc_prob"),
    ("random", {"arc_radius_range": (2.0, 0.5)}, "arc_radius_range"),
    ("random", {"arc_angle_range": (0.0, 90.0)}, "arc_angle_range"),
])
def test_bad_input_raises_value_error_naming_it(scenes, kind, params, match):
    with pytest.raises(ValueError, match=match):
        make_trajectory(kind, scenes("office"), np.random.default_rng(0), **params)


def test_rng_must_be_a_generator(scenes):
    with pytest.raises(ValueError, match="Generator"):
        make_trajectory("circle", scenes("empty_room"), 0)


def test_nothing_fits_raises_value_error(scenes):
    tiny = scenes("empty_room", 0, size=(0.8, 0.8, 1.0))  # 0.2 m of free width, height with a 0.3 m margin
    with pytest.raises(ValueError, match="fits"):
        make_trajectory("circle", tiny, np.random.default_rng(0))
    with pytest.raises(ValueError):
        make_trajectory("random", tiny, np.random.default_rng(0), duration_s=30.0)


def test_a_random_flight_starting_in_a_pocket_draws_a_new_start_instead_of_failing(scenes):
    # Office layout 1503 with draw [1503, 0] (a flight of `collect --preset paper --seed 500`) first samples a
    # start boxed in by furniture, with no free 0.5-3 m leg out; the flight must start elsewhere instead.
    scene = scenes("office", 1503)
    traj = make_trajectory("random", scene, np.random.default_rng([1503, 0]), duration_s=82.0)
    pts = traj.sample(_dense_t(traj, 0.05)).pos
    assert traj.duration_s >= 82.0 - 1e-9
    assert scene.is_free(pts, 0.15).all()
