"""StreamingOdometry: the online TIO-Former estimator of docs/design.md section 7, batched over environments.

    odo = StreamingOdometry(model, num_envs=B)
    odo.reset(pos, quat, env_ids=None)     # known pose at the first frame (at rest)
    est = odo.step(range_mm, status, imu)  # (B,6,8,8), (B,6,8,8), (B,8,6); numpy or torch
    est = odo.step(..., active=mask)       # (B,) bool: the other envs hold their state (a same-step reset)
    est.pos, est.quat, est.delta_p, est.delta_phi   # float64 numpy, (B,3), (B,4) xyzw, body increments

Each step runs the causal preprocessing (estimator.preprocess), one batched model step for all envs and the
pose integration of Eq. 1 in float64 (compiled for the whole batch: estimator.pose_kernel): R_t = R_{t-1} Exp(dphi_t), p_t = p_{t-1} + R_{t-1} dp_t.
The first step after a reset of an env only fills its previous frame and returns the reset pose (zero deltas).
For a model with ``imu_calibration="at_rest"`` (and for ``rotation="gyro"``) that first frame's IMU window, taken
at rest, also gives the env's IMU offsets (estimator.imu_calibration), removed from every later window until the
next reset; ``reset(..., imu_offset=...)`` gives them instead, for a stream that does not start at rest (a
segment of a flight, a re-initialisation in the air): the offsets of the flight's recorded start-up samples,
`estimator.imu_calibration.imu_rest_offset`. A first window that cannot have been taken at rest
(`estimator.imu_calibration.rest_sigmas` beyond REST_SIGMAS) raises ValueError naming ``imu_offset``, since
calibrating on it would take the flight's motion for the sensor's offsets.
The per-frame work after the input handling (estimator.step.frame_step: reliability mask, IMU calibration,
imputation, gated difference, model step and the state guard below) is one call of a ModelStep
(`StreamingOdometry.model_step`, estimator.runtimes.model_step), in the runtime `runtime` names: ``torch``
(eager PyTorch), ``onnx`` (the estimator.export graph for this batch size in ONNX Runtime, one thread, cached on
disk by estimator.onnx_cache), ``torchscript`` (the same traced graph as a frozen TorchScript module), ``numba``
(that part as one compiled kernel, estimator.network_kernel) or ``auto``, the fastest of them that computes the
model (estimator.runtimes.fastest_runtime: numba, else onnx; `tio-gym bench --only latency`), the envs' default
(envs.state_source). The traced and compiled runtimes give the numbers of ``torch`` up to float32 rounding, without
the view attention (``Estimate.view_attn`` is None).
The state has a fixed size whatever the flight's length: preprocessing grids, the model's bounded memory,
the last IMU sample, the IMU offsets and the pose.

With ``rotation="gyro"`` the attitude advances by the gyro window's own increment (`gyro_delta_phi`:
estimator.strapdown's attitude pre-integration of the rates less the at-rest offsets, whatever the model's
``imu_calibration``) instead of the model's delta_phi, and the model's delta_p is integrated on that attitude
(an env whose model increment is not finite then keeps its position and still turns with the gyro). After the
at-rest calibration the gyro errs by its white noise and residual offset (0.00011 rad/s, about 0.4 deg of
heading a minute, estimator/imu_calibration.py), while the model's heading drifts 7.9 deg in 27 s of
exploring the office (seed 3): every degree of heading error turns 1.7 % of the distance flown into position
error.

Invalid readings (no NaN or inf ever enters the state):
- a non-finite range reads as no target (status 255, range 0), so it is imputed like any invalid zone;
- a non-finite IMU value is replaced by the last finite value of the same channel (zero-order hold, within
  the window and across frames); before any finite value the channel holds the at-rest reading
  (0 rad/s, 0, 0, +9.81 m/s^2 on z, docs/design.md section 5);
- should the model ever return a non-finite increment for an env, that env's deltas are taken as zero and
  its memory is left unchanged for that step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from . import preprocess
from .memory import MemoryState
from .imu_calibration import IMU_AT_REST, IMU_CHANNEL_NAMES, REST_SIGMAS, imu_rest_offset, rest_sigmas
from .model import TIOFormer
from .pose_kernel import advance_poses
from .rotations import quat_left, quat_to_rotvec, rotvec_to_quat
from .runtimes import RUNTIMES, ArrayState, NumbaStep, model_step
from .step import ModelStep
from .constants import FRAME_DT_S


@dataclass
class Estimate:
    """Pose estimate per env: pos (B, 3) m world, quat (B, 4) xyzw R_WB, body-frame increments of this step
    delta_p (B, 3) m and delta_phi (B, 3) rad; view_attn (B, heads, V) IMU-guided view weights or None."""

    pos: np.ndarray
    quat: np.ndarray
    delta_p: np.ndarray
    delta_phi: np.ndarray
    view_attn: np.ndarray | None = None


# The cyclic permutations of (x, y, z) as index arrays: a cross product in four fancy indexes (a list index is
# converted to an array on every call).
_YZX, _ZXY = np.array([1, 2, 0]), np.array([2, 0, 1])


def gyro_delta_phi(imu: np.ndarray, frame_dt: float = FRAME_DT_S) -> np.ndarray:
    """The attitude increment delta_phi (..., 3) [rad] of each frame from its IMU window (..., S, 6) alone (gyro
    columns, calibrated by the caller), float64: the product over the S-1 sub-intervals of length h of
    Exp(h (w_k + w_{k+1}) / 2 + h^2 (w_k x w_{k+1}) / 12), estimator.strapdown's attitude pre-integration, in
    quaternions."""
    w = np.asarray(imu, dtype=np.float64)
    if w.ndim < 2 or w.shape[-1] != 6 or w.shape[-2] < 2:
        raise ValueError(f"imu must have shape (..., S, 6) with S >= 2 samples, got {w.shape}")
    h = frame_dt / (w.shape[-2] - 1)
    w0, w1 = w[..., :-1, :3], w[..., 1:, :3]
    cross = w0[..., _YZX] * w1[..., _ZXY] - w0[..., _ZXY] * w1[..., _YZX]
    q = rotvec_to_quat(0.5 * (w0 + w1) * h + cross * (h * h / 12.0))  # (..., S-1, 4), in time order
    left = quat_left(q[..., :-1, :])
    prod = left[..., 0, :, :]
    for k in range(1, left.shape[-3]):  # L(q_0) L(q_1) ... L(q_{S-3}), in time order
        prod = prod @ left[..., k, :, :]
    return quat_to_rotvec((prod @ q[..., -1, :, None])[..., 0])


def _checked_array(name: str, a, shape: tuple[int, ...]) -> np.ndarray:
    """a as a numpy array of `shape` and a real numeric dtype, ValueError naming `name` otherwise."""
    arr = np.asarray(a)
    if arr.dtype == object:
        raise ValueError(f"{name} must be a numeric array, got dtype object")
    if arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    if arr.dtype.kind not in "iuf":
        raise ValueError(f"{name} must be real numeric, got {arr.dtype}")
    return arr


def _as_tensor(name: str, a, shape: tuple[int, ...]) -> torch.Tensor:
    if not isinstance(a, torch.Tensor):
        return torch.from_numpy(np.ascontiguousarray(_checked_array(name, a, shape)))
    t = a.detach().cpu()
    if tuple(t.shape) != shape:
        raise ValueError(f"{name} must have shape {shape}, got {tuple(t.shape)}")
    if t.dtype == torch.bool or t.is_complex():
        raise ValueError(f"{name} must be real numeric, got {t.dtype}")
    return t


def _float64(t: torch.Tensor) -> np.ndarray:
    """A float64 numpy copy of t; a CPU float tensor goes through numpy (a float32 -> float64 cast is exact, so the
    numbers are torch's), at a fraction of the cost of torch's cast and device move on a frame's few values."""
    if t.device.type == "cpu" and t.dtype in (torch.float32, torch.float64):
        return t.numpy().astype(np.float64)
    return t.to(torch.float64).cpu().numpy()


_NUMPY_FLOATS = {torch.float32: np.float32, torch.float64: np.float64}


def _host(t: torch.Tensor) -> np.ndarray:
    """t's values in numpy: a CPU float tensor's own memory (no copy), else a float64 copy."""
    if t.device.type == "cpu" and t.dtype in _NUMPY_FLOATS:
        return t.numpy()
    return _float64(t)


def _to_model(t: torch.Tensor, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """t (a CPU tensor) in the model's dtype on its device; to a CPU float model the cast goes through numpy (the
    same rounding, round to nearest even), at a fraction of the cost of torch's on a frame's few values."""
    if device.type == "cpu" and dtype in _NUMPY_FLOATS:
        return torch.from_numpy(t.numpy().astype(_NUMPY_FLOATS[dtype], copy=False))
    return t.to(device, dtype)


def _model_input(name: str, a, shape: tuple[int, ...], dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """a (numpy or torch; `shape`, real numeric) in the model's dtype on its device, ValueError naming `name`
    otherwise. A numpy input to a CPU float model is checked and cast in numpy, one copy at most (the same rounding,
    round to nearest even), without the tensor of its own dtype that _to_model would cast again."""
    host = _NUMPY_FLOATS.get(dtype) if device.type == "cpu" else None
    if host is None or isinstance(a, torch.Tensor):
        return _to_model(_as_tensor(name, a, shape), dtype, device)
    return torch.from_numpy(_host_input(name, a, shape, host))


def _host_input(name: str, a, shape: tuple[int, ...], dtype=np.float32) -> np.ndarray:
    """a (numpy or torch; `shape`, real numeric) as a C-contiguous numpy array of `dtype` (float32: the numba
    runtime's input), ValueError naming `name` otherwise; an input of that dtype and layout is used as it is."""
    if isinstance(a, torch.Tensor):
        a = _as_tensor(name, a, shape).numpy()
    return np.ascontiguousarray(_checked_array(name, a, shape), dtype=dtype)


# Where the attitude increment comes from: the model's delta_phi (the paper's Eq. 1) or the gyro window alone,
# less the at-rest offsets (module docstring).
ROTATIONS = ("model", "gyro")


class StreamingOdometry:
    """Online odometry for `num_envs` streams with one batched model step per frame (see module docstring)."""

    def __init__(self, model: TIOFormer, num_envs: int, runtime: str = "torch", rotation: str = "model"):
        if not isinstance(model, TIOFormer):
            raise ValueError(f"model must be a TIOFormer, got {type(model).__name__}")
        if int(num_envs) < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        if runtime not in RUNTIMES:
            raise ValueError(f"runtime={runtime!r}; expected one of {RUNTIMES}")
        if rotation not in ROTATIONS:
            raise ValueError(f"rotation={rotation!r}; expected one of {ROTATIONS}")
        self.model = model.eval()
        self.rotation = rotation
        self.num_envs = b = int(num_envs)
        self._pos = np.zeros((b, 3))
        self._quat = np.tile(np.array([0.0, 0.0, 0.0, 1.0]), (b, 1))
        p = next(model.parameters())
        self._dtype, self._device = p.dtype, p.device
        self.model_step: ModelStep = model_step(self.model, b, runtime)
        # The numba runtime's state is numpy arrays (ArrayState) that its fused frame reads and writes without a
        # tensor conversion; _pre and _mem are then torch views of them (the _pre and _mem properties).
        self._arrays: ArrayState | None = None
        pre, mem = preprocess.init_state(b, dtype=self._dtype, device=self._device), model.init_state(b)
        if isinstance(self.model_step, NumbaStep):
            self._arrays = self.model_step.arrays(pre, mem)
        else:
            self._torch_pre, self._torch_mem = pre, mem
        self._last_imu = torch.tensor(IMU_AT_REST, dtype=self._dtype, device=self._device).repeat(b, 1)
        self._imu_offset = torch.zeros(b, IMU_AT_REST.size, dtype=self._dtype, device=self._device)
        self._calibrated = torch.zeros(b, dtype=torch.bool, device=self._device)
        # Host-side mirrors read on every step: the offsets in float64 (the gyro rotation's) and whether every env
        # is calibrated (no window to calibrate on); both follow _imu_offset and _calibrated (_sync_offsets).
        self._offset64 = np.zeros((b, IMU_AT_REST.size))
        self._all_calibrated = False

    @property
    def _pre(self) -> preprocess.ImputeState:
        """The preprocessing state (torch; views of the numba runtime's arrays)."""
        return self._torch_pre if self._arrays is None else self._arrays.impute()

    @_pre.setter
    def _pre(self, value: preprocess.ImputeState) -> None:
        if self._arrays is None:
            self._torch_pre = value
        else:
            self._arrays = self._arrays.with_impute(value)

    @property
    def _mem(self) -> MemoryState:
        """The model's memory (torch; views of the numba runtime's arrays)."""
        return self._torch_mem if self._arrays is None else self._arrays.memory()

    @_mem.setter
    def _mem(self, value: MemoryState) -> None:
        if self._arrays is None:
            self._torch_mem = value
        else:
            self._arrays = self._arrays.with_memory(value)

    @property
    def runtime(self) -> str:
        """The runtime the model step runs in ("auto" resolved: estimator.runtimes.fastest_runtime)."""
        return self.model_step.runtime

    def _sync_offsets(self) -> None:
        """Refresh the host-side mirrors of _imu_offset and _calibrated after they change."""
        self._offset64 = _float64(self._imu_offset)
        self._all_calibrated = bool(self._calibrated.all())

    def _ids(self, env_ids) -> np.ndarray:
        if env_ids is None:
            return np.arange(self.num_envs)
        ids = np.asarray(env_ids.cpu() if isinstance(env_ids, torch.Tensor) else env_ids).reshape(-1)
        if ids.dtype == bool:
            if ids.shape != (self.num_envs,):
                raise ValueError(f"boolean env_ids must have shape ({self.num_envs},), got {ids.shape}")
            ids = np.flatnonzero(ids)
        ids = ids.astype(np.int64)
        if ids.size and (ids.min() < 0 or ids.max() >= self.num_envs):
            raise ValueError(f"env_ids {ids.tolist()} out of range [0, {self.num_envs})")
        return ids

    def reset(self, pos, quat, env_ids=None, imu_offset=None) -> None:
        """Set the pose of env_ids (all when None) and empty their memory; pos (n, 3) m, quat (n, 4) xyzw.

        imu_offset (n, 6): the envs' at-rest IMU offsets [rad/s, m/s^2] (estimator.imu_calibration.imu_rest_offset
        of the flight's start-up samples); by default they are read from the next frame's IMU window, which must
        then be taken at rest (the next `step` raises ValueError otherwise). Unused by models without
        ``imu_calibration="at_rest"`` flown with ``rotation="model"``."""
        ids = self._ids(env_ids)
        n = ids.size
        pos = np.asarray(pos.cpu() if isinstance(pos, torch.Tensor) else pos, dtype=np.float64).reshape(-1, 3)
        quat = np.asarray(quat.cpu() if isinstance(quat, torch.Tensor) else quat, dtype=np.float64).reshape(-1, 4)
        if pos.shape != (n, 3) or quat.shape != (n, 4):
            raise ValueError(f"reset needs pos ({n}, 3) and quat ({n}, 4) for {n} envs, got {pos.shape}, {quat.shape}")
        if imu_offset is not None:
            off = np.asarray(imu_offset.cpu() if isinstance(imu_offset, torch.Tensor) else imu_offset, dtype=np.float64)
            if off.size != n * IMU_AT_REST.size or not np.isfinite(off).all():
                raise ValueError(f"reset imu_offset must be ({n}, {IMU_AT_REST.size}) finite values, got shape {off.shape}")
            imu_offset = off.reshape(n, IMU_AT_REST.size)
        norm = np.linalg.norm(quat, axis=-1, keepdims=True)
        if not (np.isfinite(pos).all() and np.isfinite(quat).all() and (norm > 1e-9).all()):
            raise ValueError("reset pose must be finite with non-zero quaternions")
        q = quat / norm
        self._pos[ids] = pos
        self._quat[ids] = np.where(q[:, 3:] < 0, -q, q)
        if n:
            idx = torch.as_tensor(ids, device=self._device)
            has_prev = self._pre.has_prev.clone()
            has_prev[idx] = False
            self._pre = preprocess.ImputeState(self._pre.prev_filled, self._pre.prev_A, has_prev)
            self._mem = self._mem.reset(idx)
            self._last_imu[idx] = torch.tensor(IMU_AT_REST, dtype=self._dtype, device=self._device)
            known = imu_offset is not None
            self._imu_offset[idx] = (torch.as_tensor(imu_offset, dtype=self._dtype, device=self._device) if known
                                     else torch.zeros(n, IMU_AT_REST.size, dtype=self._dtype, device=self._device))
            self._calibrated[idx] = known
            self._sync_offsets()

    def _clean_imu(self, imu: torch.Tensor) -> torch.Tensor:
        """Zero-order hold of each channel over non-finite samples (see module docstring)."""
        # The usual case, nothing to hold; a CPU float tensor checked in numpy (a few us where torch's takes ~15).
        if imu.device.type == "cpu" and imu.dtype in _NUMPY_FLOATS:
            host = imu.numpy()
            if np.isfinite(host).all():
                self._last_imu = torch.from_numpy(host[:, -1].copy())
                return imu
        elif torch.isfinite(imu).all():
            self._last_imu = imu[:, -1].clone()
            return imu
        last = self._last_imu
        rows = []
        for k in range(imu.shape[1]):
            last = torch.where(torch.isfinite(imu[:, k]), imu[:, k], last)
            rows.append(last)
        self._last_imu = last
        return torch.stack(rows, dim=1)

    def step(self, range_mm, status, imu, active=None) -> Estimate:
        """Advance every env by one ToF frame; range_mm [mm], status codes (B, 6, 8, 8), imu (B, 8, 6).

        active: optional (B,) bool; an env not active keeps its whole state (pose, previous frame, memory, IMU
        hold and offsets) as if this step had not happened, and its row of the estimate holds that pose with
        zero increments (the inputs of its row are still checked and computed over, then dropped)."""
        b = self.num_envs
        keep = None
        if active is not None:
            keep = np.asarray(active.cpu() if isinstance(active, torch.Tensor) else active)
            if keep.shape != (b,) or keep.dtype != bool:
                raise ValueError(f"active must be a ({b},) bool array, got {keep.dtype} {keep.shape}")
            if keep.all():
                keep = None
        held = None if keep is None else (self._pos, self._quat, self._pre, self._mem, self._last_imu,
                                          self._imu_offset, self._calibrated)
        fused = getattr(self.model_step, "advance", None) if self._arrays is not None else None
        if fused is not None:  # the numba runtime reads numpy arrays: no tensor of the inputs
            r, s = (_host_input(n, a, (b, 6, 8, 8)) for n, a in (("range_mm", range_mm), ("status", status)))
            imu_t = torch.from_numpy(_host_input("imu", imu, (b, 8, 6)))
        else:
            r = _model_input("range_mm", range_mm, (b, 6, 8, 8), self._dtype, self._device)
            s = _model_input("status", status, (b, 6, 8, 8), self._dtype, self._device)
            imu_t = _model_input("imu", imu, (b, 8, 6), self._dtype, self._device)
        last_imu = self._last_imu
        imu_t = self._clean_imu(imu_t)
        if not self._all_calibrated:  # the first window after a reset, at rest: the env's IMU offsets
            new = ~self._calibrated
            window, calibrating = imu_t.cpu().numpy(), new.cpu().numpy()
            try:
                self._check_at_rest(window, calibrating if keep is None else calibrating & keep)
            except ValueError:
                self._last_imu = last_imu
                raise
            read = torch.as_tensor(imu_rest_offset(window), dtype=self._dtype, device=self._device)
            self._imu_offset = torch.where(new[:, None], read, self._imu_offset)
            self._calibrated = torch.ones_like(self._calibrated)
            self._sync_offsets()

        gyro = self.rotation == "gyro"
        if fused is not None:  # the step and Eq. 1 in one compiled call on the arrays
            self._arrays, pos, quat, dp, dphi = fused(r, s, imu_t.numpy(), self._imu_offset.numpy(), self._arrays,
                                                      self._pos, self._quat, self._offset64, gyro, FRAME_DT_S)
            alpha = None
        else:
            pre = self._pre
            dp_t, dphi_t, alpha, self._mem, self._pre = self.model_step(r, s, imu_t, self._imu_offset, pre, self._mem)
            dp, dphi = _float64(dp_t), np.empty((b, 3))
            pos, quat = np.empty((b, 3)), np.empty((b, 4))
            # The gyro's increment (zero on the first frame after a reset) or the model's, then Eq. 1, compiled.
            advance_poses(self._pos, self._quat, dp, _float64(dphi_t), _host(imu_t), self._offset64,
                          pre.has_prev.cpu().numpy(), gyro, FRAME_DT_S, pos, quat, dphi)
        self._pos, self._quat = pos, quat
        if keep is not None:
            dp, dphi = np.where(keep[:, None], dp, 0.0), np.where(keep[:, None], dphi, 0.0)
            self._hold(keep, held)
        attn = None if alpha is None else alpha.to(torch.float64).cpu().numpy()
        return Estimate(self._pos.copy(), self._quat.copy(), dp, dphi, attn)

    def _check_at_rest(self, window: np.ndarray, new: np.ndarray) -> None:
        """ValueError naming imu_offset when an env calibrating on this window (new (B,) bool) cannot be at rest;
        nothing to check when the offsets are unused (module docstring)."""
        if self.model.config.imu_calibration != "at_rest" and self.rotation != "gyro":
            return
        sig = rest_sigmas(window[new])
        bad = sig.max(axis=-1) > REST_SIGMAS
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            ch = int(sig[k].argmax())
            ids = np.flatnonzero(new)[bad].tolist()
            raise ValueError(
                f"StreamingOdometry: env(s) {ids} were reset without imu_offset and their first IMU window is not at "
                f"rest (env {ids[0]}: {IMU_CHANNEL_NAMES[ch]} {sig[k, ch]:.1f} sigmas from a reading at rest, at most "
                f"{REST_SIGMAS:g}); pass reset(..., imu_offset=...), the offsets of the flight's start-up samples "
                f"(estimator.imu_calibration.imu_rest_offset)")

    def _hold(self, keep: np.ndarray, held: tuple) -> None:
        """Put back the state from before this step (`held`, references: a step replaces the state, never
        mutates it) for the envs where keep is False."""
        pos, quat, pre, mem, last_imu, imu_offset, calibrated = held
        k = torch.as_tensor(keep, device=self._device)
        self._pos = np.where(keep[:, None], self._pos, pos)
        self._quat = np.where(keep[:, None], self._quat, quat)
        self._pre = self._pre.where(k, pre)
        self._mem = self._mem.where(k, mem)
        self._last_imu = torch.where(k[:, None], self._last_imu, last_imu)
        self._imu_offset = torch.where(k[:, None], self._imu_offset, imu_offset)
        self._calibrated = torch.where(k, self._calibrated, calibrated)
        self._sync_offsets()

    def state_nbytes(self) -> int:
        """Bytes held by the streaming state (constant over a flight)."""
        pre = self._pre
        tensors = (pre.prev_filled, pre.prev_A, pre.has_prev, self._last_imu, self._imu_offset, self._calibrated)
        return (self._mem.nbytes() + sum(t.numel() * t.element_size() for t in tensors)
                + self._pos.nbytes + self._quat.nbytes)
