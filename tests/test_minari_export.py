"""`fly --minari DATASET_ID`: the flown episodes as a Minari dataset under Minari's own path convention, loaded back
with minari.load_dataset and held to the flight; a bad or existing id is one line and overwrites nothing."""

import json
from pathlib import Path

import numpy as np
import pytest

minari = pytest.importorskip("minari")

from policies.rl import load_policy  # noqa: E402
from tio_gym.cli import main  # noqa: E402
from tio_gym.fly import episode_name  # noqa: E402
from tio_gym.minari_export import INFO_KEYS  # noqa: E402
from tio_gym.tum import read_tum  # noqa: E402

POLICY = Path(__file__).resolve().parent.parent / "policies" / "pretrained" / "ppo_waypoints_ground_truth.zip"
DATASET_ID = "tio-gym-test/waypoints-ppo-v0"
FLY = ["fly", "--env", "tio_gym/Waypoints-v0", "--policy", str(POLICY), "--state-source", "ground_truth",
       "--episodes", "2", "--max-steps", "6", "--seed", "5", "--plots", "0"]


@pytest.fixture(scope="module")
def flown(tmp_path_factory):
    """Two short episodes flown with --minari and --save-trajectories into a temporary Minari datasets folder."""
    root = tmp_path_factory.mktemp("minari")
    out = tmp_path_factory.mktemp("fly")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MINARI_DATASETS_PATH", str(root))
        assert main(FLY + ["--save-trajectories", "--minari", DATASET_ID, "--out", str(out)]) == 0
    return root, out


def _load(root, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    return minari.load_dataset(DATASET_ID)


def test_the_dataset_holds_the_flown_episodes(flown, monkeypatch):
    root, out = flown
    assert (root / DATASET_ID / "data" / "metadata.json").is_file()  # Minari's layout: <root>/<id>/data
    ds = _load(root, monkeypatch)
    report = json.loads((out / "results.json").read_text())
    assert ds.total_episodes == 2 and ds.total_steps == sum(r["steps"] for r in report["episodes"])
    model = load_policy(POLICY)
    for k, (ep, rec) in enumerate(zip(ds.iterate_episodes(), report["episodes"])):
        steps = rec["steps"]
        assert len(ep) == steps and ep.observations.shape == (steps + 1, 13) and ep.actions.shape == (steps, 4)
        # The actions are the deterministic policy's on the recorded observations, and the rewards sum to the return.
        np.testing.assert_allclose(ep.actions, model.predict(ep.observations[:-1], deterministic=True)[0], atol=1e-6)
        assert ep.rewards.sum() == pytest.approx(rec["return"], rel=1e-12)
        assert ep.truncations[-1] == rec["truncated"] and not ep.terminations[:-1].any()
        # The truth in the infos is the flight's true path, frame for frame (the TUM file written beside it).
        assert sorted(ep.infos) == sorted(INFO_KEYS)
        _, pos, _ = read_tum(out / "trajectories" / f"{episode_name(k, 5 + k)}_true.tum")
        np.testing.assert_array_equal(ep.infos["gt_pos"], pos)
    meta = ds.storage.metadata["tio_gym"]
    assert meta["env_id"] == "tio_gym/Waypoints-v0" and meta["state_source"] == "ground_truth"
    assert meta["action_max_speed_mps"] == 1.0 and meta["reference_shaping"] is False  # the policy's sidecar


def test_the_dataset_recovers_the_env_it_was_flown_in(flown, monkeypatch):
    ds = _load(flown[0], monkeypatch)
    first = next(ds.iterate_episodes())
    env = ds.recover_environment()
    try:
        flights = env.unwrapped.flights
        assert flights.max_episode_steps == 6 and flights.config.action.max_speed_xy_mps == 1.0
        obs, _ = env.reset(seed=5)
        np.testing.assert_array_equal(obs, first.observations[0])
        obs, *_ = env.step(first.actions[0])
        np.testing.assert_array_equal(obs, first.observations[1])
    finally:
        env.close()


@pytest.mark.parametrize("dataset_id, says", [
    (DATASET_ID, "already exists"), ("bad id", "expected [NAMESPACE/]NAME-vVERSION"),
    ("tio-gym-test/no-version", "expected [NAMESPACE/]NAME-vVERSION"), ("../up-v0", "expected [NAMESPACE/]NAME-vVERSION"),
])
def test_a_bad_or_existing_id_is_one_line_and_overwrites_nothing(flown, dataset_id, says, tmp_path, monkeypatch,
                                                                 capsys):
    root, _ = flown
    data = root / DATASET_ID / "data"
    before = {p.name: p.read_bytes() for p in data.iterdir()}
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    assert main(FLY + ["--minari", dataset_id, "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len([line for line in err if "error" in line]) == 1 and says in err[-1]
    assert not (tmp_path / "out").exists()  # refused before any flight
    assert {p.name: p.read_bytes() for p in data.iterdir()} == before
    assert sorted(p.name for p in root.iterdir()) == ["tio-gym-test"]  # no staging folder left
