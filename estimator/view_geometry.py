"""The six ToF views' geometry as the estimator sees it (docs/design.md section 4), numpy only: boresight b and
image up u per view in the body frame (FLU), r = b x u, the square field of view and the sensors' mounting offset.
envs/tof.py models the sensors from the same table; tests/test_tof_icp.py checks that the two agree."""

from __future__ import annotations

import math

import numpy as np

NUM_VIEWS = 6
GRID = 8
VIEW_NAMES = ("front", "right", "back", "down", "left", "up")
BORESIGHT = np.array([[1, 0, 0], [0, -1, 0], [-1, 0, 0], [0, 0, -1], [0, 1, 0], [0, 0, 1]], dtype=np.float64)
IMAGE_UP = np.array([[0, 0, 1], [0, 0, 1], [0, 0, 1], [1, 0, 0], [0, 0, 1], [1, 0, 0]], dtype=np.float64)
IMAGE_RIGHT = np.cross(BORESIGHT, IMAGE_UP)
VIEW_AXES_T = np.swapaxes(np.stack([BORESIGHT, IMAGE_RIGHT, IMAGE_UP], axis=1), 1, 2)  # (6, 3, 3): x @ it = (b, r, u)
FOV_DEG = 45.0  # deg, square FoV of each array (ST DS13754: 45 x 45 deg; docs/design.md section 4)
MOUNT_OFFSET_M = 0.02  # m, sensor origin along its boresight from the body origin (docs/design.md section 4)


def focal(fov_deg: float = FOV_DEG) -> float:
    """fx = fy = 4 / tan(FoV / 2) [zones per unit normalised image coordinate]."""
    return (GRID / 2) / math.tan(math.radians(fov_deg) / 2.0)


def zone_coordinates(fov_deg: float = FOV_DEG) -> tuple[np.ndarray, np.ndarray]:
    """Normalised image coordinates of the zone centres: a (8,) along image right per column j, e (8,) along image
    up per row i (cx = cy = 3.5); zone (i, j)'s centre ray is b + a_j r + e_i u."""
    c = (GRID - 1) / 2.0
    idx = np.arange(GRID, dtype=np.float64)
    f = focal(fov_deg)
    return (idx - c) / f, (c - idx) / f
