"""Policies on the envs' observations, the SB3 glue, and the `fly` / `train-policy` commands."""

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

import tio_gym  # noqa: F401  (registers the ids)
from envs.flights import FlightConfig
from envs.onboard import ActionConfig
from envs.rotations import yaw_to_quat
from envs.tasks import REACH_RADIUS_M
from envs.tio_env import ExploreEnv, HoverEnv, WaypointsEnv
from envs.tof import VIEW_NAMES
from estimator import TIOFormer, TIOFormerConfig
from policies.explore import Clearances, ExplorerConfig, ReactiveExplorer, fence_clearances
from policies.rl import TrainPolicyConfig, load_policy, train_policy
from policies.waypoint import WaypointFollower, WaypointFollowerConfig
from tio_gym.cli import main
from tio_gym.fly import FlyConfig, fly

torch.set_num_threads(1)
SHORT_COURSE = dict(count=2, min_leg_m=0.5, max_leg_m=0.8)  # two waypoints 0.5-0.8 m apart


def _obs(rel=(0.0, 0.0, 0.0), z=1.5, **depth_m) -> np.ndarray:
    """A level, still observation at height z [m] with every view reading a flat depth_m[view] (default 3 m)."""
    o = np.zeros(13 + 384, dtype=np.float32)
    o[2], o[9] = z, 1.0
    o[10:13] = rel
    grids = o[13:].reshape(6, 8, 8)
    for v, name in enumerate(VIEW_NAMES):
        grids[v] = depth_m.get(name, 3.0) / 4.0
    return o


# -- waypoint follower ----------------------------------------------------------------------------

def test_waypoint_follower_commands_a_capped_velocity_along_the_target_offset():
    c = WaypointFollowerConfig()
    pol = WaypointFollower(c)
    far, near = np.zeros(13, np.float32), np.zeros(13, np.float32)
    far[10:13] = (3.0, 4.0, -2.0)  # 5 m away horizontally: speed capped, direction kept
    near[10:13] = (0.1, 0.0, 0.05)
    a, state = pol.predict(np.stack([far, near]))
    assert state is None and a.shape == (2, 4) and a.dtype == np.float32
    np.testing.assert_allclose(a[0], [0.6 * c.max_speed_xy_mps, 0.8 * c.max_speed_xy_mps,
                                      -c.max_speed_z_mps / 0.5, 0.0], atol=1e-6)
    np.testing.assert_allclose(a[1], [c.gain_per_s * 0.1, 0.0, c.gain_per_s * 0.05 / 0.5, 0.0], atol=1e-6)
    single, _ = pol.predict(near)
    np.testing.assert_array_equal(single, a[1])


def test_waypoint_follower_in_position_mode_steps_at_most_max_step_towards_the_target():
    pol = WaypointFollower(WaypointFollowerConfig(max_step_m=0.5), action_mode="position",
                           action_config=ActionConfig(pos_step_m=1.0))
    o = np.zeros(13, np.float32)
    o[10:13] = (0.0, -2.0, 0.0)
    a, _ = pol.predict(o)
    np.testing.assert_allclose(a, [0.0, -0.5, 0.0, 0.0], atol=1e-6)


def test_waypoint_follower_rejects_bad_observations_and_configs():
    with pytest.raises(ValueError, match="shape"):
        WaypointFollower().predict(np.zeros(5))
    with pytest.raises(ValueError, match="non-finite"):
        WaypointFollower().predict(np.full(13, np.nan))
    with pytest.raises(ValueError, match="gain_per_s"):
        WaypointFollowerConfig(gain_per_s=-1.0)
    with pytest.raises(ValueError, match="action_mode"):
        WaypointFollower(action_mode="thrust")


@pytest.mark.parametrize("mode", ["velocity", "position"])
def test_waypoint_follower_on_ground_truth_reaches_every_waypoint_of_a_short_course(mode):
    env = WaypointsEnv(state_source="ground_truth", action_mode=mode, task_params=SHORT_COURSE,
                       max_episode_steps=150)
    pol = WaypointFollower.from_env(env)
    obs, info = env.reset(seed=3)
    for _ in range(150):
        obs, _, terminated, truncated, info = env.step(pol.predict(obs)[0])
        if terminated or truncated:
            break
    env.close()
    assert not info["crashed"] and info["waypoint_index"] == 2 and info["is_success"]
    assert info["target_error_m"] < REACH_RADIUS_M  # the true distance to the last waypoint when it was reached


