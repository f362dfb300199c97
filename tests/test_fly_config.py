"""FlyConfig: what `tio-gym fly` flies, validated on construction, the same from the CLI as from Python."""

import dataclasses

import pytest

from envs.onboard import ActionConfig, VelocityFilterConfig
from envs.realism import DEFAULT_REALISM
from envs.state_source import DEFAULT_ESTIMATOR_ROTATION, DEFAULT_ESTIMATOR_RUNTIME
from tio_gym.cli import build_parser
from tio_gym.commands import fly_config
from tio_gym.fly import FlyConfig

WAYPOINTS = "tio_gym/Waypoints-v0"


def test_the_defaults_resolve_to_the_flight_behind_the_figures():
    follower = FlyConfig(WAYPOINTS, "waypoint").resolved()
    assert (follower.reference_shaping, follower.estimator_rotation, follower.action_max_speed_mps) == (
        True, DEFAULT_ESTIMATOR_ROTATION, ActionConfig.max_speed_xy_mps)
    flight = follower.flight_config()
    assert flight.action.reference_shaping and flight.estimator_runtime == DEFAULT_ESTIMATOR_RUNTIME
    assert FlyConfig("tio_gym/Explore-v0", "explore").resolved().reference_shaping is False
    # a setting given is kept
    assert FlyConfig(WAYPOINTS, "waypoint", reference_shaping=False).resolved().reference_shaping is False


def test_the_cli_builds_the_config_a_python_user_passes(tmp_path):
    argv = ["fly", "--env", WAYPOINTS, "--policy", "waypoint", "--scene", "office", "--episodes", "3", "--seed", "7",
            "--max-tilt-deg", "20", "--max-speed", "0.4", "--velocity-filter", "hold", "--no-reference-shaping",
            "--task-params", '{"count": 2}', "--plots", "0", "--out", str(tmp_path)]
    assert fly_config(build_parser().parse_args(argv)) == FlyConfig(
        WAYPOINTS, "waypoint", scene="office", episodes=3, seed=7, max_tilt_deg=20.0, max_speed_mps=0.4,
        velocity_filter=VelocityFilterConfig(imu_propagation=False), reference_shaping=False,
        task_params={"count": 2}, plots=0, out_dir=str(tmp_path), realism=DEFAULT_REALISM)


@pytest.mark.parametrize("field, value, message", [
    ("env_id", "tio_gym/Nope-v0", "unknown env id"),
    ("policy", "pilot", "unknown policy 'pilot'"),
    ("state_source", "gps", "unknown state_source 'gps'"),
    ("episodes", 0, "episodes=0"),
    ("episodes", True, "episodes=True"),
    ("scene", "moon", "unknown scene 'moon'"),
    ("degradation", "view_loss", "view_loss"),
    ("max_episode_steps", 0, "max_episode_steps=0"),
    ("task_params", [1], "task_params"),
    ("plots", -1, "plots=-1"),
    ("estimator_runtime", "tpu", "estimator_runtime='tpu'"),
    ("estimator_rotation", "compass", "estimator_rotation='compass'"),
    ("max_tilt_deg", 95.0, "max_tilt_deg"),
    ("action_max_speed_mps", 0.0, "action_max_speed_mps=0.0"),
    ("velocity_tau_s", float("nan"), "velocity_tau_s"),
    ("reference_shaping", "yes", "reference_shaping='yes'"),
    ("velocity_filter", "hold", "velocity_filter='hold'"),
    ("realism", "studio", "studio"),
])
def test_a_bad_field_is_refused_naming_it(field, value, message):
    with pytest.raises(ValueError, match=message):
        dataclasses.replace(FlyConfig(WAYPOINTS, "waypoint"), **{field: value})


def test_an_estimator_checkpoint_needs_the_estimator_and_a_model_is_given_once(tmp_path):
    with pytest.raises(ValueError, match="only with state_source 'estimator'"):
        FlyConfig(WAYPOINTS, "waypoint", "ground_truth", estimator_checkpoint=tmp_path / "m.pt")
    with pytest.raises(ValueError, match="not both"):
        FlyConfig(WAYPOINTS, "waypoint", estimator_checkpoint=tmp_path / "m.pt").env_kwargs(model=object())


def test_the_explorer_flies_an_estimate_with_the_velocity_filter_it_was_tuned_on():
    from policies.explore import VELOCITY_FILTER
    from tio_gym.fly import FlyConfig

    assert FlyConfig("tio_gym/Explore-v0", "explore", "estimator").resolved().velocity_filter == VELOCITY_FILTER
    assert FlyConfig("tio_gym/Explore-v0", "explore", "ground_truth").resolved().velocity_filter is None  # held
    assert FlyConfig("tio_gym/Waypoints-v0", "waypoint", "estimator").resolved().velocity_filter is None
