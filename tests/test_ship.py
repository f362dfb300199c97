"""`--ship` writes into the source checkout the packages run from, or into a named folder; never into an installed
package."""

from pathlib import Path

import pytest

import tio_gym.ship
from policies.rl import PolicyFlight, read_policy_flight
from tio_gym.cli import main
from tio_gym.ship import ESTIMATOR_SHIP_DIR, POLICY_SHIP_DIR, ship_dir, source_checkout


@pytest.fixture
def checkout(tmp_path, monkeypatch) -> Path:
    """The packages seen as imported from a source checkout at tmp_path/checkout."""
    root = tmp_path / "checkout"
    root.mkdir()
    (root / "pyproject.toml").write_text("[project]\nname = 'tio-gym'\n")
    monkeypatch.setattr(tio_gym.ship, "_PACKAGES_ROOT", root)
    return root


@pytest.fixture
def installed(tmp_path, monkeypatch) -> Path:
    """The packages seen as installed: site-packages holds no pyproject.toml."""
    site = tmp_path / "site-packages"
    site.mkdir()
    monkeypatch.setattr(tio_gym.ship, "_PACKAGES_ROOT", site)
    return site


def test_this_test_run_imports_the_packages_from_the_checkout():
    assert source_checkout() == Path(__file__).resolve().parent.parent


def test_a_checkout_ships_into_its_own_folders(checkout):
    assert ship_dir(ESTIMATOR_SHIP_DIR) == checkout / "estimator" / "checkpoints"
    assert ship_dir(POLICY_SHIP_DIR) == checkout / "policies" / "pretrained"
    assert ship_dir(POLICY_SHIP_DIR, "elsewhere") == Path("elsewhere")


def test_an_installed_package_needs_a_named_folder(installed, tmp_path):
    with pytest.raises(ValueError, match="not run from a source checkout; name the folder to ship into with --ship-to"):
        ship_dir(ESTIMATOR_SHIP_DIR)
    assert ship_dir(ESTIMATOR_SHIP_DIR, tmp_path / "mine") == tmp_path / "mine"


@pytest.mark.parametrize("argv", [
    ["train-estimator", "--data", "no-such-folder", "--variant", "naive", "--ship"],
    ["train-policy", "--env", "tio_gym/Waypoints-v0", "--ship"],
    ["eval-estimator", "--data", "no-such-folder", "--model-card"],
])
def test_the_commands_refuse_to_ship_into_an_installed_package_before_any_work(argv, installed, tmp_path, capsys,
                                                                            monkeypatch):
    import policies.rl

    monkeypatch.setattr(policies.rl, "train_policy", lambda *a, **k: pytest.fail("trained before the check"))
    assert main(argv + ["--out", str(tmp_path / "out")]) != 0
    err = capsys.readouterr().err.strip()
    assert "--ship-to DIR" in err and len(err.splitlines()) == 1
    assert not any(installed.rglob("*"))


def test_train_policy_ships_the_trained_zip_and_its_flight_settings_into_the_named_folder(installed, tmp_path, monkeypatch):
    import policies.rl

    trained = tmp_path / "run" / "policy.zip"
    trained.parent.mkdir()
    trained.write_bytes(b"PK zip")

    def fake(env_id, algo, steps, n_envs, seed, out, env_kwargs, **kw):
        return {"num_timesteps": 0, "wall_s": 0.0, "steps_per_s": 0.0, "policy": str(trained), "checkpoints": [],
                "tensorboard": None}

    monkeypatch.setattr(policies.rl, "train_policy", fake)
    dest = tmp_path / "ship"
    assert main(["train-policy", "--env", "tio_gym/Waypoints-v0", "--state-source", "ground_truth",
                 "--reference-shaping", "--action-max-speed", "0.6", "--ship-to", str(dest),
                 "--out", str(tmp_path / "run")]) == 0
    assert (dest / "ppo_waypoints_ground_truth.zip").read_bytes() == b"PK zip"
    assert sorted(p.name for p in dest.iterdir()) == ["ppo_waypoints_ground_truth.flight.json",
                                                      "ppo_waypoints_ground_truth.zip"]
    # the sidecar holds the settings it was trained with, which fly applies (tests/test_policy_flight.py)
    assert read_policy_flight(dest / "ppo_waypoints_ground_truth.zip") == PolicyFlight(
        action_max_speed=0.6, reference_shaping=True, estimator_rotation="gyro", velocity_filter="hold")
