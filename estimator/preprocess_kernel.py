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


_PAIRS = [(p, q) for p in range(6) for q in range(p + 1)]  # the 21 entries of a symmetric 6x6 matrix
_PAIR_P = np.array([p for p, _ in _PAIRS])
_PAIR_Q = np.array([q for _, q in _PAIRS])
NUM_PRODUCTS = len(_PAIRS) + 6  # per zone: J_p J_q of the pairs, then J_p dD


@numba.njit(cache=True, nogil=True, fastmath=True)
def _dot(a: np.ndarray, b: np.ndarray, n: int) -> float:
    """sum_z a[z] b[z] over the first n entries (fastmath: vectorised, in any summation order)."""
    s = 0.0
    for z in range(n):
        s += a[z] * b[z]
    return s


@numba.njit(cache=True, nogil=True)
def _weighted_solve(n: int, prod: np.ndarray, w: np.ndarray, prior: np.ndarray, pair_p: np.ndarray,
                    pair_q: np.ndarray, h: np.ndarray, g: np.ndarray, out: np.ndarray) -> None:
    """out = (J^T W J + P)^-1 J^T W dD over the first n zones, from their products prod (NUM_PRODUCTS, >= n)."""
    npair = pair_p.shape[0]
    for k in range(npair):
        v = _dot(prod[k], w, n)
        h[pair_p[k], pair_q[k]] = v
        h[pair_q[k], pair_p[k]] = v
    for p in range(6):
        h[p, p] += prior[p]
        g[p] = _dot(prod[npair + p], w, n)
    _cholesky_solve(h, g, out)


