"""The traced runtimes' host-side work of one ToF frame, compiled by numba (`cache=True`): for every env of a batch
in one call, the reliability mask (Eq. 2), the causal imputation and the gated input (Eq. 3) of
estimator.preprocess, the views' validity and, for a model with a geometry token, the range-flow solve's features
(estimator.range_flow.range_flow_features).

These are a few thousand operations on 8x8 grids and 6x6 systems: as nodes of an ONNX graph they cost ONNX
Runtime's per-node dispatch (about 300 of the 540 nodes of the gated TIO-Former's frame graph) more than their
arithmetic, and here they cost one call. The arithmetic is the torch functions' in float64, written out per zone;
the outputs are float32, as the graph takes them (tests/test_preprocess_kernel.py checks them against the torch
forms).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from . import preprocess as pp
from . import range_flow as rf
from .view_geometry import BORESIGHT, GRID, IMAGE_RIGHT, IMAGE_UP, MOUNT_OFFSET_M, NUM_VIEWS, zone_coordinates

_ZONE_A, _ZONE_E = zone_coordinates()  # (8,) per column j, (8,) per row i
_PRIOR_DIAG = np.array([rf._PRIOR_INFO[i][i] for i in range(6)])  # the prior information is diagonal
NUM_FEATURES = rf.NUM_FEATURES


@numba.njit(cache=True, nogil=True, inline="always")
def _reliability(r: float, status: float) -> float:
    """A of Eq. 2 for a range r [m] (float32-rounded, as preprocess.reliability compares it) and a status code."""
    if not (np.float32(pp.RANGE_MIN_M) <= np.float32(r) <= np.float32(pp.RANGE_MAX_M)):
        return 0.0
    if status == pp.STATUS_VALID:
        return 1.0
    if status == pp.STATUS_NEW:
        return pp.WEIGHT_NEW
    return 0.0


@numba.njit(cache=True, nogil=True)
def _impute_view(r: np.ndarray, a: np.ndarray, prev: np.ndarray, has_prev: bool, out: np.ndarray) -> None:
    """out (8, 8) [m]: the filled grid D~_t of one view (estimator.preprocess.impute): a valid zone keeps its range,
    an invalid one takes the mean of its status-0 8-neighbours, else its previous filled value (else, without a
    previous frame, the grid's status-0 mean or 0 m)."""
    g_sum, g_cnt = 0.0, 0.0
    for i in range(GRID):
        for j in range(GRID):
            if a[i, j] == 1.0:
                g_sum += r[i, j]
                g_cnt += 1.0
    g_mean = g_sum / max(g_cnt, 1.0)
    for i in range(GRID):
        for j in range(GRID):
            if a[i, j] > 0.0:
                out[i, j] = r[i, j]
                continue
            s, c = 0.0, 0.0
            for ii in range(max(i - 1, 0), min(i + 2, GRID)):
                for jj in range(max(j - 1, 0), min(j + 2, GRID)):
                    if a[ii, jj] == 1.0:
                        s += r[ii, jj]
                        c += 1.0
            if c > 0.0:
                out[i, j] = s / c
            elif has_prev:
                out[i, j] = prev[i, j]
            else:
                out[i, j] = g_mean


@numba.njit(cache=True, nogil=True, inline="always")
def _gradient(d: np.ndarray, both: np.ndarray, i: int, j: int, di: int, dj: int) -> tuple[float, bool]:
    """estimator.range_flow._gradient at zone (i, j) along the grid step (di, dj): central where both neighbours
    are on the zone's surface, one-sided where one is, 0 where none is; and whether any was."""
    thr = rf.CONTINUITY_M + rf.CONTINUITY_REL * d[i, j]
    fi, fj, bi, bj = i + di, j + dj, i - di, j - dj
    ok_f = fi < GRID and fj < GRID and both[fi, fj] and abs(d[fi, fj] - d[i, j]) < thr
    ok_b = bi >= 0 and bj >= 0 and both[bi, bj] and abs(d[i, j] - d[bi, bj]) < thr
    if ok_f and ok_b:
        return 0.5 * (d[fi, fj] - d[bi, bj]), True
    if ok_f:
        return d[fi, fj] - d[i, j], True
    if ok_b:
        return d[i, j] - d[bi, bj], True
    return 0.0, False


@numba.njit(cache=True, nogil=True)
def _cholesky_solve(h: np.ndarray, g: np.ndarray, out: np.ndarray) -> None:
    """out = h^-1 g for a symmetric positive-definite h (6, 6) (the prior keeps it so), h overwritten by its
    Cholesky factor."""
    n = h.shape[0]
    for j in range(n):
        s = h[j, j]
        for k in range(j):
            s -= h[j, k] * h[j, k]
        h[j, j] = math.sqrt(s)
        for i in range(j + 1, n):
            s = h[i, j]
            for k in range(j):
                s -= h[i, k] * h[j, k]
            h[i, j] = s / h[j, j]
    for i in range(n):
        s = g[i]
        for k in range(i):
            s -= h[i, k] * out[k]
        out[i] = s / h[i, i]
    for i in range(n - 1, -1, -1):
        s = out[i]
        for k in range(i + 1, n):
            s -= h[k, i] * out[k]
        out[i] = s / h[i, i]


@numba.njit(cache=True, nogil=True)
def _weighted_solve(jac: np.ndarray, w: np.ndarray, res: np.ndarray, prior: np.ndarray, h: np.ndarray,
                    g: np.ndarray, out: np.ndarray) -> None:
    """out = (J^T W J + P)^-1 J^T W res over the zones with w > 0."""
    h[:] = 0.0
    g[:] = 0.0
    for z in range(jac.shape[0]):
        if w[z] == 0.0:
            continue
        for p in range(6):
            wp = w[z] * jac[z, p]
            g[p] += wp * res[z]
            for q in range(p + 1):
                h[p, q] += wp * jac[z, q]
    for p in range(6):
        h[p, p] += prior[p]
        for q in range(p):
            h[q, p] = h[p, q]
    _cholesky_solve(h, g, out)


@numba.njit(cache=True, nogil=True)
def _range_flow(prev: np.ndarray, cur: np.ndarray, gate: np.ndarray, axes: np.ndarray, zone_a: np.ndarray,
                zone_e: np.ndarray, prior: np.ndarray, scale_p: float, scale_phi: float, out: np.ndarray) -> None:
    """out (NUM_FEATURES,): estimator.range_flow.range_flow_features of one frame pair: prev, cur (6, 8, 8) [m] the
    filled grids, gate (6, 8, 8) A_{t-1} A_t (zero in a view the model does not use), axes (6, 4, 3) per view its
    boresight b, image right r, image up u and sensor origin [m]."""
    nz = NUM_VIEWS * GRID * GRID
    jac = np.zeros((nz, 6))
    w = np.zeros(nz)
    dd = np.zeros(nz)
    sig = np.ones(nz)
    d = np.empty((GRID, GRID))
    both = np.empty((GRID, GRID), dtype=np.bool_)
    for v in range(NUM_VIEWS):
        used = 0.0
        for i in range(GRID):
            for j in range(GRID):
                both[i, j] = gate[v, i, j] > 0.0
                d[i, j] = 0.5 * (prev[v, i, j] + cur[v, i, j]) if both[i, j] else 1.0
        for i in range(GRID):
            for j in range(GRID):
                z = (v * GRID + i) * GRID + j
                g_a, ok_a = _gradient(d, both, i, j, 0, 1)
                g_e, ok_e = _gradient(d, both, i, j, 1, 0)
                dz = d[i, j]
                d_a, d_e = g_a * rf.FOCAL, -g_e * rf.FOCAL
                change = cur[v, i, j] - prev[v, i, j]
                kb = 1.0 + (zone_a[j] * d_a + zone_e[i] * d_e) / dz
                for c in range(3):
                    k_c = kb * axes[v, 0, c] - (d_a / dz) * axes[v, 1, c] - (d_e / dz) * axes[v, 2, c]
                    jac[z, c] = k_c
                kx, ky, kz = jac[z, 0], jac[z, 1], jac[z, 2]
                px = axes[v, 3, 0] + dz * (axes[v, 0, 0] + zone_a[j] * axes[v, 1, 0] + zone_e[i] * axes[v, 2, 0])
                py = axes[v, 3, 1] + dz * (axes[v, 0, 1] + zone_a[j] * axes[v, 1, 1] + zone_e[i] * axes[v, 2, 1])
                pz = axes[v, 3, 2] + dz * (axes[v, 0, 2] + zone_a[j] * axes[v, 1, 2] + zone_e[i] * axes[v, 2, 2])
                jac[z, 0], jac[z, 1], jac[z, 2] = -kx, -ky, -kz
                jac[z, 3], jac[z, 4], jac[z, 5] = ky * pz - kz * py, kz * px - kx * pz, kx * py - ky * px
                sig[z] = rf.SIGMA_M + rf.SIGMA_REL * dz
                dd[z] = change
                if both[i, j] and ok_a and ok_e and abs(change) < rf.MAX_STEP_M:
                    w[z] = gate[v, i, j] / (sig[z] * sig[z])
                    used += 1.0
        out[12 + v] = used / (GRID * GRID)
    h = np.empty((6, 6))
    g = np.empty(6)
    sol = np.empty(6)
    _weighted_solve(jac, w, dd, prior, h, g, sol)
    wh = np.empty(nz)
    for _ in range(rf.HUBER_PASSES):  # Huber weights of the previous solution's residuals
        for z in range(nz):
            r = dd[z]
            for p in range(6):
                r -= jac[z, p] * sol[p]
            r = abs(r)
            lim = rf.HUBER_K * sig[z]
            wh[z] = w[z] if r <= lim else w[z] * lim / max(r, 1e-9)
        _weighted_solve(jac, wh, dd, prior, h, g, sol)
    ref2 = rf.INFO_REF_M * rf.INFO_REF_M
    for p in range(6):
        info = 0.0
        for z in range(nz):
            info += w[z] * jac[z, p] * jac[z, p]
        out[p] = sol[p] / (scale_p if p < 3 else scale_phi)
        out[6 + p] = math.log1p(info * ref2)


@numba.njit(cache=True, nogil=True)
def frame_inputs(range_mm: np.ndarray, status: np.ndarray, prev_filled: np.ndarray, prev_a: np.ndarray,
                 has_prev: np.ndarray, view_used: np.ndarray, geometry: bool, axes: np.ndarray, zone_a: np.ndarray,
                 zone_e: np.ndarray, prior: np.ndarray, scale_p: float, scale_phi: float, x: np.ndarray,
                 filled: np.ndarray, a_out: np.ndarray, view_valid: np.ndarray, features: np.ndarray) -> None:
    """One frame for every env b of the batch (the arrays' first axis), into the output arrays:
    x[b] (6, 4, 8, 8) Eq. 3's input, filled[b] and a_out[b] (6, 8, 8) the next preprocessing state, view_valid[b]
    (6,) the views with a valid zone and, with `geometry`, features[b] the range-flow features of the pair with the
    gate zeroed in the views where view_used is 0. range_mm, status (B, 6, 8, 8) as measured (a non-finite range
    reads 0 m); prev_filled, prev_a, has_prev the previous frame's state (estimator.preprocess.ImputeState)."""
    r = np.empty((GRID, GRID))
    a = np.empty((GRID, GRID))
    fill = np.empty((GRID, GRID))
    gate = np.empty((NUM_VIEWS, GRID, GRID))
    for b in range(range_mm.shape[0]):
        for v in range(NUM_VIEWS):
            valid = False
            for i in range(GRID):
                for j in range(GRID):
                    mm = range_mm[b, v, i, j]
                    r[i, j] = np.float32(mm) * np.float32(pp.MM_TO_M) if math.isfinite(mm) else 0.0
                    a[i, j] = _reliability(r[i, j], status[b, v, i, j])
                    valid = valid or a[i, j] > 0.0
            view_valid[b, v] = valid
            _impute_view(r, a, prev_filled[b, v], has_prev[b], fill)
            for i in range(GRID):
                for j in range(GRID):
                    g = prev_a[b, v, i, j] * a[i, j]
                    p = prev_filled[b, v, i, j]
                    x[b, v, 0, i, j] = p
                    x[b, v, 1, i, j] = fill[i, j]
                    x[b, v, 2, i, j] = g * (np.float32(fill[i, j]) - p)
                    x[b, v, 3, i, j] = g
                    gate[v, i, j] = g * view_used[v]
                    filled[b, v, i, j] = fill[i, j]
                    a_out[b, v, i, j] = a[i, j]
        if geometry:
            _range_flow(x[b, :, 0].astype(np.float64), x[b, :, 1].astype(np.float64), gate, axes, zone_a, zone_e,
                        prior, scale_p, scale_phi, features[b])


class HostFrame:
    """The host-side work of one frame for `batch_size` envs of `model` (a TIOFormer) in preallocated float32
    arrays that a traced runtime binds as its graph's inputs: ``x``, ``view_valid``, ``features`` (the range-flow
    features, (B, 0) without a geometry token) and the next state ``filled``, ``a``."""

    def __init__(self, model, batch_size: int):
        cfg = model.config
        self.geometry = model.geometry_encoder is not None
        used = np.zeros(NUM_VIEWS)
        used[list(cfg.views)] = 1.0
        self._consts = (used, self.geometry,
                        np.stack([BORESIGHT, IMAGE_RIGHT, IMAGE_UP, MOUNT_OFFSET_M * BORESIGHT], axis=1),
                        _ZONE_A.copy(), _ZONE_E.copy(), _PRIOR_DIAG.copy(), float(cfg.delta_p_scale_m),
                        float(cfg.delta_phi_scale_rad))
        b = batch_size
        self.x = np.zeros((b, NUM_VIEWS, pp.X_CHANNELS, GRID, GRID), np.float32)
        self.filled = np.zeros((b, NUM_VIEWS, GRID, GRID), np.float32)
        self.a = np.zeros((b, NUM_VIEWS, GRID, GRID), np.float32)
        self.view_valid = np.zeros((b, NUM_VIEWS), np.bool_)
        self.features = np.zeros((b, NUM_FEATURES if self.geometry else 0), np.float32)

    def __call__(self, range_mm: np.ndarray, status: np.ndarray, prev_filled: np.ndarray, prev_a: np.ndarray,
                 has_prev: np.ndarray) -> None:
        """Fill the arrays from one frame (range_mm, status float32 (B, 6, 8, 8)) and the previous state."""
        frame_inputs(range_mm, status, prev_filled, prev_a, has_prev, *self._consts, self.x, self.filled, self.a,
                     self.view_valid, self.features)
