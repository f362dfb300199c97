"""`collect --trajectory explore`: flights flown in closed loop by the reactive explorer, recorded in the dataset
format like the generated paths."""

import json

import numpy as np
import pytest

from tio_gym.cli import main
from tio_gym.collect import FlightJob, fly
from envs.realism import DEFAULT_REALISM, sim_config
from tio_gym.dataset import imu_windows, read_manifest, read_sequence


@pytest.fixture(scope="module")
def explore_file(tmp_path_factory):
    out = tmp_path_factory.mktemp("explore")
    assert main(["collect", "--scene", "office", "--trajectory", "explore", "--duration", "4", "--seed", "3",
                 "--out", str(out)]) == 0
    return out / "office_explore_000003.h5"


def test_an_explore_flight_is_recorded_in_the_dataset_format(explore_file):
    rec = read_sequence(explore_file)
    assert rec.attrs["trajectory"] == "explore" and rec.attrs["scene"] == "office"
    params = json.loads(rec.attrs["trajectory_params"])
    assert params["policy"] == "explore" and params["state_source"] == "ground_truth"
    assert 0.0 < params["coverage"] <= 1.0 and params["explorer"]["cruise_speed_mps"] > 0
    assert len(rec.frame_t) == 61 and rec.duration_s == pytest.approx(4.0)
    assert rec.length_m > 0.5  # the explorer flew
    # The raw stream with the still start-up period, and frames consistent with it: the IMU windows resampled
    # from the stored (float32) stream, and the truth at the frame times that fall on the IMU clock.
    assert (rec.imu_t <= 0).sum() == 1001
    np.testing.assert_allclose(imu_windows(rec.frame_t, rec.imu_t, rec.imu_gyro, rec.imu_acc), rec.frame_imu,
                               rtol=0, atol=2e-6)
    on_grid = np.isin(rec.frame_t, rec.imu_t)
    assert on_grid.sum() == 21
    np.testing.assert_array_equal(rec.frame_pos[on_grid], rec.gt_pos[np.isin(rec.imu_t, rec.frame_t)])
    (entry,) = read_manifest(explore_file.parent)
    assert entry["trajectory"] == "explore" and entry["split"] in ("train", "val", "test")


def test_an_explore_flight_is_reproducible(explore_file):
    again = fly(FlightJob("office", "explore", 3, 4.0), sim_config(DEFAULT_REALISM))  # collect's default
    rec = read_sequence(explore_file)
    assert np.array_equal(again.range_mm, rec.range_mm)
    assert np.array_equal(again.frame_pos, rec.frame_pos)


def test_unknown_trajectory_kinds_are_refused():
    with pytest.raises(ValueError, match="explore"):
        FlightJob("office", "wander", 0, 4.0)