# -- explorer -------------------------------------------------------------------------------------

def test_explorer_cruises_straight_in_the_open_and_stops_and_turns_at_a_wall_ahead():
    c = ExplorerConfig()
    pol = ReactiveExplorer(c)
    a, _ = pol.predict(np.stack([_obs(), _obs(front=0.5, right=1.0)]))
    np.testing.assert_allclose(a[0], [c.cruise_speed_mps, 0.0, 0.0, 0.0], atol=1e-6)
    assert a[1, 0] <= 0.0  # no forward motion into the wall
    assert a[1, 3] == pytest.approx(c.yaw_rate_rad_s)  # turns in place, to the left: the left is more open
    slowing, _ = ReactiveExplorer(c).predict(_obs(front=1.0))  # within slow_range_m: slower, steering
    ramp = (1.0 - c.stop_range_m) / (c.slow_range_m - c.stop_range_m)
    assert slowing[0] == pytest.approx(c.cruise_speed_mps * ramp) and abs(slowing[3]) > 0.0


def test_explorer_holds_its_turn_until_the_front_clears_past_clear_range():
    c = ExplorerConfig()
    pol = ReactiveExplorer(c)
    first, _ = pol.predict(_obs(front=0.5, left=1.0))  # blocked: turns right (the right is more open)
    assert first[3] == pytest.approx(-c.yaw_rate_rad_s)
    mid, _ = pol.predict(_obs(front=1.0, left=3.0, right=1.0))  # between stop and clear: same turn
    assert mid[3] == pytest.approx(-c.yaw_rate_rad_s)
    done, _ = pol.predict(_obs(front=3.0))
    assert done[3] == pytest.approx(0.0)
    pol.predict(_obs(front=0.5, left=1.0))
    again, _ = pol.predict(_obs(front=1.0, left=3.0, right=1.0), episode_start=np.array([True]))
    assert again[3] > 0.0  # a new episode forgets the right turn in place: it steers to the open left


def test_explorer_holds_its_steering_side_until_the_front_clears_past_slow_range():
    c = ExplorerConfig()
    pol = ReactiveExplorer(c)
    left_open, right_open = _obs(front=1.0, left=1.0, right=0.9), _obs(front=1.0, left=0.9, right=1.0)
    first, _ = pol.predict(left_open)  # within slow_range_m: steers to the more open left
    assert first[3] > 0.0
    held, _ = pol.predict(right_open)  # the right now reads more open, but the side is held: no chatter
    assert held[3] == pytest.approx(first[3])
    blocked, _ = pol.predict(_obs(front=0.5, left=0.9, right=1.0))  # blocked: turns in place to the same side
    assert blocked[3] == pytest.approx(c.yaw_rate_rad_s)
    pol.predict(_obs(front=3.0))  # clear past slow_range_m: the side is forgotten
    again, _ = pol.predict(right_open)
    assert again[3] < 0.0


def test_explorer_pushes_off_side_walls_and_keeps_floor_and_ceiling_clearance():
    c = ExplorerConfig()
    a, _ = ReactiveExplorer(c).predict(np.stack([_obs(left=0.3), _obs(down=0.3), _obs(up=0.2, z=2.0)]))
    assert a[0, 1] == pytest.approx(-c.side_gain_per_s * (c.side_range_m - 0.3))  # pushed right (-y)
    # and forward no faster than keeps the motion inside the right view's cone (the diagonals are blind)
    assert a[0, 0] == pytest.approx(abs(a[0, 1]) * math.tan(math.radians(c.view_half_fov_deg)))
    assert a[0, 0] < c.cruise_speed_mps
    assert a[1, 2] > 0.0 and a[2, 2] < 0.0
    blind, _ = ReactiveExplorer(c).predict(_obs(front=0.0))  # no return reads as max range, not as a wall
    assert blind[0] == pytest.approx(c.cruise_speed_mps)


def _at(o: np.ndarray, x: float, y: float, yaw: float = 0.0) -> np.ndarray:
    """o at estimated position (x, y) [m] with heading yaw [rad]."""
    o = o.copy()
    o[0], o[1] = x, y
    o[6:10] = yaw_to_quat(yaw)
    return o


