"""The streaming estimator's host-side pose update, compiled by numba (`cache=True`): for every env of a batch in
one call, the gyro's attitude increment (estimator.streaming.gyro_delta_phi) and one frame of Eq. 1
(estimator.pose.integrate_step), in place of the ~60 numpy calls of those two on a few vectors, whose per-call
overhead costs more than the arithmetic.

The arithmetic is theirs in float64 with the quaternion products written out instead of as 4x4 matrix products,
so the results agree with the numpy forms to float64 rounding (a few 1e-16; tests/test_pose_kernel.py).
"""

from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True, nogil=True, inline="always")
def _exp(vx: float, vy: float, vz: float) -> tuple[float, float, float, float]:
    """xyzw quaternion of the rotation vector v [rad] (estimator.rotations.rotvec_to_quat)."""
    angle = math.sqrt(vx * vx + vy * vy + vz * vz)
    half = 0.5 * angle
    k = math.sin(half) / max(angle, 1e-12) if angle > 1e-8 else 0.5 - angle * angle / 48.0
    return vx * k, vy * k, vz * k, math.cos(half)


@numba.njit(cache=True, nogil=True, inline="always")
def _mul(ax: float, ay: float, az: float, aw: float, bx: float, by: float, bz: float, bw: float
         ) -> tuple[float, float, float, float]:
    """The Hamilton product a * b of xyzw quaternions."""
    return (aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz)


@numba.njit(cache=True, nogil=True)
def gyro_increment(imu: np.ndarray, offset: np.ndarray, frame_dt: float, out: np.ndarray) -> None:
    """out (3,) [rad]: the attitude increment of one IMU window imu (S, 6) less the offsets offset (6,) (gyro
    columns), estimator.streaming.gyro_delta_phi: the product over the S-1 sub-intervals of length h of
    Exp(h (w_k + w_{k+1}) / 2 + h^2 (w_k x w_{k+1}) / 12), in time order, and its logarithm."""
    s = imu.shape[0]
    h = frame_dt / (s - 1)
    c = h * h / 12.0
    qx, qy, qz, qw = 0.0, 0.0, 0.0, 1.0
    ax, ay, az = imu[0, 0] - offset[0], imu[0, 1] - offset[1], imu[0, 2] - offset[2]
    for k in range(1, s):
        bx, by, bz = imu[k, 0] - offset[0], imu[k, 1] - offset[1], imu[k, 2] - offset[2]
        ex, ey, ez, ew = _exp(0.5 * (ax + bx) * h + (ay * bz - az * by) * c,
                              0.5 * (ay + by) * h + (az * bx - ax * bz) * c,
                              0.5 * (az + bz) * h + (ax * by - ay * bx) * c)
        qx, qy, qz, qw = _mul(qx, qy, qz, qw, ex, ey, ez, ew)
        ax, ay, az = bx, by, bz
    if qw < 0.0:
        qx, qy, qz, qw = -qx, -qy, -qz, -qw
    n = math.sqrt(qx * qx + qy * qy + qz * qz)
    k = 2.0 * math.atan2(n, qw) / n if n > 1e-12 else 2.0 / qw
    out[0], out[1], out[2] = qx * k, qy * k, qz * k


@numba.njit(cache=True, nogil=True)
def advance_poses(pos: np.ndarray, quat: np.ndarray, dp: np.ndarray, dphi: np.ndarray, imu: np.ndarray,
                  offset: np.ndarray, has_prev: np.ndarray, gyro: bool, frame_dt: float, pos_out: np.ndarray,
                  quat_out: np.ndarray, dphi_out: np.ndarray) -> None:
    """One frame for every env b: the attitude increment dphi_out[b] [rad] (with `gyro`, the increment of the IMU
    window imu[b] (S, 6) less offset[b] (6,), zero where has_prev[b] is False; else the model's dphi[b]), then
    Eq. 1 from the pose pos[b] [m], quat[b] (xyzw, normalised here) with the body increments dp[b] [m] and
    dphi_out[b]: pos_out[b] = pos[b] + R(quat[b]) dp[b], quat_out[b] = quat[b] * Exp(dphi_out[b]), unit, w >= 0
    (estimator.pose.integrate_step)."""
    for b in range(pos.shape[0]):
        if not gyro:
            dphi_out[b, 0], dphi_out[b, 1], dphi_out[b, 2] = dphi[b, 0], dphi[b, 1], dphi[b, 2]
        elif has_prev[b]:
            gyro_increment(imu[b], offset[b], frame_dt, dphi_out[b])
        else:
            dphi_out[b, 0], dphi_out[b, 1], dphi_out[b, 2] = 0.0, 0.0, 0.0
        norm = math.sqrt(quat[b, 0] ** 2 + quat[b, 1] ** 2 + quat[b, 2] ** 2 + quat[b, 3] ** 2)
        x, y, z, w = quat[b, 0] / norm, quat[b, 1] / norm, quat[b, 2] / norm, quat[b, 3] / norm
        px, py, pz = dp[b, 0], dp[b, 1], dp[b, 2]
        pos_out[b, 0] = pos[b, 0] + ((1.0 - 2.0 * (y * y + z * z)) * px + 2.0 * (x * y - z * w) * py
                                     + 2.0 * (x * z + y * w) * pz)
        pos_out[b, 1] = pos[b, 1] + (2.0 * (x * y + z * w) * px + (1.0 - 2.0 * (x * x + z * z)) * py
                                     + 2.0 * (y * z - x * w) * pz)
        pos_out[b, 2] = pos[b, 2] + (2.0 * (x * z - y * w) * px + 2.0 * (y * z + x * w) * py
                                     + (1.0 - 2.0 * (x * x + y * y)) * pz)
        ex, ey, ez, ew = _exp(dphi_out[b, 0], dphi_out[b, 1], dphi_out[b, 2])
        qx, qy, qz, qw = _mul(x, y, z, w, ex, ey, ez, ew)
        n = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
        sign = -1.0 if qw < 0.0 else 1.0
        quat_out[b, 0], quat_out[b, 1], quat_out[b, 2], quat_out[b, 3] = (sign * qx / n, sign * qy / n,
                                                                          sign * qz / n, sign * qw / n)
