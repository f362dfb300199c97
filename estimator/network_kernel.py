"""The streaming step's learned part (estimator.step.network_step) as one compiled function, numba (`cache=True`):
the model's IMU calibration and input normalisation, the view encoder f_D and its embeddings (Eq. 4), the
cross-view Transformer, the IMU encoder f_I, the IMU-guided fusion (Eq. 5), the geometry token and gate
(TIOFormerConfig.geometry), the Streaming Causal Transformer's step over the Local KV cache and Chunk-FIFO
(estimator.memory, Eq. 6-7), the head and the state guard, for every env of a batch in one call.

The step is about 12 MFLOP per env and frame (8 in f_D's convolutions), which ONNX Runtime spreads over a few
hundred graph nodes whose dispatch costs more than their arithmetic at batch 1. Here the weights are packed once
(`NetworkWeights`) into one contiguous float32 buffer, the convolutions are im2col products, and a frame costs one
call. Activations are row-major (rows = env x view x pixel, columns = channels); each weight is stored as the
matrix that layout multiplies: a Linear's W^T (in, out), a convolution's (kernel tap x in channel, out channel).
A product of many rows is np.dot on contiguous float32 matrices (numba calls BLAS sgemm, run on one thread by
`NetworkKernel`), one of a few rows a vectorised loop (BLAS_MIN_ROWS).

The arithmetic is the torch modules' in float32 (LayerNorm statistics and softmax in float64, GELU's erf a float32
rational approximation within 5e-7); tests/test_network_kernel.py checks the runtime built on it
(estimator.runtimes.NumbaStep) against the eager step.
Configurations: fusion "cross_attention" with inputs "tof_imu" and an attention memory (kv{C}_fifo{S}[_avg],
fifo_avg, kv{W}, none), with any range_input, imu_calibration, view_values, geometry, views and view_transformer;
`NetworkWeights` raises ValueError naming any other feature.
"""

from __future__ import annotations

import functools
import math

import numba
import numpy as np
import torch

from .model import GATE_PRIOR_POINTS, TIOFormer
from .range_flow import NUM_FEATURES
from .view_geometry import GRID

# Every kernel: cached on disk, without the GIL, and numpy's float semantics (a division by zero gives inf or nan
# for the state guard to catch, instead of Python's ZeroDivisionError check, which also keeps loops from vectorising).
_jit = functools.partial(numba.njit, cache=True, nogil=True, error_model="numpy")
LN_EPS = 1e-5  # torch.nn.LayerNorm's default, every LayerNorm of the model

# Matrices of the packed buffer, by index into NetworkWeights.table (rows: offset, rows, columns).
(CONV1_W, CONV1_B, CONV2_W, CONV2_B, CONV3_W, CONV3_B, VIEW_OUT_W, VIEW_OUT_B, VIEW_LN_G, VIEW_LN_B, VIEW_EMBED,
 RANGE_GAIN, VT_LN1_G, VT_LN1_B, VT_QKV_W, VT_QKV_B, VT_PROJ_W, VT_PROJ_B, VT_LN2_G, VT_LN2_B, VT_FF1_W, VT_FF1_B,
 VT_FF2_W, VT_FF2_B, IMU_MEAN, IMU_SCALE, IMU1_W, IMU1_B, IMU2_W, IMU2_B, IMU3_W, IMU3_B, IMU_OUT_W, IMU_OUT_B,
 IMU_LN_G, IMU_LN_B, FUSE_Q_W, FUSE_Q_B, FUSE_K_W, FUSE_K_B, FUSE_V_W, FUSE_V_B, FUSE_O_W, FUSE_O_B, FUSE_LN_G,
 FUSE_LN_B, GEO1_W, GEO1_B, GEO2_W, GEO2_B, GEO_SCALE, GATE1_W, GATE1_B, GATE2_W, GATE2_B, HEAD1_W, HEAD1_B,
 HEAD2_W, HEAD2_B, OUT_SCALE, TEMPORAL_LN_G, TEMPORAL_LN_B) = range(62)
NUM_FIXED = 62
# Per temporal layer l, at NUM_FIXED + l * NUM_LAYER + k.
(L_LN1_G, L_LN1_B, L_QKV_W, L_QKV_B, L_PROJ_W, L_PROJ_B, L_SLOT_BIAS, L_PHI_LN_G, L_PHI_LN_B, L_PHI1_W, L_PHI1_B,
 L_PHI2_W, L_PHI2_B, L_LN2_G, L_LN2_B, L_FF1_W, L_FF1_B, L_FF2_W, L_FF2_B) = range(19)
NUM_LAYER = 19

# NetworkWeights.config entries.
(C_VIEWS, C_RANGE_CHANNELS, C_LOCAL, C_CHUNK, C_FIFO, C_PROJECT, C_LAYERS, C_VIEW_HEADS, C_FUSION_HEADS,
 C_TEMPORAL_HEADS, C_PER_VIEW, C_GEOMETRY, C_VIEW_TR, C_CALIBRATE, C_D_MODEL) = range(15)
GEOMETRY_CODES = {"none": 0, "range_flow": 1, "range_flow_gated": 2}


