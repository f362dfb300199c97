"""The envs' observation rows compiled (numba, `cache=True`): the estimated position, velocity and attitude, the
target in the heading frame and, with tof_obs, the valid ranges scaled to [0, 1], each clipped to its slot's
bounds (envs.flights.FlightBatch._observe).

At one or a few envs the numpy form of these rows costs some thirty array calls a frame, more than their
arithmetic. This loop does that float64 arithmetic in the same order (no fast-math) with the C library's atan2,
cos and sin (`math`'s), one row at a time, so a slot's row has the same bits alone and in any batch
(tests/test_observation_kernel.py compares it with the numpy form)."""

from __future__ import annotations

import math

import numba
import numpy as np

STATE_DIM = 13  # est pos (3), est vel (3), est quat (4), target relative to the estimated pose (3)


@numba.njit(cache=True, nogil=True)
def observation_rows(pos: np.ndarray, vel: np.ndarray, quat: np.ndarray, target: np.ndarray, lo: np.ndarray,
                     hi: np.ndarray, range_mm: np.ndarray, status: np.ndarray, valid_codes: np.ndarray,
                     max_mm: float, out: np.ndarray) -> None:
    """Write the observation row of each slot k into out[k] (float32).

    pos, vel (n, 3) [m, m/s], quat (n, 4) xyzw float64: the estimates; target (n, 3) [m]: the task's world point;
    lo, hi (n, obs_dim) float32: each slot's bounds. The row: pos, vel, quat with w >= 0, the target relative to
    pos in the heading frame (R_z(yaw)^T (target - pos)), then, when obs_dim exceeds STATE_DIM, the ranges
    range_mm (n, 6, 8, 8) [mm] over max_mm [mm] (in float64, then rounded to float32) whose status (n, 6, 8, 8) is
    one of valid_codes, else 0."""
    n = pos.shape[0]
    n_tof = out.shape[1] - STATE_DIM
    row = np.empty(STATE_DIM)
    for k in range(n):
        x, y, z, w = quat[k, 0], quat[k, 1], quat[k, 2], quat[k, 3]
        yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
        c, s = math.cos(yaw), math.sin(yaw)
        dx, dy, dz = target[k, 0] - pos[k, 0], target[k, 1] - pos[k, 1], target[k, 2] - pos[k, 2]
        sign = 1.0 if w >= 0.0 else -1.0
        for j in range(3):
            row[j] = pos[k, j]
            row[3 + j] = vel[k, j]
        for j in range(4):
            row[6 + j] = quat[k, j] * sign
        row[10] = c * dx + s * dy
        row[11] = -s * dx + c * dy
        row[12] = dz
        for j in range(STATE_DIM):
            out[k, j] = _clip(np.float32(row[j]), lo[k, j], hi[k, j])
        if n_tof > 0:
            r, st = range_mm[k].ravel(), status[k].ravel()
            for j in range(n_tof):
                v = np.float32(0.0)
                for code in valid_codes:
                    if st[j] == code:
                        v = np.float32(np.float64(r[j]) / max_mm)
                        break
                out[k, STATE_DIM + j] = _clip(v, lo[k, STATE_DIM + j], hi[k, STATE_DIM + j])


@numba.njit(cache=True, nogil=True, inline="always")
def _clip(v, lo, hi):
    """np.clip of one value: NaN stays NaN."""
    if v < lo:
        return lo
    if v > hi:
        return hi
    return v
