"""The Gymnasium envs: API checks, determinism, the truth firewall, termination and bad input."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import tio_gym  # noqa: F401  (registers the ids)
from envs.flights import FlightConfig
from envs.registration import ENV_IDS, MAX_EPISODE_STEPS, make
from envs.render import EST_RGB, TRUE_RGB
from envs.simulation import SealedTruth, Simulation
from envs.tasks import ExploreTask, WaypointsTask
from envs.tio_env import ExploreEnv, HoverEnv, WaypointsEnv
from estimator import TIOFormer, TIOFormerConfig

torch.set_num_threads(1)
SMALL = dict(d_model=32, cnn_channels=(8, 8, 16), imu_channels=(8, 16, 16), view_ff=32, temporal_ff=48,
             summary_hidden=32, head_hidden=32, temporal_layers=2)
ENV_CLASSES = (HoverEnv, WaypointsEnv, ExploreEnv)
SOURCES = ("estimator", "ground_truth", "imu_only")


def tiny_model() -> TIOFormer:
    torch.manual_seed(0)
    return TIOFormer(TIOFormerConfig(**SMALL)).eval()


def make_env(cls=HoverEnv, state_source="estimator", **kw):
    if state_source == "estimator":
        kw.setdefault("model", tiny_model())
    # A generous divergence bound: the untrained model's estimate drifts fast.
    kw.setdefault("flight_config", FlightConfig(diverge_m=50.0))
    return cls(state_source=state_source, **kw)


@pytest.mark.parametrize("cls", ENV_CLASSES)
@pytest.mark.parametrize("source", SOURCES)
def test_gymnasium_and_sb3_env_checkers_pass(cls, source):
    env = make_env(cls, source, max_episode_steps=8, tof_obs=source == "estimator")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # any checker warning fails the test
        gym_check_env(env, skip_render_check=True)
        sb3_check_env(env, warn=True)
    env.close()


def test_registered_ids_make_the_envs_with_position_actions_and_tof_grids():
    assert set(ENV_IDS) <= set(gym.registry)
    env = gym.make("tio_gym/Waypoints-v0", state_source="ground_truth", action_mode="position", tof_obs=True)
    obs, info = env.reset(seed=0)
    assert obs.shape == (13 + 384,) and obs.dtype == np.float32 and env.observation_space.contains(obs)
    assert {"gt_pos", "gt_quat", "est_pos", "est_quat", "crashed"} <= set(info)
    obs, *_ = env.step(np.array([0.5, 0.0, 0.0, 0.0], dtype=np.float32))
    assert np.all((obs[13:] >= 0) & (obs[13:] <= 1)) and obs[13:].max() > 0
    env.close()


def _steps_to_truncation(env, cap):
    """Steps of zero velocity (a hover) until the episode ends, at most cap; and whether it ended truncated."""
    env.reset(seed=0)
    for k in range(1, cap + 1):
        _, _, term, trunc, info = env.step(np.zeros(4, dtype=np.float32))
        assert not term, f"episode terminated at step {k}: {info}"
        if trunc:
            return k, True
    return cap, False


@pytest.mark.parametrize("limit", [None, 400, 7])
def test_gym_make_episode_length_is_the_time_limit_given_or_the_registered_default(limit):
    # The TimeLimit of gymnasium.make owns the episode: longer and shorter than the default (300) alike.
    kw = {} if limit is None else {"max_episode_steps": limit}
    env = gym.make("tio_gym/Hover-v0", state_source="ground_truth", **kw)
    expected = MAX_EPISODE_STEPS["tio_gym/Hover-v0"] if limit is None else limit
    assert env.spec.max_episode_steps == expected
    assert _steps_to_truncation(env, expected + 5) == (expected, True)
    env.close()


def test_direct_construction_and_make_vec_keep_the_envs_own_limit():
    env = HoverEnv(state_source="ground_truth")
    assert env.flights.max_episode_steps == MAX_EPISODE_STEPS["tio_gym/Hover-v0"]
    env.close()
    vec = gym.make_vec("tio_gym/Hover-v0", num_envs=1, state_source="ground_truth", max_episode_steps=4)
    vec.reset(seed=0)
    flags = [bool(vec.step(np.zeros((1, 4), dtype=np.float32))[3][0]) for _ in range(4)]
    assert flags == [False, False, False, True]
    vec.close()


def _episode(env, seed, steps=25):
    obs, info = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    out = [obs]
    for _ in range(steps):
        obs, r, term, trunc, info = env.step(rng.uniform(-1, 1, 4).astype(np.float32))
        out += [obs, np.array([r, term, trunc]), info["gt_pos"], info["est_pos"]]
        if term or trunc:
            break
    return out


def test_same_seed_gives_the_same_episode_bit_for_bit():
    deg = "view_loss=1:burst,pixel_loss=0.2:patch,range_noise=0.01,imu_noise=2"
    a = _episode(make_env(WaypointsEnv, degradation=deg, tof_obs=True), 11)
    b = _episode(make_env(WaypointsEnv, degradation=deg, tof_obs=True), 11)
    c = _episode(make_env(WaypointsEnv, degradation=deg, tof_obs=True), 12)
    assert len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b))
    assert not np.array_equal(a[0], c[0])


class _Spy:
    """Forwards to the onboard loop and records the type of the truth the simulator hands it."""

    def __init__(self, loop):
        self.loop, self.seen = loop, set()

    def __getattr__(self, name):
        return getattr(self.loop, name)

    def __call__(self, t, gyro, acc, truth):
        self.seen.add(type(truth))
        return self.loop(t, gyro, acc, truth)


def test_gyro_rotation_holds_the_heading_of_a_turning_flight_to_the_calibrated_gyro():
    from envs.rotations import quat_to_yaw

    errors = {}
    for rotation in ("model", "gyro"):
        # The datasheet gyro: its at-rest offset is all of its error but the noise (the flight preset adds scale
        # and temperature errors that the offset read at rest does not hold).
        env = make_env(HoverEnv, "estimator", flight_config=FlightConfig(diverge_m=50.0, estimator_rotation=rotation),
                       realism="datasheet")
        env.reset(seed=2)
        for _ in range(30):  # 2 s turning at up to 0.8 rad/s (the untrained model's own rotation is noise)
            *_, info = env.step(np.array([0.0, 0.0, 0.0, 0.8], dtype=np.float32))
        yaw_error = quat_to_yaw(info["est_quat"]) - quat_to_yaw(info["gt_quat"])
        errors[rotation] = abs(float(np.angle(np.exp(1j * yaw_error))))
        env.close()
    assert errors["gyro"] < 0.005  # rad: the at-rest offset removed, the gyro's noise and the pre-integration left
    assert errors["model"] > 10 * errors["gyro"]
    with pytest.raises(ValueError, match="estimator_rotation='compass'"):
        FlightConfig(estimator_rotation="compass")


def _estimated_path(env, steps: int = 20) -> np.ndarray:
    """The estimated positions (n, 3) of one seeded episode under a fixed action; closes the env."""
    env.reset(seed=4)
    est = []
    for _ in range(steps):
        _, _, terminated, truncated, info = env.step(np.array([0.2, -0.1, 0.0, 0.1], dtype=np.float32))
        est.append(info["est_pos"])
        if terminated or truncated:
            break
    env.close()
    return np.array(est)


@pytest.mark.parametrize("compiled", ["onnx", "torchscript"])
def test_compiled_estimator_runtimes_fly_the_episode_the_torch_runtime_flies(compiled):
    if compiled == "onnx":
        pytest.importorskip("onnxruntime")
    paths = {runtime: _estimated_path(make_env(HoverEnv, "estimator", flight_config=FlightConfig(
        diverge_m=50.0, estimator_runtime=runtime))) for runtime in ("torch", compiled)}
    assert len(paths["torch"]) > 5 and np.abs(np.diff(paths["torch"], axis=0)).max() > 1e-4  # it moves
    np.testing.assert_allclose(paths[compiled], paths["torch"], rtol=0, atol=1e-4)


def test_the_default_estimator_runtime_is_the_fastest_and_flies_the_torch_runtimes_episode():
    assert FlightConfig().estimator_runtime == "auto"
    paths = {}
    for runtime in (None, "torch"):
        named = {} if runtime is None else {"estimator_runtime": runtime}
        env = gym.make("tio_gym/Hover-v0", model=tiny_model(), flight_config=FlightConfig(diverge_m=50.0, **named))
        assert env.unwrapped.flights.source.odometry.runtime == (runtime or "numba")  # its config: the kernel's
        paths[runtime] = _estimated_path(env)
    assert len(paths["torch"]) > 5 and np.abs(np.diff(paths["torch"], axis=0)).max() > 1e-4  # it moves
    np.testing.assert_allclose(paths[None], paths["torch"], rtol=0, atol=1e-4)  # the compiled runtimes' tolerance


@pytest.mark.parametrize("source", ["estimator", "imu_only"])
def test_inner_loop_never_reads_the_truth(source):
    env = make_env(HoverEnv, source)
    spy = _Spy(env.flights.loops[0])
    env.flights.loops[0] = spy
    env.reset(seed=0)
    for _ in range(10):
        env.step(np.array([0.5, -0.5, 0.2, 0.3], dtype=np.float32))
    # The loop got only sealed truths, and a sealed truth raises on any read: the flight above never read it.
    assert spy.seen == {SealedTruth}
    with pytest.raises(RuntimeError, match="read truth.pos"):
        SealedTruth().pos
    env.close()


def test_a_controller_reading_sealed_truth_fails():
    with Simulation("empty_room", 0) as sim:
        with pytest.raises(RuntimeError, match="onboard controller read truth"):
            sim.reset(np.array([0.0, 0.0, 1.0]), 0.0, lambda t, g, a, truth: truth.pos, controller_sees_truth=False)


def test_flying_into_the_floor_crashes_and_terminates_with_the_penalty():
    env = make_env(HoverEnv, "ground_truth")
    env.reset(seed=2)
    for k in range(120):
        obs, r, term, trunc, info = env.step(np.array([0.0, 0.0, -1.0, 0.0], dtype=np.float32))
        if term:
            break
    assert term and not trunc and info["crashed"] and r < -9.0
    with pytest.raises(RuntimeError, match="after the episode ended"):
        env.step(np.zeros(4, dtype=np.float32))
    env.close()


def test_diverged_estimate_terminates_and_time_limit_truncates():
    env = make_env(HoverEnv, "imu_only", flight_config=FlightConfig(diverge_m=0.01), degradation="imu_noise=50")
    env.reset(seed=0)
    for _ in range(100):
        *_, term, trunc, info = env.step(np.zeros(4, dtype=np.float32))
        if term:
            break
    assert term and info["diverged"] and info["est_error_m"] > 0.01
    env = make_env(HoverEnv, "ground_truth", max_episode_steps=3)
    env.reset(seed=0)
    flags = [env.step(np.zeros(4, dtype=np.float32))[2:4] for _ in range(3)]
    assert flags == [(False, False), (False, False), (False, True)]


def test_waypoints_are_free_space_chains_reached_on_true_error():
    env = make_env(WaypointsEnv, "ground_truth")
    env.reset(seed=4)
    task: WaypointsTask = env.flights.tasks[0]
    scene = env.flights.scene
    chain = np.vstack([env.flights.frames[0].truth.pos, task.waypoints])
    legs = np.linalg.norm(np.diff(chain, axis=0), axis=1)
    assert np.all((legs >= 1.0) & (legs <= 2.5))
    assert all(scene.segment_free(a, b, 0.4) for a, b in zip(chain[:-1], chain[1:]))
    far = task.waypoints[0] + np.array([0.3, 0.0, 0.0])
    r0, done, info = task.step(far, far)
    assert info["waypoint_index"] == 0 and r0 < 10
    r1, done, info = task.step(task.waypoints[0] + 0.1, far)  # 0.17 m away: reached
    assert info["waypoint_index"] == 1 and r1 > 10 and not done


def test_a_start_with_no_leg_in_the_band_gets_the_nearest_free_leg_and_an_enclosed_one_a_clear_error():
    from types import SimpleNamespace

    from envs.tasks import REACH_RADIUS_M, WaypointsConfig

    env = make_env(WaypointsEnv, "ground_truth")
    env.reset(seed=4)
    scene, start = env.flights.scene, env.flights.frames[0].truth.pos
    task = WaypointsTask(WaypointsConfig(min_leg_m=40.0, max_leg_m=50.0))  # longer than the room
    task.reset(np.random.default_rng(0), scene, start, start)
    chain = np.vstack([start, task.waypoints])
    legs = np.linalg.norm(np.diff(chain, axis=0), axis=1)
    assert task.waypoints.shape == (4, 3) and np.all(legs >= 2 * REACH_RADIUS_M) and np.all(legs < 40.0)
    assert all(scene.segment_free(a, b, 0.4) for a, b in zip(chain[:-1], chain[1:]))
    walled_in = SimpleNamespace(name="cell", sample_free=scene.sample_free, segment_free=lambda *a: False)
    with pytest.raises(ValueError, match="cell.*no free waypoint joined by a free leg"):
        WaypointsTask().reset(np.random.default_rng(0), walled_in, start, start)
    env.close()


def test_starts_targets_and_waypoints_lie_in_the_collectors_altitude_band():
    from envs.tasks import FLIGHT_BAND_M, HoverTask

    lo, hi = FLIGHT_BAND_M
    for cls in (HoverEnv, WaypointsEnv):
        env = make_env(cls, "ground_truth", scene="office")
        for seed in range(6):
            env.reset(seed=seed)
            task = env.flights.tasks[0]
            pts = [env.flights.frames[0].truth.pos] + (list(task.waypoints) if isinstance(task, WaypointsTask)
                                                        else [task.goal] if isinstance(task, HoverTask) else [])
            assert all(lo <= p[2] <= hi for p in pts), (cls.__name__, seed, [round(float(p[2]), 2) for p in pts])
        env.close()
    with pytest.raises(ValueError, match="start_z_range_m"):
        FlightConfig(start_z_range_m=(2.0, 1.0))
    with pytest.raises(ValueError, match="no interior"):
        env.flights.scene.sample_free(np.random.default_rng(0), 0.4, z_range=(5.0, 6.0))


def test_velocity_commands_reach_the_controller_through_a_bounded_smooth_reference():
    from envs.onboard import ActionConfig, OnboardLoop
    from envs.quadrotor import QuadrotorParams

    cfg = ActionConfig(reference_shaping=True)
    loop = OnboardLoop(QuadrotorParams(), action=cfg)
    loop.reset(np.zeros(3), 0.0)
    loop.set_action(np.array([1.0, -1.0, 1.0, 0.0]))  # full-scale step: (1, -1, 0.5) m/s
    vel, acc = [], []
    for _ in range(int(6.0 / loop.dt)):
        loop._shape_reference()
        vel.append(loop._vel_ref.copy())
        acc.append(loop._acc_ref.copy())
    vel, acc = np.array(vel), np.array(acc)
    jerk = np.diff(acc, axis=0) / loop.dt
    assert np.linalg.norm(acc, axis=1).max() <= cfg.max_accel_mps2 + 1e-9
    assert np.linalg.norm(jerk, axis=1).max() <= cfg.max_jerk_mps3 + 1e-6
    np.testing.assert_allclose(vel[-1], [1.0, -1.0, 0.5], atol=0.01)  # settled after 6 s
    assert np.all(np.abs(vel).max(axis=0) <= np.array([1.0, 1.0, 0.5]) * 1.01)  # no overshoot to speak of
    # On the truth, a full-scale forward step banks the drone gently when shaped: body rates within the
    # collected flights' (under 0.4 rad/s), against about 2 rad/s unshaped (the default).
    peaks = []
    for shaped in (True, False):
        env = make_env(HoverEnv, "ground_truth", scene="empty_room",
                       flight_config=FlightConfig(action=ActionConfig(reference_shaping=shaped)))
        env.reset(seed=0)
        sim = env.flights.sims[0]
        rates = []
        for _ in range(12):
            *_, term, trunc, _info = env.step(np.array([1.0, 0.0, 0.0, 0.0], dtype=np.float32))
            if term or trunc:  # a wall ahead ends the episode, with the impact's rates
                break
            rates.append(np.abs(sim.quad.state().omega_body[:2]).max())
        assert len(rates) >= 8
        peaks.append(max(rates))
        env.close()
    assert peaks[0] < 0.5 < 1.0 < peaks[1]
    with pytest.raises(ValueError, match="reference_shaping"):
        ActionConfig(reference_shaping=1)


def test_explore_rewards_new_voxels_once():
    env = make_env(ExploreEnv, "ground_truth")
    env.reset(seed=0)
    task: ExploreTask = env.flights.tasks[0]
    start_cov = task.visited.sum()
    p = task.centres[task.free & ~task.visited][0]
    assert task.step(p, p)[0] == 1.0 and task.step(p, p)[0] == 0.0
    assert task.visited.sum() == start_cov + 1 and 0 < task.step(p, p)[2]["coverage"] < 1


def test_floor_plan_coverage_counts_columns_visited_at_any_height():
    env = make_env(ExploreEnv, "ground_truth")
    env.reset(seed=0)
    task: ExploreTask = env.flights.tasks[0]
    cols = task.free.sum(axis=2)
    i, j = np.argwhere((cols >= 2) & ~task.visited_columns)[0]  # a column not visited yet, two free voxels high
    low, high = task.centres[i, j][task.free[i, j]][:2]
    before = task.step(low, low)[2]
    plan = task.step(low, low)[2]["plan_coverage"]
    after_high = task.step(high, high)[2]
    assert after_high["coverage"] > before["coverage"]  # a new voxel...
    assert after_high["plan_coverage"] == plan  # ...in a column already visited
    assert plan == pytest.approx(task.visited_columns.sum() / task.num_free_columns) and 0 < plan < 1


def test_rgb_array_render_draws_true_and_estimated_paths():
    env = make_env(HoverEnv, "imu_only", render_mode="rgb_array")
    env.reset(seed=1)
    for _ in range(15):
        env.step(np.array([1.0, 0.0, 0.0, 0.0], dtype=np.float32))
    img = env.render()
    assert img.shape == (240, 320, 3) and img.dtype == np.uint8
    assert np.all(img == TRUE_RGB, axis=-1).sum() > 20 and np.all(img == EST_RGB, axis=-1).sum() > 20
    env.close()


@pytest.mark.parametrize("kwargs, match", [
    (dict(scene="moon"), "unknown scene 'moon'"),
    (dict(state_source="oracle"), "unknown state_source 'oracle'.*estimator, ground_truth, imu_only"),
    (dict(action_mode="thrust"), "unknown action_mode 'thrust'.*velocity, position"),
    (dict(degradation="view_loss=9:random"), "view_loss K=9"),
    (dict(render_mode="human"), "render_mode='human'"),
    (dict(max_episode_steps=0), "max_episode_steps=0"),
    (dict(wind=3), r"unknown keyword argument\(s\) \['wind'\]"),
    (dict(model=object()), "model= is used only by state_source='estimator'"),
])
def test_bad_kwargs_raise_value_errors(kwargs, match):
    kwargs = {"state_source": "ground_truth", **kwargs}
    with pytest.raises(ValueError, match=match):
        HoverEnv(**kwargs)


def test_bad_ids_raise():
    with pytest.raises(ValueError, match="unknown env id 'tio_gym/Race-v0'.*Hover-v0"):
        make("tio_gym/Race-v0")
    with pytest.raises(gym.error.Error):
        gym.make("tio_gym/Race-v0")


@pytest.mark.parametrize("action, match", [
    ([np.nan, 0, 0, 0], "non-finite"),
    ([0, 0, 1.5, 0], "out of range"),
    ([0, 0, 0], r"shape \(4,\)"),
])
def test_bad_actions_raise_value_errors(action, match):
    env = make_env(HoverEnv, "ground_truth")
    env.reset(seed=0)
    with pytest.raises(ValueError, match=match):
        env.step(np.array(action, dtype=np.float32))
    env.close()


def test_check_actions_is_check_action_per_row():
    from envs.onboard import check_action, check_actions

    a = np.array([[0.5, -1.0, 1.0 + 5e-7, 0.0], [9.0, 9.0, 9.0, 9.0], [-0.25, 0.0, 1.0, -1.0 - 5e-7]], np.float32)
    rows = np.array([0, 2])
    out = check_actions(a, rows, 3)
    assert out.dtype == np.float64 and np.array_equal(out[1], np.zeros(4))  # rows not asked for stay zero
    for i in rows:
        assert np.array_equal(out[i], check_action(a[i]))
    assert np.array_equal(check_actions([[0.1, 0.2, 0.3, 0.4]], np.array([0]), 1)[0], [0.1, 0.2, 0.3, 0.4])
    with pytest.raises(ValueError, match=r"action \[9.0, 9.0, 9.0, 9.0\] is out of range"):
        check_actions(a, np.array([0, 1, 2]), 3)
    a[2, 1], a[1, 0] = np.nan, np.inf
    with pytest.raises(ValueError, match=r"action \[inf, 9.0, 9.0, 9.0\] has non-finite"):  # the first bad row's
        check_actions(a, np.array([0, 1, 2]), 3)
    with pytest.raises(ValueError, match=r"shape \(4,\), got \(3,\)"):
        check_actions(np.zeros((1, 3)), np.array([0]), 1)
