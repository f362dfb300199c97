"""The envs' rotations: the heading and tilt of a flight, and the Python-float rotations of the per-step loops.

Quaternions are (x, y, z, w) (docs/design.md section 3). The general rotation math, in numpy and in torch
(quaternions and matrices, products, exponential and logarithm maps, slerp), is estimator.rotations; this module
holds what only the simulation, its controllers and policies use.
"""

from __future__ import annotations

import math

import numpy as np


def yaw_to_quat(yaw: np.ndarray) -> np.ndarray:
    """Quaternion (x, y, z, w) of a rotation by yaw [rad] about world z."""
    yaw = np.asarray(yaw, dtype=np.float64)
    z = np.zeros_like(yaw)
    return np.stack([z, z, np.sin(0.5 * yaw), np.cos(0.5 * yaw)], axis=-1)


def quat_to_yaw(q: np.ndarray) -> np.ndarray:
    """Yaw angle [rad] (ZYX Euler convention) of (x, y, z, w) quaternions."""
    x, y, z, w = np.moveaxis(np.asarray(q, dtype=np.float64), -1, 0)
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def quat_to_yaw_floats(q: tuple[float, float, float, float] | list[float]) -> float:
    """quat_to_yaw of one (x, y, z, w) quaternion given as Python floats: its arithmetic in floats (IEEE, the same
    bits) and numpy's arctan2, without the array calls around them."""
    x, y, z, w = q
    return float(np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))


def quat_to_tilt(q: np.ndarray) -> np.ndarray:
    """Tilt angle [rad] between body z and world z of (x, y, z, w) quaternions (acos of R_WB[2, 2])."""
    x, y, z, w = np.moveaxis(np.asarray(q, dtype=np.float64), -1, 0)
    zz = 1.0 - 2.0 * (x * x + y * y) / (x * x + y * y + z * z + w * w)
    return np.arccos(np.clip(zz, -1.0, 1.0))


def rotate_to_body(q: tuple[float, float, float, float] | list[float],
                   v: tuple[float, float, float] | list[float]) -> tuple[float, float, float]:
    """R^T v for one quaternion (x, y, z, w) and one vector, given as Python floats (tuples or lists).

    The per-physics-step paths call this hundreds of times per simulated second, where numpy's
    per-call overhead on 3-vectors costs more than the arithmetic.
    """
    x, y, z, s = q
    vx, vy, vz = v
    return (
        (1 - 2 * (y * y + z * z)) * vx + 2 * (x * y + s * z) * vy + 2 * (x * z - s * y) * vz,
        2 * (x * y - s * z) * vx + (1 - 2 * (x * x + z * z)) * vy + 2 * (y * z + s * x) * vz,
        2 * (x * z + s * y) * vx + 2 * (y * z - s * x) * vy + (1 - 2 * (x * x + y * y)) * vz,
    )


def rotate_to_world(q: tuple[float, float, float, float] | list[float],
                    v: tuple[float, float, float] | list[float]) -> list[float]:
    """R v for one quaternion (x, y, z, w) and one body vector, in Python floats: v + 2 w (q x v) + 2 q x (q x v).

    The counterpart of rotate_to_body for the onboard loop's 200 Hz path."""
    x, y, z, w = q
    vx, vy, vz = v
    tx, ty, tz = 2.0 * (y * vz - z * vy), 2.0 * (z * vx - x * vz), 2.0 * (x * vy - y * vx)
    return [vx + w * tx + y * tz - z * ty, vy + w * ty + z * tx - x * tz, vz + w * tz + x * ty - y * tx]


def matrix_to_rotvec(e: tuple) -> tuple[float, float, float]:
    """Rotation vector [rad] (angle in [0, pi]) of one rotation matrix e (3x3 nested tuples of Python floats).

    estimator.rotations.quat_to_rotvec(matrix_to_quat(e)) in Python floats, for the rate loop's attitude error."""
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = e
    return matrix_to_rotvec9(m00, m01, m02, m10, m11, m12, m20, m21, m22)


def matrix_to_rotvec9(m00: float, m01: float, m02: float, m10: float, m11: float, m12: float, m20: float,
                      m21: float, m22: float) -> tuple[float, float, float]:
    """matrix_to_rotvec of the matrix given element by element (row-major): Shepperd's quaternion extraction,
    then the logarithm. Plain scalar code, so envs.flight_core compiles this very function."""
    tr = m00 + m11 + m22
    if tr >= max(m00, m11, m22):
        s = 2.0 * math.sqrt(max(1.0 + tr, 1e-12))
        w, x, y, z = 0.25 * s, (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s
    elif m00 >= m11 and m00 >= m22:
        s = 2.0 * math.sqrt(max(1.0 + m00 - m11 - m22, 1e-12))
        w, x, y, z = (m21 - m12) / s, 0.25 * s, (m01 + m10) / s, (m02 + m20) / s
    elif m11 >= m22:
        s = 2.0 * math.sqrt(max(1.0 - m00 + m11 - m22, 1e-12))
        w, x, y, z = (m02 - m20) / s, (m01 + m10) / s, 0.25 * s, (m12 + m21) / s
    else:
        s = 2.0 * math.sqrt(max(1.0 - m00 - m11 + m22, 1e-12))
        w, x, y, z = (m10 - m01) / s, (m02 + m20) / s, (m12 + m21) / s, 0.25 * s
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    v = math.sqrt(x * x + y * y + z * z)
    k = 2.0 * math.atan2(v, w) / v if v > 1e-9 else 2.0 / max(w, 1e-12)
    return x * k, y * k, z * k
