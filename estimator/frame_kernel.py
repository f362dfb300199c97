"""The numba runtime's whole frame in one compiled call (`cache=True`): the host part
(estimator.preprocess_kernel.frame_inputs: Eq. 2, the causal imputation, Eq. 3, the range-flow solve), the
network (estimator.network_kernel.network_step_kernel) and the pose update of Eq. 1
(estimator.pose_kernel.advance_poses), for every env of a batch.

The three are the functions the numba runtime's ModelStep and StreamingOdometry call one by one; called from one
compiled function they cost one dispatch instead of three and none of the tensor conversions between them, which
at batch 1 cost about a third as much as the network itself. The numbers are theirs to float32 rounding: compiled
into this function, the network's fast-math sums (estimator.network_kernel.FASTMATH) may be vectorised and
reassociated otherwise (tests/test_streaming.py compares the fused step with the step by parts).
"""

from __future__ import annotations

import numba
import numpy as np

from .network_kernel import network_step_kernel
from .pose_kernel import advance_poses
from .preprocess_kernel import frame_inputs


@numba.njit(cache=True, nogil=True)
def odometry_frame(host_consts, weights, x, filled, a_out, view_valid, features, range_mm, status, prev_filled,
                   prev_a, has_prev, imu, imu_offset, kv_in, n_local, n_fifo, pos, quat, offset64, gyro, frame_dt,
                   delta_p, delta_phi, kv_out, n_local_out, n_fifo_out, dp64, pos_out, quat_out, dphi_out) -> None:
    """One frame of StreamingOdometry on the numba runtime for every env b.

    host_consts: estimator.preprocess_kernel.HostFrame's constants; weights: the network's packed weights
    (buffer, table, config, views, range channels: estimator.network_kernel.NetworkWeights). x, filled, a_out,
    view_valid, features: HostFrame's arrays (written). range_mm, status (B, 6, 8, 8) float32; prev_filled, prev_a,
    has_prev: the preprocessing state; imu (B, 8, 6) float32 finite windows, imu_offset (B, 6) float32; kv_in,
    n_local, n_fifo: the memory (network_step_kernel's). pos (B, 3), quat (B, 4), offset64 (B, 6) float64: the
    pose and the offsets advance_poses reads; gyro: the gyro's attitude increment instead of the model's.
    Writes the model's increments delta_p, delta_phi (B, 3) float32 and dp64 (their float64 values of delta_p),
    the next memory (kv_out, n_local_out, n_fifo_out), the next pose pos_out, quat_out and the attitude increment
    used, dphi_out (B, 3) float64."""
    used, geometry, axes, zone_a, zone_e, prior, pair_p, pair_q, scale_p, scale_phi = host_consts
    frame_inputs(range_mm, status, prev_filled, prev_a, has_prev, used, geometry, axes, zone_a, zone_e, prior,
                 pair_p, pair_q, scale_p, scale_phi, x, filled, a_out, view_valid, features)
    buf, tab, cfg, views, chans = weights
    network_step_kernel(buf, tab, cfg, views, chans, x, imu, imu_offset, has_prev, features, kv_in, n_local, n_fifo,
                        delta_p, delta_phi, kv_out, n_local_out, n_fifo_out)
    dphi64 = np.empty(delta_phi.shape)
    for b in range(delta_p.shape[0]):
        for k in range(3):
            dp64[b, k] = delta_p[b, k]
            dphi64[b, k] = delta_phi[b, k]
    advance_poses(pos, quat, dp64, dphi64, imu, offset64, has_prev, gyro, frame_dt, pos_out, quat_out, dphi_out)