def _np(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().to(torch.float32).numpy()


def _linear(m: torch.nn.Linear) -> tuple[np.ndarray, np.ndarray]:
    """(W^T (in, out), b (1, out)) of a Linear."""
    return _np(m.weight).T, _np(m.bias)[None]


def _conv(m: torch.nn.Module) -> tuple[np.ndarray, np.ndarray]:
    """(W (taps x in, out), b (1, out)) of a Conv2d (out, in, 3, 3) or Conv1d (out, in, 3), rows tap-major as
    _im2col2d and _im2col1d order their columns."""
    w = _np(m.weight)
    w = w.transpose(2, 3, 1, 0) if w.ndim == 4 else w.transpose(2, 1, 0)
    return w.reshape(-1, w.shape[-1]), _np(m.bias)[None]


def _ln(m: torch.nn.LayerNorm) -> tuple[np.ndarray, np.ndarray]:
    return _np(m.weight)[None], _np(m.bias)[None]


def unsupported_feature(model: TIOFormer) -> str | None:
    """The configuration field (and value) of `model` this kernel does not compute, or None when it computes the model."""
    cfg = model.config
    if cfg.fusion != "cross_attention":
        return f"TIOFormerConfig.fusion={cfg.fusion!r} (supported: 'cross_attention')"
    if cfg.inputs != "tof_imu":
        return f"TIOFormerConfig.inputs={cfg.inputs!r} (supported: 'tof_imu')"
    if cfg.memory_spec.kind != "attention":
        return f"TIOFormerConfig.memory={cfg.memory!r} (supported: the attention memories, not 'gru')"
    return None


class NetworkWeights:
    """The weights of a float32 TIOFormer packed for `network_step_kernel`: ``buffer`` (n,) float32 every matrix
    one after another, ``table`` (matrices, 3) int64 each one's offset, rows and columns (module constants name
    them), ``config`` the integer hyper-parameters (C_* constants), ``views`` and ``range_channels`` int64 the views
    and input channels the model reads. ValueError naming a configuration feature the kernel does not compute."""

    def __init__(self, model: TIOFormer):
        why = unsupported_feature(model)
        if why is not None:
            raise ValueError(f"the numba network kernel does not support {why}; runtime='onnx' runs every model")
        cfg, spec = model.config, model.config.memory_spec
        d, v = cfg.d_model, len(cfg.views)
        m: dict[int, np.ndarray] = {}
        enc = model.view_encoder
        (m[CONV1_W], m[CONV1_B]), (m[CONV2_W], m[CONV2_B]), (m[CONV3_W], m[CONV3_B]) = (
            _conv(enc.net[k]) for k in (0, 2, 4))
        m[VIEW_OUT_W], m[VIEW_OUT_B] = _linear(enc.out[0])
        m[VIEW_LN_G], m[VIEW_LN_B] = _ln(enc.out[1])
        m[VIEW_EMBED] = _np(model.view_embed)
        m[RANGE_GAIN] = _np(model.range_gain).reshape(1, -1)
        if model.view_tr is not None:
            tr = model.view_tr
            m[VT_LN1_G], m[VT_LN1_B] = _ln(tr.ln1)
            m[VT_QKV_W], m[VT_QKV_B] = _linear(tr.attn.qkv)
            m[VT_PROJ_W], m[VT_PROJ_B] = _linear(tr.attn.proj)
            m[VT_LN2_G], m[VT_LN2_B] = _ln(tr.ln2)
            m[VT_FF1_W], m[VT_FF1_B] = _linear(tr.ff[0])
            m[VT_FF2_W], m[VT_FF2_B] = _linear(tr.ff[3])
        m[IMU_MEAN], m[IMU_SCALE] = _np(model.imu_mean)[None], _np(model.imu_scale)[None]
        ienc = model.imu_encoder
        (m[IMU1_W], m[IMU1_B]), (m[IMU2_W], m[IMU2_B]), (m[IMU3_W], m[IMU3_B]) = (_conv(ienc.net[k]) for k in (0, 2, 4))
        w_out, m[IMU_OUT_B] = _np(ienc.out[0].weight), _np(ienc.out[0].bias)[None]
        c3 = cfg.imu_channels[2]
        # f_I flattens its (channels, 2) output channel-major; the kernel's rows are (sample, channel).
        m[IMU_OUT_W] = w_out.reshape(d, c3, 2).transpose(2, 1, 0).reshape(2 * c3, d)
        m[IMU_LN_G], m[IMU_LN_B] = _ln(ienc.out[1])
        fu = model.fusion
        m[FUSE_Q_W], m[FUSE_Q_B] = _linear(fu.w_q)
        m[FUSE_K_W], m[FUSE_K_B] = _linear(fu.w_k)
        if cfg.view_values == "shared":
            m[FUSE_V_W], m[FUSE_V_B] = _linear(fu.w_v)
        else:  # per view v, rows v d .. (v + 1) d: W_V^(v)^T (einsum "nvd,ved->nve" in Fusion.forward)
            m[FUSE_V_W] = _np(fu.w_v_views).transpose(0, 2, 1).reshape(v * d, d)
            m[FUSE_V_B] = _np(fu.b_v_views)
        m[FUSE_O_W], m[FUSE_O_B] = _linear(fu.w_o)
        m[FUSE_LN_G], m[FUSE_LN_B] = _ln(fu.ln)
        if model.geometry_encoder is not None:
            geo = model.geometry_encoder
            m[GEO1_W], m[GEO1_B] = _linear(geo.net[0])
            m[GEO2_W], m[GEO2_B] = _linear(geo.net[2])
            m[GEO_SCALE] = np.array([[geo.scales[0]]], np.float32)
        if model.gate is not None:
            m[GATE1_W], m[GATE1_B] = _linear(model.gate[0])
            m[GATE2_W], m[GATE2_B] = _linear(model.gate[2])
        m[HEAD1_W], m[HEAD1_B] = _linear(model.head[0])
        m[HEAD2_W], m[HEAD2_B] = _linear(model.head[2])
        m[OUT_SCALE] = _np(model.out_scale)[None]
        tem = model.temporal
        m[TEMPORAL_LN_G], m[TEMPORAL_LN_B] = _ln(tem.ln_f)
        for i, blk in enumerate(tem.blocks):
            k = NUM_FIXED + i * NUM_LAYER
            a = blk.attn
            m[k + L_LN1_G], m[k + L_LN1_B] = _ln(blk.ln1)
            m[k + L_QKV_W], m[k + L_QKV_B] = _linear(a.qkv)
            m[k + L_PROJ_W], m[k + L_PROJ_B] = _linear(a.proj)
            m[k + L_SLOT_BIAS] = _np(a.slot_bias)
            if a.phi_m is not None:
                m[k + L_PHI_LN_G], m[k + L_PHI_LN_B] = _ln(a.phi_m[0])
                m[k + L_PHI1_W], m[k + L_PHI1_B] = _linear(a.phi_m[1])
                m[k + L_PHI2_W], m[k + L_PHI2_B] = _linear(a.phi_m[3])
            m[k + L_LN2_G], m[k + L_LN2_B] = _ln(blk.ln2)
            m[k + L_FF1_W], m[k + L_FF1_B] = _linear(blk.ff[0])
            m[k + L_FF2_W], m[k + L_FF2_B] = _linear(blk.ff[3])
        n = NUM_FIXED + cfg.temporal_layers * NUM_LAYER
        self.table = np.zeros((n, 3), np.int64)
        parts, offset = [], 0
        for k in range(n):
            a = np.ascontiguousarray(m.get(k, np.zeros((0, 0), np.float32)), dtype=np.float32)
            self.table[k] = offset, a.shape[0], a.shape[1]
            parts.append(a.reshape(-1))
            offset += a.size
        self.buffer = np.concatenate(parts)
        self.range_channels = model.range_channels.cpu().numpy().astype(np.int64)
        self.config = np.array([v, self.range_channels.size, spec.local_capacity, spec.chunk_size,
                                spec.fifo_capacity, int(spec.fifo_capacity > 0 and spec.project),
                                cfg.temporal_layers, cfg.view_heads, cfg.fusion_heads, cfg.temporal_heads,
                                int(cfg.view_values == "per_view"), GEOMETRY_CODES[cfg.geometry],
                                int(model.view_tr is not None), int(cfg.imu_calibration == "at_rest"), d], np.int64)
        self.views = np.array(cfg.views, np.int64)


# --- building blocks -------------------------------------------------------------------------------------------

@_jit(inline="always")
def _mat(buf: np.ndarray, tab: np.ndarray, k: int) -> np.ndarray:
    """Matrix k of the packed buffer, a contiguous (rows, columns) view."""
    o, r, c = tab[k, 0], tab[k, 1], tab[k, 2]
    return buf[o:o + r * c].reshape((r, c))


@_jit(inline="always")
def _vec(buf: np.ndarray, tab: np.ndarray, k: int) -> np.ndarray:
    """Matrix k of the packed buffer as a flat view (a bias, a LayerNorm's gain)."""
    o = tab[k, 0]
    return buf[o:o + tab[k, 1] * tab[k, 2]]


# Below this many rows a product runs as the loop of _rows_dot: OpenBLAS's sgemm packs the weight matrix on every
# call, which costs more than the product itself at a few rows (a (6, 128) x (128, 384) product: 46 us in sgemm,
# 13 us in the loop, measured on the 2-core AMD EPYC the project runs on); at 48 rows the two are even, beyond
# sgemm is faster.
BLAS_MIN_ROWS = 48
# LLVM may reassociate and fuse the float32 sums (vectorised); no `nnan`/`ninf`, so a non-finite value still
# reaches the state guard.
FASTMATH = {"contract", "reassoc", "nsz", "arcp", "afn"}


@_jit(fastmath=FASTMATH)
def _rows_dot(x: np.ndarray, w: np.ndarray) -> np.ndarray:
    """x (n, in) @ w (in, out) for a few rows: two rows and four input columns at a time over the contiguous out
    axis, so that each weight row is read once per row pair."""
    n, k_in = x.shape
    m = w.shape[1]
    y = np.zeros((n, m), np.float32)
    for i in range(0, n - 1, 2):
        o, r, a, b = y[i], y[i + 1], x[i], x[i + 1]
        k = 0
        while k + 4 <= k_in:
            w0, w1, w2, w3 = w[k], w[k + 1], w[k + 2], w[k + 3]
            a0, a1, a2, a3 = a[k], a[k + 1], a[k + 2], a[k + 3]
            b0, b1, b2, b3 = b[k], b[k + 1], b[k + 2], b[k + 3]
            for j in range(m):
                p0, p1, p2, p3 = w0[j], w1[j], w2[j], w3[j]
                o[j] += a0 * p0 + a1 * p1 + a2 * p2 + a3 * p3
                r[j] += b0 * p0 + b1 * p1 + b2 * p2 + b3 * p3
            k += 4
        for k in range(k, k_in):
            wk, ak, bk = w[k], a[k], b[k]
            for j in range(m):
                o[j] += ak * wk[j]
                r[j] += bk * wk[j]
    if n % 2:
        o, a = y[n - 1], x[n - 1]
        k = 0
        while k + 4 <= k_in:
            w0, w1, w2, w3 = w[k], w[k + 1], w[k + 2], w[k + 3]
            a0, a1, a2, a3 = a[k], a[k + 1], a[k + 2], a[k + 3]
            for j in range(m):
                o[j] += a0 * w0[j] + a1 * w1[j] + a2 * w2[j] + a3 * w3[j]
            k += 4
        for k in range(k, k_in):
            wk, ak = w[k], a[k]
            for j in range(m):
                o[j] += ak * wk[j]
    return y


@_jit
def _dot(x: np.ndarray, w: np.ndarray) -> np.ndarray:
    """x (n, in) @ w (in, out), contiguous float32: BLAS sgemm from BLAS_MIN_ROWS rows, else _rows_dot."""
    return np.dot(x, w) if x.shape[0] >= BLAS_MIN_ROWS else _rows_dot(x, w)


@_jit
def _affine(x: np.ndarray, w: np.ndarray, b: np.ndarray) -> np.ndarray:
    """x (n, in) @ W^T (in, out) + b: a Linear (or an im2col convolution) on the rows of x."""
    y = _dot(x, w)
    for i in range(y.shape[0]):
        for j in range(y.shape[1]):
            y[i, j] += b[j]
    return y


# Eigen's float32 rational approximation of erf on [-4, 4] (generic_fast_erf_float; erf(4) rounds to 1 in float32),
# within 5e-7 of erf: no exp, so the GELU loop vectorises. torch's own vectorised GELU approximates erf as well.
# Odd numerator t P(t^2) and even denominator Q(t^2), coefficients from the highest power down.
_ERF_P = (-2.72614225801306e-10, 2.77068142495902e-08, -2.10102402082508e-06, -5.69250639462346e-05,
          -7.34990630326855e-04, -2.95459980854025e-03, -1.60960333262415e-02)
_ERF_Q = (-1.45660718464996e-05, -2.13374055278905e-04, -1.68282697438203e-03, -7.37332916720468e-03,
          -1.42647390514189e-02)
_P0, _P1, _P2, _P3, _P4, _P5, _P6 = (np.float32(c) for c in _ERF_P)
_Q0, _Q1, _Q2, _Q3, _Q4 = (np.float32(c) for c in _ERF_Q)


@_jit(fastmath=FASTMATH)
def _gelu(x: np.ndarray) -> None:
    """torch.nn.GELU (the erf form) in place on a contiguous array."""
    v = x.reshape(x.size)
    for i in range(v.size):
        u = v[i]
        t = min(max(u * np.float32(0.70710678), np.float32(-4.0)), np.float32(4.0))
        t2 = t * t
        p = (((((_P0 * t2 + _P1) * t2 + _P2) * t2 + _P3) * t2 + _P4) * t2 + _P5) * t2 + _P6
        q = (((_Q0 * t2 + _Q1) * t2 + _Q2) * t2 + _Q3) * t2 + _Q4
        v[i] = np.float32(0.5) * u * (np.float32(1.0) + t * p / q)


@_jit
def _layer_norm(x: np.ndarray, g: np.ndarray, b: np.ndarray) -> np.ndarray:
    """torch.nn.LayerNorm over the last axis of x (n, d): a new array."""
    n, d = x.shape
    y = np.empty_like(x)
    for i in range(n):
        s = 0.0
        for j in range(d):
            s += x[i, j]
        mean = s / d
        s = 0.0
        for j in range(d):
            e = x[i, j] - mean
            s += e * e
        inv = 1.0 / math.sqrt(s / d + LN_EPS)
        for j in range(d):
            y[i, j] = (x[i, j] - mean) * inv * g[j] + b[j]
    return y


@_jit
def _taps3x3(h: int, w: int, stride: int) -> np.ndarray:
    """The taps of a 3x3 convolution with zero padding 1 over a map (h, w) that fall inside it: rows (output
    position oi wo + oj, tap ki 3 + kj, input position ii w + jj), by output position, then tap."""
    ho, wo = (h - 1) // stride + 1, (w - 1) // stride + 1
    taps = np.empty((ho * wo * 9, 3), np.int64)
    k = 0
    for oi in range(ho):
        for oj in range(wo):
            for ki in range(3):
                ii = oi * stride + ki - 1
                for kj in range(3):
                    jj = oj * stride + kj - 1
                    if 0 <= ii < h and 0 <= jj < w:
                        taps[k, 0], taps[k, 1], taps[k, 2] = oi * wo + oj, ki * 3 + kj, ii * w + jj
                        k += 1
    return taps[:k]


@_jit
def _im2col2d(inp: np.ndarray, n: int, h: int, w: int, stride: int) -> np.ndarray:
    """Columns of a 3x3 convolution with zero padding 1 over n maps (h, w): inp (n h w, channels) rows (map, i, j)
    -> (n ho wo, 9 channels), columns (tap i, tap j, channel)."""
    c = inp.shape[1]
    n_out = ((h - 1) // stride + 1) * ((w - 1) // stride + 1)
    out = np.zeros((n * n_out, 9 * c), np.float32)
    taps = _taps3x3(h, w, stride)
    for g in range(n):
        for k in range(taps.shape[0]):
            r, base, src = g * n_out + taps[k, 0], taps[k, 1] * c, g * h * w + taps[k, 2]
            for ch in range(c):
                out[r, base + ch] = inp[src, ch]
    return out


@_jit(fastmath=FASTMATH)
def _conv3x3_taps(inp: np.ndarray, n: int, h: int, w: int, stride: int, wm: np.ndarray, b: np.ndarray) -> np.ndarray:
    """A 3x3 convolution with zero padding 1 over n maps (h, w) as a sum over each output position's taps inside
    the map (_taps3x3): inp (n h w, c) rows (map, i, j) -> (n ho wo, out) + b, without the padding's zero columns
    of _im2col2d (on a 4x4 map at stride 2, 11 of its 36 taps) and reading each weight row once per output position
    and tap for all n maps. wm: (9 c, out) rows (tap i, tap j, channel), as _conv packs them. Below BLAS_MIN_ROWS
    output rows it takes about 0.8x the time of _im2col2d and _rows_dot (f_D's last layer at batch 1: 24 rows); from
    there sgemm on the columns is faster."""
    c, m = inp.shape[1], wm.shape[1]
    n_out = ((h - 1) // stride + 1) * ((w - 1) // stride + 1)
    y = np.empty((n * n_out, m), np.float32)
    for r in range(y.shape[0]):
        y[r] = b
    taps = _taps3x3(h, w, stride)
    for k in range(taps.shape[0]):
        pos, base, q = taps[k, 0], taps[k, 1] * c, taps[k, 2]
        ch = 0
        while ch + 4 <= c:
            w0, w1, w2, w3 = wm[base + ch], wm[base + ch + 1], wm[base + ch + 2], wm[base + ch + 3]
            for g in range(n):
                src = inp[g * h * w + q]
                a0, a1, a2, a3 = src[ch], src[ch + 1], src[ch + 2], src[ch + 3]
                o = y[g * n_out + pos]
                for j in range(m):
                    o[j] += a0 * w0[j] + a1 * w1[j] + a2 * w2[j] + a3 * w3[j]
            ch += 4
        for ch in range(ch, c):
            wk = wm[base + ch]
            for g in range(n):
                a = inp[g * h * w + q, ch]
                o = y[g * n_out + pos]
                for j in range(m):
                    o[j] += a * wk[j]
    return y


@_jit
def _im2col1d(inp: np.ndarray, n: int, length: int, stride: int) -> np.ndarray:
    """Columns of a width-3 1-D convolution with zero padding 1 over n sequences: inp (n length, channels)
    -> (n lo, 3 channels), columns (tap, channel)."""
    c = inp.shape[1]
    lo = (length - 1) // stride + 1
    out = np.zeros((n * lo, 3 * c), np.float32)
    for g in range(n):
        for o in range(lo):
            for k in range(3):
                t = o * stride + k - 1
                if 0 <= t < length:
                    for ch in range(c):
                        out[g * lo + o, k * c + ch] = inp[g * length + t, ch]
    return out


@_jit
def _conv_gelu(col: np.ndarray, buf: np.ndarray, tab: np.ndarray, k: int) -> np.ndarray:
    y = _affine(col, _mat(buf, tab, k), _vec(buf, tab, k + 1))
    _gelu(y)
    return y


@_jit
def _mlp(x: np.ndarray, buf: np.ndarray, tab: np.ndarray, k1: int, k2: int) -> np.ndarray:
    """Linear k1, GELU, Linear k2 (biases at k + 1): FeedForward, phi_m's layers, the head, the gate."""
    hid = _affine(x, _mat(buf, tab, k1), _vec(buf, tab, k1 + 1))
    _gelu(hid)
    return _affine(hid, _mat(buf, tab, k2), _vec(buf, tab, k2 + 1))


@_jit
def _softmax(s: np.ndarray, n: int) -> None:
    """In place over the first n entries of s (float64)."""
    top = s[0]
    for j in range(1, n):
        top = max(top, s[j])
    tot = 0.0
    for j in range(n):
        s[j] = math.exp(s[j] - top)
        tot += s[j]
    for j in range(n):
        s[j] /= tot


# --- the parts of the step -------------------------------------------------------------------------------------

@_jit(fastmath=FASTMATH)
def _view_tokens(buf, tab, cfg, views, chans, x):
    """f = Tr_view(f_D(X) + e_view) (Eq. 4): (B V, d) view tokens, rows (env, view)."""
    nb, v, cin, d = x.shape[0], cfg[C_VIEWS], cfg[C_RANGE_CHANNELS], cfg[C_D_MODEL]
    gain = _vec(buf, tab, RANGE_GAIN)
    inp = np.empty((nb * v * GRID * GRID, cin), np.float32)
    for b in range(nb):
        for k in range(v):
            for i in range(GRID):
                for j in range(GRID):
                    r = ((b * v + k) * GRID + i) * GRID + j
                    for c in range(cin):
                        inp[r, c] = x[b, views[k], chans[c], i, j] * gain[c]
    n = nb * v
    h1 = _conv_gelu(_im2col2d(inp, n, GRID, GRID, 1), buf, tab, CONV1_W)  # 8x8
    h2 = _conv_gelu(_im2col2d(h1, n, GRID, GRID, 2), buf, tab, CONV2_W)  # 4x4
    if n * (GRID // 4) ** 2 < BLAS_MIN_ROWS:  # 2x2: a few rows, summed over the taps inside the map
        h3 = _conv3x3_taps(h2, n, GRID // 2, GRID // 2, 2, _mat(buf, tab, CONV3_W), _vec(buf, tab, CONV3_B))
        _gelu(h3)
    else:
        h3 = _conv_gelu(_im2col2d(h2, n, GRID // 2, GRID // 2, 2), buf, tab, CONV3_W)
    c3 = h3.shape[1]
    pooled = np.zeros((n, c3), np.float32)
    for g in range(n):
        for p in range(4):
            for c in range(c3):
                pooled[g, c] += h3[g * 4 + p, c]
        for c in range(c3):
            pooled[g, c] /= np.float32(4.0)
    e = _layer_norm(_affine(pooled, _mat(buf, tab, VIEW_OUT_W), _vec(buf, tab, VIEW_OUT_B)),
                    _vec(buf, tab, VIEW_LN_G), _vec(buf, tab, VIEW_LN_B))
    emb = _mat(buf, tab, VIEW_EMBED)
    for g in range(n):
        for c in range(d):
            e[g, c] += emb[g % v, c]
    if cfg[C_VIEW_TR] == 0:
        return e
    heads = cfg[C_VIEW_HEADS]
    dh = d // heads
    scale = 1.0 / math.sqrt(dh)
    qkv = _affine(_layer_norm(e, _vec(buf, tab, VT_LN1_G), _vec(buf, tab, VT_LN1_B)), _mat(buf, tab, VT_QKV_W),
                  _vec(buf, tab, VT_QKV_B))
    att = np.empty((n, d), np.float32)
    s = np.empty(v)
    for b in range(nb):
        for hh in range(heads):
            o = hh * dh
            for qi in range(v):
                rq = b * v + qi
                for kj in range(v):
                    rk = b * v + kj
                    acc = np.float32(0.0)
                    for c in range(dh):
                        acc += qkv[rq, o + c] * qkv[rk, d + o + c]
                    s[kj] = acc * scale
                _softmax(s, v)
                for c in range(dh):
                    att[rq, o + c] = 0.0
                for kj in range(v):
                    w = np.float32(s[kj])
                    for c in range(dh):
                        att[rq, o + c] += w * qkv[b * v + kj, 2 * d + o + c]
    e = e + _affine(att, _mat(buf, tab, VT_PROJ_W), _vec(buf, tab, VT_PROJ_B))
    ff = _mlp(_layer_norm(e, _vec(buf, tab, VT_LN2_G), _vec(buf, tab, VT_LN2_B)), buf, tab, VT_FF1_W, VT_FF2_W)
    return e + ff


@_jit
def _imu_feature(buf, tab, cfg, imu, imu_offset):
    """h_I = f_I((imu - offsets - mean) / scale) (B, d): the model's calibration (estimator.imu_calibration.model_imu)
    and normalisation, then the 1-D CNN over the window's 8 samples."""
    nb, ns = imu.shape[0], imu.shape[1]
    mean, sc = _vec(buf, tab, IMU_MEAN), _vec(buf, tab, IMU_SCALE)
    inp = np.empty((nb * ns, 6), np.float32)
    for b in range(nb):
        for t in range(ns):
            for c in range(6):
                u = imu[b, t, c]
                if cfg[C_CALIBRATE]:
                    u = u - imu_offset[b, c]
                inp[b * ns + t, c] = (u - mean[c]) / sc[c]
    h1 = _conv_gelu(_im2col1d(inp, nb, ns, 1), buf, tab, IMU1_W)  # 8 samples
    h2 = _conv_gelu(_im2col1d(h1, nb, ns, 2), buf, tab, IMU2_W)  # 4
    l2 = (ns - 1) // 2 + 1
    h3 = _conv_gelu(_im2col1d(h2, nb, l2, 2), buf, tab, IMU3_W)  # 2
    flat = h3.reshape((nb, h3.size // nb))  # rows (env), columns (sample, channel)
    return _layer_norm(_affine(flat, _mat(buf, tab, IMU_OUT_W), _vec(buf, tab, IMU_OUT_B)),
                       _vec(buf, tab, IMU_LN_G), _vec(buf, tab, IMU_LN_B))


@_jit(fastmath=FASTMATH)
def _fuse(buf, tab, cfg, h, f):
    """z_t = LN(q_t + MHA(q_t, K_t, V_t)) of Eq. 5 (B, d), q from h_I and K, V from the view tokens f (B V, d)."""
    nb, d, v, heads = h.shape[0], cfg[C_D_MODEL], cfg[C_VIEWS], cfg[C_FUSION_HEADS]
    dh = d // heads
    scale = 1.0 / math.sqrt(dh)
    q = _affine(h, _mat(buf, tab, FUSE_Q_W), _vec(buf, tab, FUSE_Q_B))
    k = _affine(f, _mat(buf, tab, FUSE_K_W), _vec(buf, tab, FUSE_K_B))
    if cfg[C_PER_VIEW]:
        val = np.empty((nb * v, d), np.float32)
        wv, bv = _vec(buf, tab, FUSE_V_W), _mat(buf, tab, FUSE_V_B)
        fv = np.empty((nb, d), np.float32)
        for kv in range(v):
            for b in range(nb):
                fv[b] = f[b * v + kv]
            y = _dot(fv, wv[kv * d * d:(kv + 1) * d * d].reshape((d, d)))
            for b in range(nb):
                for c in range(d):
                    val[b * v + kv, c] = y[b, c] + bv[kv, c]
    else:
        val = _affine(f, _mat(buf, tab, FUSE_V_W), _vec(buf, tab, FUSE_V_B))
    mix = np.empty((nb, d), np.float32)
    s = np.empty(v)
    for b in range(nb):
        for hh in range(heads):
            o = hh * dh
            for kv in range(v):
                acc = np.float32(0.0)
                for c in range(dh):
                    acc += q[b, o + c] * k[b * v + kv, o + c]
                s[kv] = acc * scale
            _softmax(s, v)  # alpha_t^(i), Eq. 5
            for c in range(dh):
                mix[b, o + c] = 0.0
            for kv in range(v):
                w = np.float32(s[kv])
                for c in range(dh):
                    mix[b, o + c] += w * val[b * v + kv, o + c]
    return _layer_norm(q + _affine(mix, _mat(buf, tab, FUSE_O_W), _vec(buf, tab, FUSE_O_B)),
                       _vec(buf, tab, FUSE_LN_G), _vec(buf, tab, FUSE_LN_B))


@_jit
def _memory_counts(cfg, n_local, n_fifo, full, n_local_new, n_fifo_new) -> None:
    """The fill counts after inserting this frame's token (estimator.memory.StreamingCausalTransformer.step): full
    (B,) whether the local cache was full (its G oldest pairs leave for the FIFO), n_local_new, n_fifo_new."""
    c_loc, g, s_fifo = cfg[C_LOCAL], cfg[C_CHUNK], cfg[C_FIFO]
    for b in range(n_local.shape[0]):
        full[b] = n_local[b] >= c_loc
        n_fifo_new[b] = min(n_fifo[b] + 1, s_fifo) if (s_fifo > 0 and full[b]) else n_fifo[b]
        n_local_new[b] = (n_local[b] - g if full[b] else n_local[b]) + 1


@_jit(fastmath=FASTMATH)
def _temporal_layer(buf, tab, cfg, layer, x, old, new, full, n_local_new, n_fifo_new):
    """One pre-LN block of the Streaming Causal Transformer's step (estimator.memory.TemporalBlock, Eq. 6-7) on
    x (B, d): the new (k, v) enters local slot 0; when the cache is full its G oldest pairs, pooled and summarised
    by phi_m, enter FIFO slot 0; the query attends to the filled slots with their recency biases. old, new
    (B, 2, H, C + S, dh) the layer's cache before and after (written); returns the block's output (B, d)."""
    nb, d = x.shape
    c_loc, g, s_fifo, heads = cfg[C_LOCAL], cfg[C_CHUNK], cfg[C_FIFO], cfg[C_TEMPORAL_HEADS]
    dh, tokens = d // heads, c_loc + s_fifo
    scale = 1.0 / math.sqrt(dh)
    n_full = 0
    for b in range(nb):
        n_full += full[b]
    s = np.empty(tokens)
    base = NUM_FIXED + layer * NUM_LAYER
    qkv = _affine(_layer_norm(x, _vec(buf, tab, base + L_LN1_G), _vec(buf, tab, base + L_LN1_B)),
                  _mat(buf, tab, base + L_QKV_W), _vec(buf, tab, base + L_QKV_B))
    for b in range(nb):
        for p in range(2):
            for hh in range(heads):
                for c in range(dh):
                    new[b, p, hh, 0, c] = qkv[b, (1 + p) * d + hh * dh + c]
                for j in range(1, c_loc):
                    for c in range(dh):
                        new[b, p, hh, j, c] = old[b, p, hh, j - 1, c]
                if s_fifo > 0 and full[b]:
                    for j in range(1, s_fifo):
                        for c in range(dh):
                            new[b, p, hh, c_loc + j, c] = old[b, p, hh, c_loc + j - 1, c]
                else:
                    for j in range(s_fifo):
                        for c in range(dh):
                            new[b, p, hh, c_loc + j, c] = old[b, p, hh, c_loc + j, c]
    if s_fifo > 0 and n_full > 0:
        # Eq. 6: [k_bar; v_bar] = phi_m(mean of the G oldest local pairs), phi_m(u) = u + MLP(LN(u))
        u = np.zeros((n_full, 2 * d), np.float32)
        r = 0
        for b in range(nb):
            if full[b]:
                for p in range(2):
                    for hh in range(heads):
                        o = (p * heads + hh) * dh
                        for j in range(c_loc - g, c_loc):
                            for c in range(dh):
                                u[r, o + c] += old[b, p, hh, j, c]
                        for c in range(dh):
                            u[r, o + c] /= np.float32(g)
                r += 1
        if cfg[C_PROJECT]:
            u = u + _mlp(_layer_norm(u, _vec(buf, tab, base + L_PHI_LN_G), _vec(buf, tab, base + L_PHI_LN_B)),
                         buf, tab, base + L_PHI1_W, base + L_PHI2_W)
        r = 0
        for b in range(nb):
            if full[b]:
                for p in range(2):
                    for hh in range(heads):
                        for c in range(dh):
                            new[b, p, hh, c_loc, c] = u[r, (p * heads + hh) * dh + c]
                r += 1
    bias = _mat(buf, tab, base + L_SLOT_BIAS)
    att = np.empty((nb, d), np.float32)
    for b in range(nb):
        nl, nf = n_local_new[b], n_fifo_new[b]
        for hh in range(heads):
            o = hh * dh
            m = 0
            for j in range(tokens):  # the filled slots: local 0..nl-1, FIFO 0..nf-1 (Eq. 7's C_t)
                if (j < c_loc and j < nl) or (j >= c_loc and j - c_loc < nf):
                    acc = np.float32(0.0)
                    for c in range(dh):
                        acc += qkv[b, o + c] * new[b, 0, hh, j, c]
                    s[m] = acc * scale + bias[hh, j]
                    m += 1
            _softmax(s, m)
            for c in range(dh):
                att[b, o + c] = 0.0
            m = 0
            for j in range(tokens):
                if (j < c_loc and j < nl) or (j >= c_loc and j - c_loc < nf):
                    w = np.float32(s[m])
                    for c in range(dh):
                        att[b, o + c] += w * new[b, 1, hh, j, c]
                    m += 1
    x = x + _affine(att, _mat(buf, tab, base + L_PROJ_W), _vec(buf, tab, base + L_PROJ_B))
    x = x + _mlp(_layer_norm(x, _vec(buf, tab, base + L_LN2_G), _vec(buf, tab, base + L_LN2_B)),
                 buf, tab, base + L_FF1_W, base + L_FF2_W)
    return x


@_jit
def network_step_kernel(buf, tab, cfg, views, chans, x, imu, imu_offset, has_prev, features, kv_in, n_local, n_fifo,
                        delta_p, delta_phi, kv_out, n_local_out, n_fifo_out):
    """estimator.step.network_step for every env b of the batch: x (B, 6, 4, 8, 8) float32 the model input,
    imu (B, 8, 6) as measured, imu_offset (B, 6), has_prev (B,) bool, features (B, NUM_FEATURES) the range-flow
    features (B, 0 without a geometry token), the memory kv_in (a tuple, one (B, 2, H, C + S, dh) cache per
    layer) and n_local, n_fifo (B,) int64. Writes delta_p, delta_phi (B, 3) and the next memory into kv_out,
    n_local_out, n_fifo_out (arrays of their own, not the inputs'): an env without a previous frame or whose
    increment is not finite gets zero deltas and its memory unchanged (the state guard). buf, tab, cfg, views,
    chans: a NetworkWeights."""
    nb, d = x.shape[0], cfg[C_D_MODEL]
    f = _view_tokens(buf, tab, cfg, views, chans, x)
    z = _fuse(buf, tab, cfg, _imu_feature(buf, tab, cfg, imu, imu_offset), f)
    geometry = cfg[C_GEOMETRY]
    if geometry > 0:
        z = z + _mlp(features, buf, tab, GEO1_W, GEO2_W)
    # The Streaming Causal Transformer's step, layer by layer (the tuple of caches stays in this function, so that
    # only it is compiled once per number of layers), then its final LayerNorm: y_t.
    full = np.empty(nb, np.bool_)
    _memory_counts(cfg, n_local, n_fifo, full, n_local_out, n_fifo_out)
    for layer in range(cfg[C_LAYERS]):
        z = _temporal_layer(buf, tab, cfg, layer, z, kv_in[layer], kv_out[layer], full, n_local_out, n_fifo_out)
    y = _layer_norm(z, _vec(buf, tab, TEMPORAL_LN_G), _vec(buf, tab, TEMPORAL_LN_B))
    out = _mlp(y, buf, tab, HEAD1_W, HEAD2_W)
    out_scale = _vec(buf, tab, OUT_SCALE)
    m = np.zeros((nb, 3), np.float32)
    if geometry == 2:
        gin = np.empty((nb, d + NUM_FEATURES), np.float32)
        for b in range(nb):
            gin[b, :d] = y[b]
            gin[b, d:] = features[b]
        m = _mlp(gin, buf, tab, GATE1_W, GATE2_W)
    rf_scale = _vec(buf, tab, GEO_SCALE)[0] if geometry > 0 else np.float32(0.0)
    for b in range(nb):
        ok = has_prev[b]
        for k in range(3):
            dp = out[b, k] * out_scale[k]
            if geometry == 2:  # TIOFormer._head: dp + g (dp_rf - dp), g = I / (I + prior exp(-m))
                info = np.float32(math.exp(features[b, 6 + k]) - 1.0)
                mk = min(max(m[b, k], np.float32(-30.0)), np.float32(30.0))
                gk = info / (info + np.float32(GATE_PRIOR_POINTS) * np.float32(math.exp(-mk)))
                dp = dp + gk * (features[b, k] * rf_scale - dp)
            delta_p[b, k] = dp
            delta_phi[b, k] = out[b, 3 + k] * out_scale[3 + k]
            ok = ok and math.isfinite(delta_p[b, k]) and math.isfinite(delta_phi[b, k])
        if not ok:
            for k in range(3):
                delta_p[b, k] = 0.0
                delta_phi[b, k] = 0.0
            for i in range(cfg[C_LAYERS]):
                kv_out[i][b] = kv_in[i][b]
            n_local_out[b], n_fifo_out[b] = n_local[b], n_fifo[b]


def _blas_thread_setter():
    """openblas_set_num_threads_local of the BLAS numba's np.dot calls (scipy.linalg.cython_blas's OpenBLAS), or
    None where that BLAS has none (another BLAS, an older OpenBLAS)."""
    import ctypes

    try:
        import scipy.linalg.cython_blas as blas

        setter = ctypes.CDLL(blas.__file__).openblas_set_num_threads_local
    except (ImportError, OSError, AttributeError):
        return None
    setter.argtypes, setter.restype = [ctypes.c_int], ctypes.c_int
    return setter


class _OneBlasThread:
    """NetworkKernel.one_blas_thread's context (a class: a frame's few microseconds are felt, a generator costs more)."""

    __slots__ = ("_set", "_prev")

    def __init__(self, setter) -> None:
        self._set, self._prev = setter, 1

    def __enter__(self) -> None:
        self._prev = 1 if self._set is None else self._set(1)

    def __exit__(self, *exc: object) -> None:
        if self._prev != 1:
            self._set(self._prev)


class NetworkKernel:
    """`network_step_kernel` over the packed weights of `model` (NetworkWeights), called with the step's arrays.

    The kernel runs on the calling thread alone, as ONNX Runtime does in the onnx runtime: for the call OpenBLAS is
    set to one thread on this thread (openblas_set_num_threads_local, restored after). Its products are too small
    for OpenBLAS's worker threads to pay, and those spin for work: on the 2-core machine the project runs on, busy
    with other processes, the shipped model's batch-1 step took 16 ms of CPU time with OpenBLAS's default 2 threads
    against 0.8 ms with one."""

    def __init__(self, model: TIOFormer):
        w = NetworkWeights(model)
        self.weights = w
        self.weights_args = (w.buffer, w.table, w.config, w.views, w.range_channels)
        """network_step_kernel's leading arguments (the packed weights), as a tuple."""
        self._set_threads = _blas_thread_setter()

    def one_blas_thread(self) -> "_OneBlasThread":
        """A context: OpenBLAS on one thread on this thread while the block runs (restored after), for the kernel's
        products."""
        return _OneBlasThread(self._set_threads)

    def __call__(self, x, imu, imu_offset, has_prev, features, kv_in, n_local, n_fifo, delta_p, delta_phi, kv_out,
                 n_local_out, n_fifo_out) -> None:
        """network_step_kernel's arguments after the weights (its docstring); writes the outputs in place."""
        with self.one_blas_thread():
            network_step_kernel(*self.weights_args, x, imu, imu_offset, has_prev, features, kv_in, n_local, n_fifo,
                                delta_p, delta_phi, kv_out, n_local_out, n_fifo_out)
