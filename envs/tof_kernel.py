"""The ToF arrays' per-frame arithmetic around the ray cast, compiled by numba (`cache=True`): the zones' world rays
from the views' poses (`view_rays`), and the per-zone measurement after the cast (`measure_zones`), one loop over
the 384 zones of a frame in place of the ~40 numpy calls of envs.tof.ToFArray._measure on arrays of 384 values,
whose per-call overhead costs more than the arithmetic.

It covers the zone-centre case (ToFConfig.subrays = 1), with the hard detection threshold or the soft one
(detection_softness > 0); `ToFArray` keeps its numpy path for sub-rays. Every value is formed by the same IEEE
operations in the same order as that path (numba compiles without fast-math, so no product is fused into an FMA,
and ``np.rint`` rounds half to even in both), so both give the same bits (tests/test_tof.py compares them). The soft
detection's probability comes from libm's log and tanh, within an ulp of numpy's, so a uniform draw decides a zone
as numpy's does except at a tie within 1e-16. The random draws and the reductions stay in numpy, in the caller.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numba
import numpy as np

if TYPE_CHECKING:
    from envs.tof import ToFConfig

# measure_zones's `params`, in order.
PARAMS = ("cos_cone", "threshold", "noise", "noise_floor_mm", "noise_rel", "ambient_gain", "reflectance_noise",
          "noise_max_factor", "white", "min_mm", "max_mm", "low_ratio", "softness")


def measure_params(config: ToFConfig, cos_cone: float, white: float) -> np.ndarray:
    """measure_zones's `params` (PARAMS) of a ToF configuration: cos of the specular cone, the white target's
    reflectivity; ambient_gain is 1 + ambient, the flags 0 or 1, softness detection_softness (0: the hard
    threshold)."""
    values = {"cos_cone": cos_cone, "threshold": config.threshold, "noise": config.noise,
              "noise_floor_mm": config.noise_floor_mm, "noise_rel": config.noise_rel,
              "ambient_gain": 1.0 + config.ambient, "reflectance_noise": config.reflectance_noise,
              "noise_max_factor": config.noise_max_factor, "white": white, "min_mm": config.min_mm,
              "max_mm": config.max_mm, "low_ratio": config.low_confidence_ratio,
              "softness": config.detection_softness}
    return np.array([float(values[k]) for k in PARAMS])


@numba.njit(cache=True, nogil=True)
def view_rays(pos: np.ndarray, quat: np.ndarray, origin_b: np.ndarray, dirs_b: np.ndarray, start: np.ndarray,
              dirs: np.ndarray) -> None:
    """The world rays of every view v's zones from its body pose pos (6, 3) [m] and quat (6, 4) (x, y, z, w,
    normalised here as estimator.rotations.quat_to_matrix normalises it, with its operations): the view's start
    pos_v + R_v origin_b[v] and directions R_v dirs_b[v] (6, R, 3) body frame, written to start and dirs (6 R, 3),
    view-major."""
    n_rays = dirs_b.shape[1]
    for v in range(dirs_b.shape[0]):
        x, y, z, w = quat[v, 0], quat[v, 1], quat[v, 2], quat[v, 3]
        s = 2.0 / max(x * x + y * y + z * z + w * w, 1e-24)
        xx, yy, zz = x * x, y * y, z * z
        xy, xz, yz = x * y, x * z, y * z
        wx, wy, wz = w * x, w * y, w * z
        r00, r01, r02 = 1 - s * (yy + zz), s * (xy - wz), s * (xz + wy)
        r10, r11, r12 = s * (xy + wz), 1 - s * (xx + zz), s * (yz - wx)
        r20, r21, r22 = s * (xz - wy), s * (yz + wx), 1 - s * (xx + yy)
        b0, b1, b2 = origin_b[v, 0], origin_b[v, 1], origin_b[v, 2]
        o0 = pos[v, 0] + (r00 * b0 + r01 * b1 + r02 * b2)
        o1 = pos[v, 1] + (r10 * b0 + r11 * b1 + r12 * b2)
        o2 = pos[v, 2] + (r20 * b0 + r21 * b1 + r22 * b2)
        for k in range(n_rays):
            row = v * n_rays + k
            d0, d1, d2 = dirs_b[v, k, 0], dirs_b[v, k, 1], dirs_b[v, k, 2]
            start[row, 0], start[row, 1], start[row, 2] = o0, o1, o2
            dirs[row, 0] = r00 * d0 + r01 * d1 + r02 * d2
            dirs[row, 1] = r10 * d0 + r11 * d1 + r12 * d2
            dirs[row, 2] = r20 * d0 + r21 * d1 + r22 * d2


@numba.njit(cache=True, nogil=True)
def abs_cos(normal: np.ndarray, dirs: np.ndarray, out: np.ndarray) -> None:
    """|normal . dir| of each ray (N,): the cosine of its incidence on the face it hit (0 on a miss)."""
    for i in range(normal.shape[0]):
        out[i] = abs(normal[i, 0] * dirs[i, 0] + normal[i, 1] * dirs[i, 1] + normal[i, 2] * dirs[i, 2])


@numba.njit(cache=True, nogil=True)
def measure_zones(dist: np.ndarray, uid: np.ndarray, cos_inc: np.ndarray, refl_by_body: np.ndarray,
                  specular_by_body: np.ndarray, cos_b: np.ndarray, params: np.ndarray, bias_mm: np.ndarray,
                  view_terms: np.ndarray, draws: np.ndarray, uniforms: np.ndarray, prev_valid: np.ndarray,
                  ratio: np.ndarray, range_mm: np.ndarray, status: np.ndarray, valid_out: np.ndarray) -> None:
    """One frame's zones (N = 384, view-major as the rays): from the cast's radial distance dist [m], hit uid
    (-1: none) and |cos(incidence)| cos_inc, write the signal / threshold ratio (float64), range_mm (uint16),
    status (uint8) and validity valid_out (bool) of each zone; prev_valid (bool): the previous frame's validity.
    cos_b (2, N): each zone's ray and centre ray cosine to the boresight; params: measure_params; bias_mm (N,)
    [mm]; view_terms (2, 6): each view's range scale and warm-up drift at this frame time [mm]; draws (N,): the
    frame's standard normal draws, read only with noise; uniforms (N,): its uniform draws on [0, 1), read only with
    the soft detection, P(detect) = 1 / (1 + ratio^(-1/softness)) (envs.tof). Statuses: 0 valid, 10 newly valid,
    4 low confidence, 255 none (envs.tof)."""
    cos_cone, threshold, noise, noise_floor_mm = params[0], params[1], params[2] != 0.0, params[3]
    noise_rel, ambient_gain, reflectance_noise, noise_max_factor = params[4], params[5], params[6] != 0.0, params[7]
    white, min_mm, max_mm, low_ratio, softness = params[8], params[9], params[10], params[11], params[12]
    n_known = refl_by_body.shape[0]
    per_view = dist.shape[0] // 6
    for i in range(dist.shape[0]):
        u = uid[i]
        signal = 0.0
        if u >= 0 and u < n_known:
            d = max(dist[i], 1e-3)
            signal = refl_by_body[u] * cos_inc[i] / (d * d)
            if specular_by_body[u] and cos_inc[i] < cos_cone:
                signal = 0.0
        r = signal / threshold
        ratio[i] = r
        depth = dist[i] * cos_b[0, i]
        depth_mm = depth * 1e3
        if noise:
            v = i // per_view
            sigma = max(noise_floor_mm, noise_rel * depth_mm) * ambient_gain
            if reflectance_noise:
                radial = depth / cos_b[1, i]
                rel = signal * (radial * radial) / white
                sigma = sigma * min(noise_max_factor, 1.0 / np.sqrt(max(rel, 1e-12)))
            systematic = bias_mm[i] + view_terms[0, v] * depth_mm + view_terms[1, v]
            depth_mm = depth_mm + systematic + sigma * draws[i]
        meas = np.rint(depth_mm)
        in_window = meas >= min_mm and meas <= max_mm
        if softness > 0.0:
            detected = uniforms[i] < 0.5 * (1.0 + np.tanh(0.5 * (np.log(r) / softness)))
        else:
            detected = r >= 1.0
        valid = in_window and detected
        if valid:
            status[i] = 0 if prev_valid[i] else 10
            range_mm[i] = np.uint16(meas)
        elif in_window and r >= low_ratio:
            status[i] = 4
            range_mm[i] = np.uint16(meas)
        else:
            status[i] = 255
            range_mm[i] = 0
        valid_out[i] = valid
