"""Rotations, the one home of tio-gym's rotation math: quaternions and matrices in numpy, the SO(3) maps in torch.

Quaternions are (x, y, z, w) everywhere (docs/design.md section 3); R is R_WB, body to world. Every function is
batched over leading axes.

- numpy, float64: quaternion <-> matrix, the Hamilton product and conjugate (also as the 4x4 matrices of left
  and right multiplication), rotation vector <-> quaternion (the SO(3) exponential and logarithm on
  quaternions), slerp, the rotation angle of a matrix;
- torch, differentiable (the losses, the training metrics, strapdown): the skew matrix [v]_x and the exponential
  and logarithm maps between rotation vectors and matrices. torch is imported inside these functions, so the
  numpy half, which the envs call on every physics step, loads without it.

The envs' own helpers (yaw and tilt, and the Python-float rotations of the per-step loops) are envs.rotations.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import torch

# ----------------------------------------------------------------------------------------------
# numpy


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices R_WB (..., 3, 3) float64 from (x, y, z, w) quaternions (..., 4), normalised first (a
    quaternion read from a file or chained over a flight is unit only to its rounding)."""
    q = np.asarray(q, dtype=np.float64)
    x, y, z, w = np.moveaxis(q, -1, 0)
    s = 2.0 / np.maximum(x * x + y * y + z * z + w * w, 1e-24)  # 2 / |q|^2: exactly 2 for a unit quaternion
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    r = np.stack(
        [
            1 - s * (yy + zz), s * (xy - wz), s * (xz + wy),
            s * (xy + wz), 1 - s * (xx + zz), s * (yz - wx),
            s * (xz - wy), s * (yz + wx), 1 - s * (xx + yy),
        ],
        axis=-1,
    )
    return r.reshape(q.shape[:-1] + (3, 3))


def matrix_to_quat(r: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4) float64, (x, y, z, w) with w >= 0, from rotation matrices (..., 3, 3)."""
    r = np.asarray(r, dtype=np.float64)
    m = r.reshape(-1, 3, 3)
    tr = np.trace(m, axis1=1, axis2=2)
    # Shepperd's method: pick the largest of w, x, y, z to divide by, for numerical stability.
    cand = np.stack([tr, m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], axis=1)
    k = np.argmax(cand, axis=1)
    q = np.empty((m.shape[0], 4))
    s = np.sqrt(np.maximum(1.0 + 2.0 * cand[np.arange(len(k)), k] - tr, 1e-12)) * 2.0
    i0 = k == 0
    q[i0] = np.stack([(m[i0, 2, 1] - m[i0, 1, 2]), (m[i0, 0, 2] - m[i0, 2, 0]),
                      (m[i0, 1, 0] - m[i0, 0, 1]), 0.25 * s[i0] ** 2], axis=1) / s[i0, None]
    i1 = k == 1
    q[i1] = np.stack([0.25 * s[i1] ** 2, (m[i1, 0, 1] + m[i1, 1, 0]), (m[i1, 0, 2] + m[i1, 2, 0]),
                      (m[i1, 2, 1] - m[i1, 1, 2])], axis=1) / s[i1, None]
    i2 = k == 2
    q[i2] = np.stack([(m[i2, 0, 1] + m[i2, 1, 0]), 0.25 * s[i2] ** 2, (m[i2, 1, 2] + m[i2, 2, 1]),
                      (m[i2, 0, 2] - m[i2, 2, 0])], axis=1) / s[i2, None]
    i3 = k == 3
    q[i3] = np.stack([(m[i3, 0, 2] + m[i3, 2, 0]), (m[i3, 1, 2] + m[i3, 2, 1]), 0.25 * s[i3] ** 2,
                      (m[i3, 1, 0] - m[i3, 0, 1])], axis=1) / s[i3, None]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q *= np.where(q[:, 3:4] < 0, -1.0, 1.0)
    return q.reshape(r.shape[:-2] + (4,))


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b of (x, y, z, w) quaternions, broadcast over leading axes."""
    ax, ay, az, aw = np.moveaxis(np.asarray(a, dtype=np.float64), -1, 0)
    bx, by, bz, bw = np.moveaxis(np.asarray(b, dtype=np.float64), -1, 0)
    return np.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        axis=-1,
    )


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    """Inverse of a unit (x, y, z, w) quaternion."""
    q = np.asarray(q, dtype=np.float64)
    return np.concatenate([-q[..., :3], q[..., 3:]], axis=-1)


def vector_norm(x: np.ndarray, keepdims: bool = False) -> np.ndarray:
    """Euclidean norm of real vectors x (..., n) over the last axis: np.linalg.norm(x, axis=-1)'s operations for a
    real array (sqrt of the reduced squares, the same bits) without its argument handling, which costs more than
    the arithmetic on the few vectors of a streaming step."""
    return np.sqrt(np.add.reduce(x * x, axis=-1, keepdims=keepdims))


def rotvec_to_quat(v: np.ndarray) -> np.ndarray:
    """Quaternion (x, y, z, w) of the rotation vector v (..., 3) [rad] (SO(3) exponential map)."""
    v = np.asarray(v, dtype=np.float64)
    angle = vector_norm(v, keepdims=True)
    half = 0.5 * angle
    # sin(a/2)/a -> 1/2 as a -> 0 (Taylor), avoiding 0/0.
    k = np.where(angle > 1e-8, np.sin(half) / np.maximum(angle, 1e-12), 0.5 - angle**2 / 48.0)
    return np.concatenate([v * k, np.cos(half)], axis=-1)