ROOM = ((-2.0, -1.0, 0.0), (2.0, 1.0, 2.5))  # m, a 4 x 2 m room's interior


def test_fence_clearances_are_the_distances_to_the_inset_walls_along_each_boresight():
    far = Clearances(*(np.full(2, 9.0) for _ in range(8)))
    lo, hi = np.array([-1.8, -0.8, 0.0]), np.array([1.8, 0.8, 2.5])  # ROOM inset by 0.2 m
    k = fence_clearances(far, np.array([[0.0, 0.0, 1.0], [1.0, 0.5, 1.0]]), np.array([0.0, math.pi / 2]), lo, hi)
    np.testing.assert_allclose(k.front, [1.8, 0.3])
    np.testing.assert_allclose(k.back, [1.8, 1.3])
    np.testing.assert_allclose(k.left, [0.8, 2.8])  # heading +y: the left is -x
    np.testing.assert_allclose(k.right, [0.8, 0.8])
    q = math.radians(11.25)  # the front halves' centres, a quarter of the 45 deg field of view off the boresight
    np.testing.assert_allclose(k.front_left, [1.8 / math.cos(q), 0.3 / math.cos(q)])
    np.testing.assert_allclose(k.front_right, [1.8 / math.cos(q), 0.3 / math.cos(q)])
    assert np.all(k.down == 9.0) and np.all(k.up == 9.0)  # the fence is walls only
    near = Clearances(*(np.full(2, 0.1) for _ in range(8)))  # what the grids see closer wins
    assert all(np.all(getattr(fence_clearances(near, np.zeros((2, 3)), np.zeros(2), lo, hi), f) == 0.1)
               for f in ("front", "left", "right", "back"))
    outside = fence_clearances(far, np.array([[2.5, 0.0, 1.0]]), np.zeros(1), lo, hi)
    # an estimate past the fence: blocked going further out, free to come back in
    assert outside.front[0] == 0.0 and outside.back[0] == pytest.approx(4.3)


def test_explorer_geofence_stops_it_at_a_wall_its_grids_do_not_see():
    c = ExplorerConfig()
    blind = _obs(**{name: 0.0 for name in VIEW_NAMES})  # no view returns anything (glass, black, lost)
    fenced = ReactiveExplorer(c, room=ROOM)
    a, _ = fenced.predict(np.stack([_at(blind, 0.0, 0.0), _at(blind, 1.5, 0.0), _at(blind, -1.5, 0.0, math.pi),
                                    _at(blind, 0.0, 0.7)]))
    assert a[0, 0] == pytest.approx(c.cruise_speed_mps)  # 1.8 m to the fence ahead: in the open
    assert a[1, 0] < 0.0 and a[2, 0] < 0.0  # 0.3 m to the fence ahead (either heading): backs off
    assert abs(a[1, 3]) == pytest.approx(c.yaw_rate_rad_s)  # and turns in place
    assert a[3, 1] < 0.0  # 0.1 m to the fence on the left: pushed right
    free, _ = ReactiveExplorer(c).predict(_at(blind, 1.5, 0.0))  # without a room the wall is invisible
    assert free[0] == pytest.approx(c.cruise_speed_mps)
    off, _ = ReactiveExplorer(dataclasses.replace(c, geofence=False), room=ROOM).predict(_at(blind, 1.5, 0.0))
    assert off[0] == pytest.approx(c.cruise_speed_mps)


def test_explorer_geofence_settings_are_validated():
    with pytest.raises(ValueError, match="fence_inset_m"):
        ExplorerConfig(fence_inset_m=-0.1)
    with pytest.raises(ValueError, match="geofence"):
        ExplorerConfig(geofence="yes")
    with pytest.raises(ValueError, match="no free volume"):
        ReactiveExplorer(room=((0.0, 0.0, 0.0), (0.3, 2.0, 2.0)))  # 0.3 m wide, inset 0.2 m from each wall
    assert ReactiveExplorer(ExplorerConfig(fence_inset_m=0.0), room=ROOM).fence[1][0] == 2.0


def test_explorer_needs_the_tof_grids():
    env = ExploreEnv(state_source="ground_truth")
    with pytest.raises(ValueError, match="tof_obs=True"):
        ReactiveExplorer.from_env(env)
    env.close()
    with pytest.raises(ValueError, match="shape"):
        ReactiveExplorer().predict(np.zeros(13))


