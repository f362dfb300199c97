"""The scenes' free-space tests compiled (numba, `cache=True`): points and straight segments against the room's
interior and its axis-aligned boxes, each inflated by a margin (envs.scene.Scene.is_free / segment_free).

A task's start samples a few thousand candidate points and tests a few dozen legs against every box of the scene;
in whole-array numpy form that is dozens of array calls and (points x boxes x 3) temporaries per test, which made a
flight's start cost about as much as 25 frames. These loops make the same float64 comparisons and slab arithmetic,
and stop at the first box that decides."""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def points_free(points: np.ndarray, bounds_lo: np.ndarray, bounds_hi: np.ndarray, box_lo: np.ndarray,
                box_hi: np.ndarray, margin: float, out: np.ndarray) -> None:
    """out[i] = point i (n, 3) [m] lies strictly inside the interior (bounds_lo, bounds_hi (3,)) shrunk by margin
    [m] and outside every box (box_lo, box_hi (m, 3)) inflated by margin."""
    in_lo, in_hi = bounds_lo + margin, bounds_hi - margin
    lo, hi = box_lo - margin, box_hi + margin
    for i in range(points.shape[0]):
        x, y, z = points[i, 0], points[i, 1], points[i, 2]
        free = in_lo[0] < x < in_hi[0] and in_lo[1] < y < in_hi[1] and in_lo[2] < z < in_hi[2]
        if free:
            for k in range(lo.shape[0]):
                if lo[k, 0] < x < hi[k, 0] and lo[k, 1] < y < hi[k, 1] and lo[k, 2] < z < hi[k, 2]:
                    free = False
                    break
        out[i] = free


@numba.njit(cache=True, nogil=True)
def segment_hits_a_box(a: np.ndarray, b: np.ndarray, box_lo: np.ndarray, box_hi: np.ndarray, margin: float) -> bool:
    """Whether the segment a -> b (3,) [m] passes through the inside of any box (box_lo, box_hi (m, 3)) inflated by
    margin [m]: the slab test, entering at the largest per-axis entry (at least 0) and leaving at the smallest
    per-axis exit (at most 1); an axis along which the segment does not move is inside the slab for all t or for
    none."""
    lo, hi = box_lo - margin, box_hi + margin
    for k in range(lo.shape[0]):
        t_enter, t_leave = -np.inf, np.inf
        for j in range(3):
            d = b[j] - a[j]
            if d == 0.0:
                inside = lo[k, j] < a[j] < hi[k, j]
                t_lo, t_hi = (-np.inf, np.inf) if inside else (np.inf, -np.inf)
            else:
                inv = 1.0 / d
                t0, t1 = (lo[k, j] - a[j]) * inv, (hi[k, j] - a[j]) * inv
                t_lo, t_hi = min(t0, t1), max(t0, t1)
            t_enter, t_leave = max(t_enter, t_lo), min(t_leave, t_hi)
        if max(t_enter, 0.0) < min(t_leave, 1.0):
            return True
    return False
