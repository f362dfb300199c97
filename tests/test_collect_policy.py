"""`collect --trajectory policy:PATH`: flights flown in closed loop on ground truth by a stable-baselines3 policy with
its sidecar's flight settings, recorded in the dataset format like the generated paths."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from envs.realism import DEFAULT_REALISM, sim_config
from policies.rl import PolicyFlight, load_policy, write_policy_flight
from tio_gym.cli import main
from tio_gym.collect import FlightJob, plan_jobs, policy_env_id, rng_seed
from tio_gym.dataset import imu_windows, read_manifest, read_sequence
from tio_gym.fly import fly_episode, make_env

PRETRAINED = Path(__file__).resolve().parent.parent / "policies" / "pretrained"
# A sidecar unlike the envs' defaults (1.0 m/s, unshaped), so that a flight without it would differ.
FLIGHT = PolicyFlight(action_max_speed=0.4, reference_shaping=True)


@pytest.fixture(scope="module")
def policy(tmp_path_factory) -> Path:
    """The shipped ground-truth Waypoints policy under its shipped name, with FLIGHT in its sidecar."""
    path = tmp_path_factory.mktemp("policy") / "ppo_waypoints_ground_truth.zip"
    shutil.copyfile(PRETRAINED / path.name, path)
    write_policy_flight(path, FLIGHT)
    return path


@pytest.fixture(scope="module")
def policy_file(policy, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("collected")
    assert main(["collect", "--scene", "office", "--trajectory", f"policy:{policy}", "--duration", "2", "--seed", "4",
                 "--out", str(out)]) == 0
    return out / "office_policy-ppo_waypoints_ground_truth_000004.h5"


def test_a_policy_flight_is_recorded_in_the_dataset_format(policy, policy_file):
    rec = read_sequence(policy_file)
    assert rec.attrs["trajectory"] == "policy:ppo_waypoints_ground_truth" and rec.attrs["scene"] == "office"
    params = json.loads(rec.attrs["trajectory_params"])
    assert params["policy_path"] == str(policy) and params["env_id"] == "tio_gym/Waypoints-v0"
    assert params["state_source"] == "ground_truth" and PolicyFlight(**params["flight"]) == FLIGHT
    assert len(params["policy_sha256"]) == 64 and not params["final"]["crashed"]
    assert len(rec.frame_t) == 31 and rec.duration_s == pytest.approx(2.0)
    assert rec.length_m > 0.1  # the policy flew
    np.testing.assert_allclose(imu_windows(rec.frame_t, rec.imu_t, rec.imu_gyro, rec.imu_acc), rec.frame_imu,
                               rtol=0, atol=2e-6)
    (entry,) = read_manifest(policy_file.parent)
    assert entry["trajectory"] == "policy:ppo_waypoints_ground_truth" and entry["split"] in ("train", "val", "test")


def test_the_recorded_flight_is_the_policy_flown_with_its_sidecar(policy, policy_file):
    """The same episode flown by tio_gym.fly in the env built with the sidecar's flight settings gives the recorded
    true path; built without them, another."""
    rec = read_sequence(policy_file)
    model = load_policy(policy)
    job = plan_jobs("office", f"policy:{policy}", 1, 4, 2.0)[0]
    paths = []
    for flight_config in (FLIGHT.flight_config(), PolicyFlight().flight_config()):
        env = make_env("tio_gym/Waypoints-v0", scene="office", state_source="ground_truth", max_episode_steps=30,
                       scene_seed=4, sim_config=sim_config(DEFAULT_REALISM), flight_config=flight_config)
        try:
            paths.append(fly_episode(env, model, rng_seed(job, 0), "waypoints")["gt"])
        finally:
            env.close()
    np.testing.assert_array_equal(paths[0], rec.frame_pos)
    assert np.abs(paths[1] - rec.frame_pos).max() > 0.01


def test_the_env_a_policy_flies_comes_from_its_name_or_its_policy_json(tmp_path):
    assert policy_env_id(PRETRAINED / "ppo_waypoints_estimator.zip") == "tio_gym/Waypoints-v0"
    (tmp_path / "policy.json").write_text(json.dumps({"env_id": "tio_gym/Hover-v0"}))
    assert policy_env_id(tmp_path / "policy.zip") == "tio_gym/Hover-v0"
    with pytest.raises(ValueError, match="<algo>_<task>_<state source>.zip"):
        policy_env_id(tmp_path / "mine.zip")


def test_bad_policy_trajectories_are_one_line_errors(tmp_path, capsys):
    odd = tmp_path / "mine.zip"
    shutil.copyfile(PRETRAINED / "ppo_waypoints_ground_truth.zip", odd)
    for spec, says in ((f"policy:{tmp_path / 'missing.zip'}", "does not exist"), (f"policy:{odd}", "which env"),
                       ("policy:", "expected policy:PATH"), (f"policy:{tmp_path}", "not a stable-baselines3")):
        assert main(["collect", "--scene", "office", "--trajectory", spec, "--out", str(tmp_path / "out")]) == 2
        err = capsys.readouterr().err.strip()
        assert says in err and len(err.splitlines()) == 1
    assert not (tmp_path / "out").exists()
    with pytest.raises(ValueError, match="policy_path"):
        FlightJob("office", "policy:mine", 0, 2.0)


def test_a_resumed_collection_refuses_files_another_policy_flew(policy, policy_file, tmp_path, capsys):
    argv = ["collect", "--scene", "office", "--trajectory", f"policy:{policy}", "--duration", "2", "--seed", "4",
            "--out", str(policy_file.parent)]
    assert main(argv) == 0 and "0 written, 1 already complete" in capsys.readouterr().out
    other = tmp_path / policy.name  # the same name, another policy: the estimator one's weights
    shutil.copyfile(PRETRAINED / "ppo_waypoints_estimator.zip", other)
    before = policy_file.read_bytes()
    assert main(argv[:4] + [f"policy:{other}"] + argv[5:]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "flown by another policy file" in err
    assert policy_file.read_bytes() == before
