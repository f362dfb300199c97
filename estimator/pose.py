"""Eq. 1 of the paper, the pose integration: poses from the body-frame increments a model predicts.

    p_t = p_{t-1} + R_{t-1} delta_p_t,    R_t = R_{t-1} Exp(delta_phi_t)

in torch (:func:`integrate_torch`, differentiable: the losses' multi-horizon terms and the training loop's
validation ATE) and in numpy float64 (:func:`integrate`, the same computation: open-loop evaluation), and one
frame at a time on quaternions (:func:`integrate_step`, the streaming estimator's and the ONNX parity check's
per-step form: a few 4x4 matmuls, where a call of :func:`integrate` goes through torch). The increments are those
of estimator.data.relative_motion, its inverse.
"""

from __future__ import annotations

import numpy as np
import torch

from estimator.rotations import exp_map, quat_left, quat_right, quat_to_matrix, rotvec_to_quat, vector_norm


def integrate_torch(
    delta_p: torch.Tensor, delta_phi: torch.Tensor, p0: torch.Tensor, r0: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. (1): R_t = R_{t-1} exp([dphi_t]x), p_t = p_{t-1} + R_{t-1} dp_t, from the pose (p0, R0).

    Args:
        delta_p, delta_phi: (..., T, 3) body-frame increments [m], [rad].
        p0: (..., 3) initial position [m]; r0: (..., 3, 3) initial R_WB.

    Returns:
        pos (..., T+1, 3) and rot (..., T+1, 3, 3), the initial pose first. Differentiable.
    """
    d_r = exp_map(delta_phi)
    rots = [r0]
    for t in range(delta_phi.shape[-2]):
        rots.append(rots[-1] @ d_r[..., t, :, :])
    rot = torch.stack(rots, dim=-3)
    steps = (rot[..., :-1, :, :] @ delta_p.unsqueeze(-1)).squeeze(-1)
    pos = torch.cat([p0.unsqueeze(-2), p0.unsqueeze(-2) + torch.cumsum(steps, dim=-2)], dim=-2)
    return pos, rot


def integrate(
    delta_p: np.ndarray, delta_phi: np.ndarray, p0: np.ndarray, r0: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Eq. (1) in float64 numpy; shapes as :func:`integrate_torch` (r0 may also be a (..., 4) xyzw quaternion)."""
    r0 = np.asarray(r0, dtype=np.float64)
    r0_t = torch.from_numpy(quat_to_matrix(r0) if r0.shape[-1] == 4 else r0)
    pos, rot = integrate_torch(
        torch.as_tensor(np.asarray(delta_p, dtype=np.float64)),
        torch.as_tensor(np.asarray(delta_phi, dtype=np.float64)),
        torch.as_tensor(np.asarray(p0, dtype=np.float64)),
        r0_t,
    )
    return pos.numpy(), rot.numpy()


_QUAT_CONJ = np.array([-1.0, -1.0, -1.0, 1.0])


def integrate_step(
    pos: np.ndarray, quat: np.ndarray, dp: np.ndarray, dphi: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """One frame of Eq. (1) in float64: p_t = p_{t-1} + R_{t-1} dp, q_t = q_{t-1} * Exp(dphi).

    Args:
        pos: (..., 3) position p_{t-1} [m]; quat: (..., 4) xyzw attitude q_{t-1} (normalised here).
        dp, dphi: (..., 3) body-frame increments [m], [rad].

    Returns:
        pos (..., 3) and the unit quaternion (..., 4), w >= 0, of the pose after the frame.
    """
    unit = quat / vector_norm(quat, keepdims=True)
    left = quat_left(unit)
    rot = (left @ quat_right(unit * _QUAT_CONJ))[..., :3, :3]  # R_{t-1}: v -> q v q*
    pos = pos + (rot @ dp[..., None])[..., 0]
    q = (left @ rotvec_to_quat(dphi)[..., None])[..., 0]
    q = q / vector_norm(q, keepdims=True)
    return pos, np.where(q[..., 3:] < 0, -q, q)