def test_explorer_flies_a_corridor_without_crashing():
    env = ExploreEnv(scene="corridor", state_source="ground_truth", tof_obs=True, max_episode_steps=300)
    pol = ReactiveExplorer.from_env(env)
    obs, info = env.reset(seed=0)
    start = info["gt_pos"]
    for _ in range(300):
        obs, _, terminated, truncated, info = env.step(pol.predict(obs)[0])
        if terminated or truncated:
            break
    env.close()
    assert truncated and not info["crashed"] and not info["out_of_bounds"]
    assert np.linalg.norm(info["gt_pos"] - start) > 1.0 and info["coverage"] > 0.02


# -- fly ------------------------------------------------------------------------------------------

EPISODE_KEYS = {"seed", "steps", "success", "crashed", "out_of_bounds", "diverged", "final_error_m", "ate_m",
                "final_est_error_m", "path_length_m", "return", "max_speed_mps", "max_tilt_deg"}
SUMMARY_KEYS = {"episodes", "success_rate", "crash_rate", "final_error_m_mean", "ate_m_mean", "episodes_per_s",
                "env_steps_per_s", "realtime_factor", "max_speed_mps_mean", "max_tilt_deg_mean"}


def test_fly_cli_writes_results_table_and_plots(tmp_path):
    out = tmp_path / "fly"
    rc = main(["fly", "--env", "tio_gym/Waypoints-v0", "--policy", "waypoint", "--state-source", "ground_truth",
               "--episodes", "2", "--seed", "3", "--max-steps", "150", "--task-params", json.dumps(SHORT_COURSE),
               "--plots", "1", "--out", str(out), "--json"])
    assert rc == 0
    res = json.loads((out / "results.json").read_text())
    assert len(res["episodes"]) == 2 and EPISODE_KEYS | {"waypoints_reached"} <= set(res["episodes"][0])
    assert SUMMARY_KEYS | {"waypoints_reached_mean"} <= set(res["summary"])
    assert res["summary"]["success_rate"] == 1.0 and res["summary"]["ate_m_mean"] == 0.0  # ground truth
    assert res["onboard"]["velocity_filter"]["imu_propagation"] is False  # ground truth's exact velocity, held
    assert res["onboard"]["follower_max_speed_mps"] == 0.5 and res["onboard"]["reference_shaping"] is True  # default
    for ep in res["episodes"]:  # the follower caps 0.5 m/s horizontally and 0.4 m/s vertically (plus overshoot)
        assert 0.3 < ep["max_speed_mps"] < 1.3 and 1.0 < ep["max_tilt_deg"] < 35.0
    assert (out / "table.md").read_text().count("| yes |") == 2
    assert [Path(p).name for p in res["plots"]] == ["paths_000.png"] and (out / "paths_000.png").stat().st_size > 0
    assert (out / "fly.json").is_file()


def test_fly_max_tilt_bounds_how_hard_the_onboard_loop_banks(tmp_path):
    base = FlyConfig("tio_gym/Waypoints-v0", "waypoint", "ground_truth", 1, max_episode_steps=150,
                     task_params=SHORT_COURSE, plots=0, seed=5)
    free = fly(dataclasses.replace(base, out_dir=tmp_path / "a", reference_shaping=False),
               progress=False)["episodes"][0]
    held = fly(dataclasses.replace(base, out_dir=tmp_path / "b", max_tilt_deg=6.0, reference_shaping=False),
               progress=False)["episodes"][0]
    # the follower's default: shaped
    shaped = fly(dataclasses.replace(base, out_dir=tmp_path / "d"), progress=False)["episodes"][0]
    assert free["max_tilt_deg"] > 15.0 > held["max_tilt_deg"] + 5.0  # the default 35 deg limit lets it bank hard
    # The limit bounds the commanded thrust direction; the attitude loop overshoots it by a few degrees.
    assert held["max_tilt_deg"] < 12.0 and held["success"]  # a gentler flight still reaches the course
    assert shaped["max_tilt_deg"] < 12.0 and shaped["success"]  # so does a shaped one
    with pytest.raises(ValueError, match="max_tilt_deg"):
        dataclasses.replace(base, max_tilt_deg=95.0)


