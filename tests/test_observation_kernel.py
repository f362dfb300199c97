"""The compiled observation rows against their numpy form (with math's atan2, cos and sin), bit for bit."""

import math

import numpy as np
import pytest

from envs.observation_kernel import STATE_DIM, observation_rows
from envs.tof import STATUS_NEW, STATUS_VALID

MAX_MM = 4000.0


def numpy_rows(pos, vel, quat, target, lo, hi, range_mm, status, tof: bool) -> np.ndarray:
    """The observation rows in whole-array numpy operations and math's atan2, cos and sin per row (the C
    library's: numpy's array forms may take other implementations, e.g. SVML on AVX-512)."""
    x, y, z, w = quat.T
    yaw = [math.atan2(a, b) for a, b in zip((2.0 * (w * z + x * y)).tolist(), (1.0 - 2.0 * (y * y + z * z)).tolist())]
    c = np.array([math.cos(a) for a in yaw])
    s = np.array([math.sin(a) for a in yaw])
    dx, dy, dz = (target - pos).T
    rel = np.stack([c * dx + s * dy, -s * dx + c * dy, dz], axis=1)
    parts = [pos, vel, quat * np.where(quat[:, 3:] >= 0.0, 1.0, -1.0), rel]
    if tof:
        valid = (status == STATUS_VALID) | (status == STATUS_NEW)
        parts.append(np.where(valid, range_mm / MAX_MM, 0.0).reshape(len(pos), -1))
    return np.clip(np.concatenate(parts, axis=1).astype(np.float32), lo, hi)


@pytest.mark.parametrize("tof", [False, True])
def test_compiled_observation_rows_give_the_numpy_forms_bits(tof):
    rng = np.random.default_rng(3)
    n = 7
    pos, vel = rng.normal(0.0, 2.0, (n, 3)), rng.normal(0.0, 1.5, (n, 3))
    quat = rng.normal(size=(n, 4))
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    target = rng.uniform(-4.0, 4.0, (n, 3))
    dim = STATE_DIM + (384 if tof else 0)
    lo = np.full((n, dim), -3.0, np.float32)  # tight enough that some values clip
    hi = np.full((n, dim), 3.0, np.float32)
    if tof:
        lo[:, STATE_DIM:], hi[:, STATE_DIM:] = 0.0, 1.0
    range_mm = rng.integers(0, 5000, (n, 6, 8, 8)).astype(np.uint16)
    status = rng.choice(np.array([0, 2, 5, 10, 255], np.uint8), (n, 6, 8, 8))
    pos[0, 1] = np.nan  # NaN stays NaN through the clip
    out = np.empty((n, dim), np.float32)
    observation_rows(pos, vel, quat, target, lo, hi, range_mm, status, np.array([STATUS_VALID, STATUS_NEW]), MAX_MM,
                     out)
    ref = numpy_rows(pos, vel, quat, target, lo, hi, range_mm, status, tof)
    assert np.isnan(out[0, 1]) and np.isnan(ref[0, 1])
    np.testing.assert_array_equal(out.view(np.uint32), ref.view(np.uint32))
    assert ((out[:, :STATE_DIM] == 3.0) | (out[:, :STATE_DIM] == -3.0)).any()  # the clip was exercised
