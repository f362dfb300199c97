"""The shipped TIO-Former checkpoint loads, matches its config and runs one streaming step."""

import numpy as np
import pytest
import torch

from estimator import StreamingOdometry, TIOFormerConfig, load_pretrained
from estimator.checkpoint import CHECKPOINT_DIR, PRETRAINED_CONFIG


def test_shipped_checkpoint_loads_with_the_default_architecture_on_calibrated_imu():
    model = load_pretrained()
    assert model.config == PRETRAINED_CONFIG
    assert PRETRAINED_CONFIG == TIOFormerConfig(imu_calibration="at_rest", view_values="per_view",
                                                geometry="range_flow_gated")
    assert not model.training
    assert abs(model.num_parameters() - 1.252e6) / 1.252e6 < 0.1


def test_shipped_checkpoint_streams_a_hovering_frame_without_drifting_far():
    torch.set_num_threads(1)
    odo = StreamingOdometry(load_pretrained(), num_envs=2)
    start = np.array([[0.0, 0.0, 1.0], [1.0, -1.0, 1.5]])
    odo.reset(start, np.tile([0.0, 0.0, 0.0, 1.0], (2, 1)))
    # A drone at rest 1 m from walls: constant ranges, the accelerometer reading +g.
    range_mm = np.full((2, 6, 8, 8), 1000, np.uint16)
    status = np.zeros((2, 6, 8, 8), np.uint8)
    imu = np.zeros((2, 8, 6), np.float32)
    imu[..., 5] = 9.81
    first = odo.step(range_mm, status, imu)
    np.testing.assert_array_equal(first.pos, start)  # the first step only fills the previous frame
    for _ in range(15):
        est = odo.step(range_mm, status, imu)
    assert np.isfinite(est.pos).all() and np.isfinite(est.quat).all()
    # One second at rest: a sensible estimator moves less than 0.5 m.
    assert np.linalg.norm(est.pos - start, axis=1).max() < 0.5


def test_load_pretrained_checks_the_architecture():
    with pytest.raises(ValueError, match="d_model"):
        load_pretrained(expected_config=TIOFormerConfig(d_model=64, temporal_ff=256))
    with pytest.raises(FileNotFoundError, match="no pretrained estimator 'nope'"):
        load_pretrained("nope")
    assert (CHECKPOINT_DIR / "tio_former.pt").stat().st_size < 8 * 2**20  # a few MiB