def test_fly_max_speed_caps_the_follower_and_a_negative_velocity_tau_is_refused(tmp_path):
    base = FlyConfig("tio_gym/Waypoints-v0", "waypoint", "ground_truth", 1, max_episode_steps=150,
                     task_params=SHORT_COURSE, plots=0, seed=3, reference_shaping=False)
    slow = fly(dataclasses.replace(base, out_dir=tmp_path / "a", max_speed_mps=0.3), progress=False)["episodes"][0]
    free = fly(dataclasses.replace(base, out_dir=tmp_path / "b", max_speed_mps=0.9), progress=False)["episodes"][0]
    # 0.3 m/s horizontal and the follower's 0.4 m/s vertical cap: at most 0.5 m/s, plus the loop's overshoot.
    assert slow["max_speed_mps"] < 0.6 and free["max_speed_mps"] > slow["max_speed_mps"] + 0.2, (slow, free)
    scaled = fly(dataclasses.replace(base, out_dir=tmp_path / "e", action_max_speed_mps=0.3), progress=False)
    # the env's action of 1 commands 0.3 m/s per horizontal axis: the follower's 0.5 m/s cap falls to it
    assert scaled["onboard"]["action_max_speed_xy_mps"] == 0.3 and scaled["episodes"][0]["max_speed_mps"] < 0.6
    with pytest.raises(ValueError, match="max_speed_mps.*speed cap"):
        dataclasses.replace(base, env_id="tio_gym/Explore-v0", policy="explore", max_speed_mps=0.3)
    with pytest.raises(ValueError, match="velocity_tau_s"):
        dataclasses.replace(base, velocity_tau_s=-1.0)


def test_fly_explore_on_the_estimator_reports_coverage_and_a_nonzero_ate(tmp_path):
    torch.manual_seed(0)
    small = TIOFormer(TIOFormerConfig(d_model=32, cnn_channels=(8, 8, 16), imu_channels=(8, 16, 16), view_ff=32,
                                      temporal_ff=48, summary_hidden=32, head_hidden=32, temporal_layers=2)).eval()
    res = fly(FlyConfig("tio_gym/Explore-v0", "explore", "estimator", 1, out_dir=tmp_path, max_episode_steps=10,
                        plots=0), model=small, progress=False)
    ep = res["episodes"][0]
    assert 0.0 < ep["coverage"] <= 1.0 and 0.0 < ep["plan_coverage"] <= 1.0 and "plan_coverage_mean" in res["summary"]
    assert ep["ate_m"] > 0.0 and ep["final_error_m"] is None  # an untrained model drifts; explore has no target


def test_fly_starts_an_episode_after_a_crash_uncrashed(tmp_path):
    # IMU dead reckoning with its velocity held over each frame (no onboard filter) drifts into the wall in
    # episode 0 (seed 4, empty room); episode 1 must start clean.
    from envs.onboard import VelocityFilterConfig

    res = fly(FlyConfig("tio_gym/Waypoints-v0", "waypoint", "imu_only", 2, out_dir=tmp_path, max_episode_steps=40,
                        plots=0, seed=4, velocity_filter=VelocityFilterConfig(imu_propagation=False)), progress=False)
    first, second = res["episodes"]
    assert first["crashed"] and second["steps"] > 1


# -- SB3 glue -------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def trained_zip(tmp_path_factory) -> Path:
    """A PPO policy trained for 64 steps (plumbing, not skill) through the CLI."""
    out = tmp_path_factory.mktemp("ppo")
    rc = main(["train-policy", "--env", "tio_gym/Waypoints-v0", "--algo", "ppo", "--steps", "64", "--n-envs", "2",
               "--state-source", "ground_truth", "--max-steps", "40", "--checkpoint-every", "32", "--reference-shaping",
               "--out", str(out)])
    assert rc == 0
    return out


def test_train_policy_cli_writes_policy_checkpoints_and_tensorboard_logs(trained_zip):
    assert (trained_zip / "policy.zip").is_file() and not list(trained_zip.glob(".*tmp*"))
    assert sorted(p.name for p in (trained_zip / "checkpoints").glob("*.zip")) == ["ppo_32_steps.zip",
                                                                                  "ppo_64_steps.zip"]
    assert list((trained_zip / "tb").rglob("events.out.tfevents.*"))
    meta = json.loads((trained_zip / "policy.json").read_text())
    assert meta["num_timesteps"] == 64 and meta["env_kwargs"]["state_source"] == "ground_truth"
    assert meta["command"].startswith("tio-gym train-policy --env tio_gym/Waypoints-v0")
    from envs.realism import DEFAULT_REALISM

    assert "--seed 0 " in meta["command"] and f" --reference-shaping --realism {DEFAULT_REALISM} --out " in meta["command"]
    assert "--tof-obs" not in meta["command"] and meta["reference_shaping"] is True


