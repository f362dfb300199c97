"""A policy's flight settings travel in its <name>.flight.json sidecar: fly and load_policy apply them where no
flag names the setting, an explicit flag wins, and the waypoint follower flies shaped by default."""

import json
import shutil
from pathlib import Path

import pytest

from policies.rl import PolicyFlight, flight_sidecar, load_policy, read_policy_flight, write_policy_flight
from tio_gym.cli import main
from tio_gym.fly import FlyConfig, fly

PRETRAINED = Path(__file__).resolve().parent.parent / "policies" / "pretrained"
KW = dict(max_episode_steps=3, plots=0)


@pytest.fixture
def policy(tmp_path) -> Path:
    """The shipped ground-truth PPO policy, copied with a sidecar that differs from every default."""
    path = tmp_path / "ppo.zip"
    shutil.copyfile(PRETRAINED / "ppo_waypoints_ground_truth.zip", path)
    write_policy_flight(path, PolicyFlight(action_max_speed=0.4, reference_shaping=True, estimator_rotation="model",
                                           velocity_filter="0.3,0.1"))
    return path


def test_every_shipped_policy_carries_its_flight_settings():
    zips = sorted(PRETRAINED.glob("*.zip"))
    assert zips and all(flight_sidecar(z).is_file() for z in zips)
    # The estimator policy is trained at 0.35 m/s per axis through the shaper (policies/pretrained/POLICY_CARD.md),
    # with the velocity filter's gains of its training.
    assert read_policy_flight(PRETRAINED / "ppo_waypoints_estimator.zip") == PolicyFlight(
        action_max_speed=0.35, reference_shaping=True, estimator_rotation="gyro", velocity_filter="0.15,0.2")
    assert read_policy_flight(PRETRAINED / "ppo_waypoints_ground_truth.zip") == PolicyFlight(velocity_filter="hold")


def test_fly_applies_the_sidecar_where_no_setting_is_given(policy, tmp_path):
    onboard = fly(FlyConfig("tio_gym/Waypoints-v0", str(policy), "ground_truth", 1, out_dir=tmp_path / "a", **KW),
                  progress=False)["onboard"]
    assert (onboard["action_max_speed_xy_mps"], onboard["reference_shaping"], onboard["estimator_rotation"]) == (
        0.4, True, "model")
    assert (onboard["velocity_filter"]["source_gain"], onboard["velocity_filter"]["drag_gain"]) == (0.3, 0.1)


def test_an_explicit_setting_wins_over_the_sidecar(policy, tmp_path):
    onboard = fly(FlyConfig("tio_gym/Waypoints-v0", str(policy), "ground_truth", 1, out_dir=tmp_path / "a", **KW,
                            action_max_speed_mps=0.8, reference_shaping=False, estimator_rotation="gyro"),
                  progress=False)["onboard"]
    assert (onboard["action_max_speed_xy_mps"], onboard["reference_shaping"], onboard["estimator_rotation"]) == (
        0.8, False, "gyro")
    out = tmp_path / "cli"
    assert main(["fly", "--env", "tio_gym/Waypoints-v0", "--policy", str(policy), "--state-source", "ground_truth",
                 "--episodes", "1", "--max-steps", "3", "--plots", "0", "--no-reference-shaping", "--out", str(out),
                 "--json"]) == 0
    onboard = json.loads((out / "fly.json").read_text())["onboard"]
    assert (onboard["action_max_speed_xy_mps"], onboard["reference_shaping"], onboard["estimator_rotation"]) == (
        0.4, False, "model")


def test_the_waypoint_follower_flies_shaped_unless_told_not_to(tmp_path):
    assert fly(FlyConfig("tio_gym/Waypoints-v0", "waypoint", "ground_truth", 1, out_dir=tmp_path / "a", **KW),
               progress=False)["onboard"]["reference_shaping"] is True
    assert fly(FlyConfig("tio_gym/Waypoints-v0", "waypoint", "ground_truth", 1, out_dir=tmp_path / "b",
                         reference_shaping=False, **KW), progress=False)["onboard"]["reference_shaping"] is False


def test_load_policy_attaches_the_flight_settings_and_their_env_config(policy):
    model = load_policy(policy)
    assert model.flight == read_policy_flight(policy)
    cfg = model.flight.flight_config()
    assert cfg.action.max_speed_xy_mps == 0.4 and cfg.action.reference_shaping and cfg.estimator_rotation == "model"
    assert (cfg.velocity_filter.source_gain, cfg.velocity_filter.drag_gain) == (0.3, 0.1)


def test_a_sidecar_that_is_not_flight_settings_is_refused_naming_the_file(policy):
    flight_sidecar(policy).write_text(json.dumps({"action_max_speed": -1.0}))
    with pytest.raises(ValueError, match=r"ppo\.flight\.json.*action_max_speed=-1\.0"):
        read_policy_flight(policy)
    flight_sidecar(policy).write_text(json.dumps({"velocity_filter": "fast"}))
    with pytest.raises(ValueError, match=r"ppo\.flight\.json.*velocity filter 'fast'"):
        read_policy_flight(policy)
    flight_sidecar(policy).write_text(json.dumps({"speed": 1.0}))
    with pytest.raises(ValueError, match=r"ppo\.flight\.json.*speed"):
        read_policy_flight(policy)