def quat_to_rotvec(q: np.ndarray) -> np.ndarray:
    """Rotation vector (..., 3) [rad] of unit quaternions (..., 4) (SO(3) logarithm, angle in [0, pi])."""
    q = np.asarray(q, dtype=np.float64)
    q = np.where(q[..., 3:] < 0, -q, q)
    v, w = q[..., :3], q[..., 3]
    n = vector_norm(v)
    with np.errstate(divide="ignore", invalid="ignore"):  # the branch not taken may divide by zero
        k = np.where(n > 1e-12, 2.0 * np.arctan2(n, w) / n, 2.0 / w)
    return v * k[..., None]


# xyzw Hamilton products as 4x4 matrices: a * b = quat_left(a) @ b = quat_right(b) @ a. A whole product is one
# fancy index and one multiply, and chains of them are matmuls, so the few quaternions of a streaming step
# (estimator.pose.integrate_step, estimator.streaming.gyro_delta_phi) cost a fraction of per-component products.
_QUAT_IDX = np.array([[3, 2, 1, 0], [2, 3, 0, 1], [1, 0, 3, 2], [0, 1, 2, 3]])
_QUAT_LEFT_SIGN = np.array([[1.0, -1.0, 1.0, 1.0], [1.0, 1.0, -1.0, 1.0], [-1.0, 1.0, 1.0, 1.0], [-1.0, -1.0, -1.0, 1.0]])
_QUAT_RIGHT_SIGN = np.array([[1.0, 1.0, -1.0, 1.0], [-1.0, 1.0, 1.0, 1.0], [1.0, -1.0, 1.0, 1.0], [-1.0, -1.0, -1.0, 1.0]])


def quat_left(a: np.ndarray) -> np.ndarray:
    """(..., 4, 4) matrices L(a) with a * b = L(a) @ b for xyzw quaternions a (..., 4)."""
    return np.asarray(a, dtype=np.float64)[..., _QUAT_IDX] * _QUAT_LEFT_SIGN


def quat_right(b: np.ndarray) -> np.ndarray:
    """(..., 4, 4) matrices R(b) with a * b = R(b) @ a for xyzw quaternions b (..., 4)."""
    return np.asarray(b, dtype=np.float64)[..., _QUAT_IDX] * _QUAT_RIGHT_SIGN


def quat_slerp(q0: np.ndarray, q1: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Spherical linear interpolation from unit quaternions q0 to q1 (..., 4), (x, y, z, w), at fractions
    s (...,) in [0, 1], along the shorter arc: q0 exp(s log(q0^-1 q1))."""
    q0 = np.asarray(q0, dtype=np.float64)
    rel = quat_multiply(quat_conjugate(q0), q1)
    step = quat_to_rotvec(rel) * np.asarray(s, dtype=np.float64)[..., None]
    return quat_multiply(q0, rotvec_to_quat(step))


def rotation_angle(r: np.ndarray) -> np.ndarray:
    """Rotation angle ||log(R)|| [rad] of (..., 3, 3) matrices, accurate for small angles (atan2 of the sine and
    cosine parts, where acos of the trace loses half the digits)."""
    w = np.stack([r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]], -1)
    tr = r[..., 0, 0] + r[..., 1, 1] + r[..., 2, 2]
    return np.arctan2(0.5 * np.linalg.norm(w, axis=-1), 0.5 * (tr - 1.0))


# ----------------------------------------------------------------------------------------------
# torch

_EPS = 1e-6


def hat(v: torch.Tensor) -> torch.Tensor:
    """Skew-symmetric matrices [v]_x (..., 3, 3) with [v]_x b = v x b."""
    import torch

    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=-1).reshape(v.shape[:-1] + (3, 3))


def exp_map(phi: torch.Tensor) -> torch.Tensor:
    """Rotation matrices exp([phi]_x) (..., 3, 3) from rotation vectors phi (..., 3) [rad] (Rodrigues)."""
    import torch

    theta2 = (phi * phi).sum(-1, keepdim=True).unsqueeze(-1)
    theta = torch.sqrt(theta2.clamp_min(_EPS**2))
    small = theta2 < 1e-8
    # Taylor expansions below the threshold keep the gradient finite at phi = 0.
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / theta2.clamp_min(1e-12))
    k = hat(phi)
    eye = torch.eye(3, dtype=phi.dtype, device=phi.device).expand(k.shape)
    return eye + a * k + b * (k @ k)


def log_map(r: torch.Tensor) -> torch.Tensor:
    """Rotation vectors (..., 3) [rad] of rotation matrices (..., 3, 3), angle in [0, pi]."""
    import torch

    tr = r[..., 0, 0] + r[..., 1, 1] + r[..., 2, 2]
    cos = ((tr - 1.0) * 0.5).clamp(-1.0 + 1e-7, 1.0 - 1e-7)
    theta = torch.acos(cos)
    w = torch.stack([r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]], -1)
    sin = torch.sin(theta)
    small = theta < 1e-3
    k = torch.where(small, 0.5 + theta**2 / 12.0, theta / (2.0 * sin.clamp_min(1e-12)))
    phi = w * k.unsqueeze(-1)
    # Near pi the antisymmetric part vanishes; recover the axis from the symmetric part instead.
    near_pi = theta > 3.1
    if bool(near_pi.any()):
        diag = torch.stack([r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]], -1)
        axis = torch.sqrt(((diag - cos.unsqueeze(-1)) / (1.0 - cos.unsqueeze(-1))).clamp_min(0.0))
        sign = torch.sign(w)
        sign = torch.where(sign == 0, torch.ones_like(sign), sign)
        phi = torch.where(near_pi.unsqueeze(-1), axis * sign * theta.unsqueeze(-1), phi)
    return phi