def test_train_policy_cli_passes_the_reference_shaper_and_runtime_to_the_envs(monkeypatch, tmp_path):
    import policies.rl

    seen = {}

    def fake(env_id, algo, steps, n_envs, seed, out, env_kwargs, **kw):
        seen.update(env_kwargs)
        return {"num_timesteps": 0, "wall_s": 0.0, "steps_per_s": 0.0, "policy": "", "checkpoints": [],
                "tensorboard": None}

    monkeypatch.setattr(policies.rl, "train_policy", fake)
    assert main(["train-policy", "--env", "tio_gym/Waypoints-v0", "--reference-shaping", "--estimator-runtime", "onnx",
                 "--out", str(tmp_path)]) == 0
    assert seen["flight_config"].action.reference_shaping and seen["flight_config"].estimator_runtime == "onnx"
    seen.clear()
    assert main(["train-policy", "--env", "tio_gym/Waypoints-v0", "--action-max-speed", "0.6", "--out", str(tmp_path)]) == 0
    assert seen["flight_config"].action.max_speed_xy_mps == 0.6 and not seen["flight_config"].action.reference_shaping
    seen.clear()
    assert main(["train-policy", "--env", "tio_gym/Waypoints-v0", "--estimator-rotation", "model",
                 "--out", str(tmp_path)]) == 0
    assert seen["flight_config"].estimator_rotation == "model"  # the paper's integration (the default is gyro)
    seen.clear()
    assert main(["train-policy", "--env", "tio_gym/Waypoints-v0", "--out", str(tmp_path)]) == 0
    assert "flight_config" not in seen  # the env's own defaults: unshaped, the default runtime
    from envs.realism import DEFAULT_REALISM

    assert seen["realism"] == DEFAULT_REALISM
    seen.clear()
    assert main(["train-policy", "--env", "tio_gym/Waypoints-v0", "--realism", "flight:0.5", "--out", str(tmp_path)]) == 0
    assert seen["realism"] == "flight:0.5"
    seen.clear()
    assert main(["train-policy", "--env", "tio_gym/Waypoints-v0", "--estimator-runtime", "torch",
                 "--out", str(tmp_path)]) == 0
    assert seen["flight_config"].estimator_runtime == "torch"  # eager PyTorch, off the default
    assert seen["scene"] == "empty_room"
    seen.clear()
    assert main(["train-policy", "--env", "tio_gym/Waypoints-v0", "--scene", "office, corridor", "--out",
                 str(tmp_path)]) == 0
    assert seen["scene"] == ["office", "corridor"]


def test_load_policy_reads_the_zip_back_and_flies_it(trained_zip, tmp_path):
    env = WaypointsEnv(state_source="ground_truth", scene="office")  # other scene bounds, same shape: accepted
    model = load_policy(trained_zip / "policy.zip", env)
    obs, _ = env.reset(seed=0)
    action, _ = model.predict(obs, deterministic=True)
    env.close()
    assert action.shape == (4,) and np.all(np.abs(action) <= 1.0)
    res = fly(FlyConfig("tio_gym/Hover-v0", str(trained_zip / "policy.zip"), "ground_truth", 1, out_dir=tmp_path,
                        max_episode_steps=5, plots=0), progress=False)
    assert res["episodes"][0]["steps"] == 5


def test_load_policy_rejects_an_env_with_another_observation_space(trained_zip):
    env = WaypointsEnv(state_source="ground_truth", tof_obs=True)
    with pytest.raises(ValueError, match=r"observation space.*\(13,\).*\(397,\)"):
        load_policy(trained_zip / "policy.zip", env)
    env.close()
    office = HoverEnv(state_source="ground_truth", scene="office")
    with pytest.raises(ValueError, match="observation space"):
        load_policy(trained_zip / "policy.zip", office, strict_bounds=True)
    office.close()
    with pytest.raises(FileNotFoundError):
        load_policy(trained_zip / "missing.zip")
    with pytest.raises(ValueError, match="not a stable-baselines3 policy"):
        load_policy(trained_zip / "policy.json")