@numba.njit(cache=True, nogil=True)
def _range_flow(x: np.ndarray, gate: np.ndarray, axes: np.ndarray, zone_a: np.ndarray, zone_e: np.ndarray,
                prior: np.ndarray, pair_p: np.ndarray, pair_q: np.ndarray, scale_p: float, scale_phi: float,
                jac: np.ndarray, prod: np.ndarray, w: np.ndarray, dd: np.ndarray, sig: np.ndarray, wh: np.ndarray,
                out: np.ndarray) -> None:
    """out (NUM_FEATURES,): estimator.range_flow.range_flow_features of one frame pair: x (6, 4, 8, 8) the model
    input (channels 0 and 1 the filled grids [m]), gate (6, 8, 8) A_{t-1} A_t (zero in a view the model does not
    use), axes (6, 4, 3) per view its boresight b, image right r, image up u and sensor origin [m]; jac (384, 6),
    prod (NUM_PRODUCTS, 384), w, dd, sig, wh (384,) workspace, the zones in the solve packed at their front."""
    d = np.empty((GRID, GRID))
    both = np.empty((GRID, GRID), dtype=np.bool_)
    n = 0
    for v in range(NUM_VIEWS):
        n_view = n
        for i in range(GRID):
            for j in range(GRID):
                both[i, j] = gate[v, i, j] > 0.0
                d[i, j] = 0.5 * (float(x[v, 0, i, j]) + float(x[v, 1, i, j])) if both[i, j] else 1.0
        for i in range(GRID):
            for j in range(GRID):
                if not both[i, j]:
                    continue
                change = float(x[v, 1, i, j]) - float(x[v, 0, i, j])
                if not abs(change) < rf.MAX_STEP_M:
                    continue
                g_a, ok_a = _gradient(d, both, i, j, 0, 1)
                g_e, ok_e = _gradient(d, both, i, j, 1, 0)
                if not (ok_a and ok_e):
                    continue
                dz = d[i, j]
                d_a, d_e = g_a * rf.FOCAL, -g_e * rf.FOCAL
                kb = 1.0 + (zone_a[j] * d_a + zone_e[i] * d_e) / dz
                aj, ei = zone_a[j], zone_e[i]
                ka, ke = d_a / dz, d_e / dz
                kx = kb * axes[v, 0, 0] - ka * axes[v, 1, 0] - ke * axes[v, 2, 0]
                ky = kb * axes[v, 0, 1] - ka * axes[v, 1, 1] - ke * axes[v, 2, 1]
                kz = kb * axes[v, 0, 2] - ka * axes[v, 1, 2] - ke * axes[v, 2, 2]
                px = axes[v, 3, 0] + dz * (axes[v, 0, 0] + aj * axes[v, 1, 0] + ei * axes[v, 2, 0])
                py = axes[v, 3, 1] + dz * (axes[v, 0, 1] + aj * axes[v, 1, 1] + ei * axes[v, 2, 1])
                pz = axes[v, 3, 2] + dz * (axes[v, 0, 2] + aj * axes[v, 1, 2] + ei * axes[v, 2, 2])
                jac[n, 0], jac[n, 1], jac[n, 2] = -kx, -ky, -kz
                jac[n, 3], jac[n, 4], jac[n, 5] = ky * pz - kz * py, kz * px - kx * pz, kx * py - ky * px
                sig[n] = rf.SIGMA_M + rf.SIGMA_REL * dz
                w[n] = gate[v, i, j] / (sig[n] * sig[n])
                dd[n] = change
                for k in range(pair_p.shape[0]):
                    prod[k, n] = jac[n, pair_p[k]] * jac[n, pair_q[k]]
                for p in range(6):
                    prod[pair_p.shape[0] + p, n] = jac[n, p] * change
                n += 1
        out[12 + v] = (n - n_view) / (GRID * GRID)
    h = np.empty((6, 6))
    g = np.empty(6)
    sol = np.empty(6)
    _weighted_solve(n, prod, w, prior, pair_p, pair_q, h, g, sol)
    for _ in range(rf.HUBER_PASSES):  # Huber weights of the previous solution's residuals
        for z in range(n):
            r = dd[z]
            for p in range(6):
                r -= jac[z, p] * sol[p]
            r = abs(r)
            lim = rf.HUBER_K * sig[z]
            wh[z] = w[z] if r <= lim else w[z] * lim / max(r, 1e-9)
        _weighted_solve(n, prod, wh, prior, pair_p, pair_q, h, g, sol)
    ref2 = rf.INFO_REF_M * rf.INFO_REF_M
    for p in range(6):
        out[p] = sol[p] / (scale_p if p < 3 else scale_phi)
        out[6 + p] = math.log1p(_dot(prod[p * (p + 3) // 2], w, n) * ref2)  # the pair (p, p)


@numba.njit(cache=True, nogil=True)
def frame_inputs(range_mm: np.ndarray, status: np.ndarray, prev_filled: np.ndarray, prev_a: np.ndarray,
                 has_prev: np.ndarray, view_used: np.ndarray, geometry: bool, axes: np.ndarray, zone_a: np.ndarray,
                 zone_e: np.ndarray, prior: np.ndarray, pair_p: np.ndarray, pair_q: np.ndarray, scale_p: float,
                 scale_phi: float, x: np.ndarray,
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
    nz = NUM_VIEWS * GRID * GRID
    jac = np.empty((nz, 6))
    prod = np.empty((NUM_PRODUCTS, nz))
    w, dd, sig, wh = np.empty(nz), np.empty(nz), np.empty(nz), np.empty(nz)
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
            _range_flow(x[b], gate, axes, zone_a, zone_e, prior, pair_p, pair_q, scale_p, scale_phi, jac, prod, w, dd,
                        sig, wh, features[b])


class HostFrame:
    """The host-side work of one frame for `batch_size` envs of `model` (a TIOFormer) in preallocated float32
    arrays that a traced runtime binds as its graph's inputs: ``x``, ``view_valid``, ``features`` (the range-flow
    features, (B, 0) without a geometry token) and the next state ``filled``, ``a``; ``consts``: frame_inputs's
    constants of the model, in its argument order."""

    def __init__(self, model, batch_size: int):
        cfg = model.config
        self.geometry = model.geometry_encoder is not None
        used = np.zeros(NUM_VIEWS)
        used[list(cfg.views)] = 1.0
        self.consts = (used, self.geometry,
                        np.stack([BORESIGHT, IMAGE_RIGHT, IMAGE_UP, MOUNT_OFFSET_M * BORESIGHT], axis=1),
                        _ZONE_A.copy(), _ZONE_E.copy(), _PRIOR_DIAG.copy(), _PAIR_P, _PAIR_Q, float(cfg.delta_p_scale_m),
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
        frame_inputs(range_mm, status, prev_filled, prev_a, has_prev, *self.consts, self.x, self.filled, self.a,
                     self.view_valid, self.features)