def test_train_policy_runs_sac_on_the_batched_env(tmp_path):
    s = train_policy("tio_gym/Hover-v0", "sac", steps=32, n_envs=2, seed=1, out_dir=tmp_path,
                     env_kwargs={"state_source": "ground_truth", "max_episode_steps": 20,
                                 "flight_config": FlightConfig()}, tensorboard=False)
    assert s["num_timesteps"] == 32 and Path(s["policy"]).is_file()
    assert s["env_kwargs"]["flight_config"] == "<FlightConfig>"
    assert load_policy(s["policy"]).__class__.__name__ == "SAC"


def test_train_policy_config_is_validated():
    with pytest.raises(ValueError, match="algo"):
        TrainPolicyConfig(algo="dqn")
    with pytest.raises(ValueError, match="n_envs"):
        TrainPolicyConfig(n_envs=0)


# -- bad input on the command line ----------------------------------------------------------------

@pytest.mark.parametrize("argv, named", [
    (["fly", "--env", "tio_gym/Hover-v0", "--policy", "bogus"], "bogus"),
    (["fly", "--env", "Nope-v0", "--policy", "waypoint"], "tio_gym/Hover-v0"),
    (["fly", "--env", "tio_gym/Hover-v0", "--policy", "missing.zip"], "missing.zip"),
    (["fly", "--env", "tio_gym/Hover-v0", "--policy", "waypoint", "--task-params", "{count"], "--task-params"),
    (["train-policy", "--env", "tio_gym/Hover-v0", "--algo", "dqn"], "dqn"),
    (["train-policy", "--env", "Nope-v0", "--state-source", "ground_truth"], "Nope-v0"),
    (["train-policy", "--env", "tio_gym/Hover-v0", "--state-source", "ground_truth", "--scene", "office,attic"],
     "attic"),
])
def test_bad_cli_values_give_one_line_errors_and_exit_2(argv, named, tmp_path, capsys):
    assert main(argv + ["--out", str(tmp_path)]) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if not line.startswith("pybullet build time")]
    assert len(err) == 1 and named in err[0] and err[0].startswith(f"tio-gym {argv[0]}: error:")


@pytest.mark.parametrize("value, named", [("0.15", "'source', 'hold' or two gains"), ("0,0.5", "source_gain")])
def test_a_bad_velocity_filter_is_an_argument_error(value, named, tmp_path, capsys):
    assert main(["fly", "--env", "tio_gym/Hover-v0", "--policy", "waypoint", "--velocity-filter", value,
                 "--out", str(tmp_path)]) == 2  # argparse's own error for a value its type refuses
    err = capsys.readouterr().err
    assert "argument --velocity-filter" in err and named in err and "Traceback" not in err


@pytest.mark.parametrize("name, source", [("ppo_waypoints_estimator", "estimator"),
                                          ("ppo_waypoints_ground_truth", "ground_truth")])
def test_the_shipped_ppo_policies_fit_the_waypoints_env_and_act_within_bounds(name, source):
    path = Path(__file__).resolve().parents[1] / "policies" / "pretrained" / f"{name}.zip"
    env = WaypointsEnv(scene="office", state_source=source)
    try:
        model = load_policy(path, env)  # raises if the spaces do not fit
        obs, _ = env.reset(seed=0)
        action, _ = model.predict(obs, deterministic=True)
        assert action.shape == (4,) and np.all(np.abs(action) <= 1.0)
        obs, *_ = env.step(action)
        assert env.observation_space.contains(obs)
    finally:
        env.close()


def test_policy_training_runs_on_its_torch_threads_and_gives_the_callers_back(tmp_path, monkeypatch):
    from policies import rl

    seen = []
    real = rl._algorithm

    def spy(cfg, env, tb):
        seen.append(torch.get_num_threads())
        return real(cfg, env, tb)

    monkeypatch.setattr(rl, "_algorithm", spy)
    caller = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        rl.train_policy("tio_gym/Hover-v0", "ppo", steps=16, n_envs=2, out_dir=tmp_path, tensorboard=False,
                        env_kwargs={"state_source": "ground_truth"})
        assert seen == [1] and torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(caller)
    with pytest.raises(ValueError, match="torch_threads=0"):
        rl.TrainPolicyConfig(torch_threads=0)
