"""The streaming estimator's per-frame model step, and the protocol every runtime of it follows.

    step = estimator.runtimes.model_step(model, batch_size=B, runtime="onnx")   # a ModelStep
    out = step(range_mm, status, imu, imu_offset, impute, memory)               # a StepOutput
    out.delta_p, out.delta_phi, out.view_attn, out.memory, out.impute

`frame_step` is the step itself, eager PyTorch: the work of one ToF frame after the host-side input handling
(docs/design.md section 7), in two parts: `host_inputs` (Eq. 2, the causal preprocessing, the range-flow solve: no
learned weight) and `network_step` (the model). estimator.export traces `network_step` into the ONNX graph (and the
TorchScript module) with ``frame=True``, and the traced runtimes run `host_inputs` compiled
(estimator.preprocess_kernel); estimator.runtimes runs the step eagerly, traced or in ONNX Runtime behind the one
ModelStep call; estimator.streaming.StreamingOdometry calls a ModelStep once per frame. This module imports neither
export nor streaming, so that both can import it.
"""

from __future__ import annotations

from typing import NamedTuple, Protocol, runtime_checkable

import torch

from . import preprocess
from .imu_calibration import model_imu
from .memory import MemoryState
from .model import TIOFormer


class StepOutput(NamedTuple):
    """One frame's result for every env: delta_p (B, 3) [m, body frame of the previous frame], delta_phi (B, 3)
    [rad], view_attn (B, heads, V) the IMU-guided view weights or None (a traced runtime, or a fusion without
    them), memory the next MemoryState and impute the next preprocessing state (estimator.preprocess.ImputeState)."""

    delta_p: torch.Tensor
    delta_phi: torch.Tensor
    view_attn: torch.Tensor | None
    memory: MemoryState
    impute: preprocess.ImputeState


@runtime_checkable
class ModelStep(Protocol):
    """One runtime of the per-frame step (frame_step without the model argument): eager PyTorch, a frozen
    TorchScript trace or ONNX Runtime (estimator.runtimes). `runtime` names it; `batch_size` is the batch it was
    built for, None where any batch runs (eager). Same inputs and outputs in every runtime:

    range_mm (B, 6, 8, 8) [mm] and status (B, 6, 8, 8) codes, float (non-finite: no target); imu (B, 8, 6) finite
    windows as measured (gx gy gz [rad/s], ax ay az [m/s^2]); imu_offset (B, 6) the envs' at-rest offsets
    (estimator.imu_calibration); impute and memory the state of the previous frame. All on the model's device
    and in its dtype (float32 for the traced runtimes, on the CPU). Every runtime runs without autograd (an inference
    step: no output requires grad)."""

    runtime: str
    batch_size: int | None

    def __call__(self, range_mm: torch.Tensor, status: torch.Tensor, imu: torch.Tensor, imu_offset: torch.Tensor,
                 impute: preprocess.ImputeState, memory: MemoryState) -> StepOutput: ...


class HostInputs(NamedTuple):
    """The host-side part of one frame (:func:`host_inputs`): x (B, 6, 4, 8, 8) the model input (Eq. 3), view_valid
    (B, 6) the views with a valid zone, geometry (B, NUM_FEATURES) the range-flow features of x or None (a model
    without a geometry token) and impute the next preprocessing state."""

    x: torch.Tensor
    view_valid: torch.Tensor
    geometry: torch.Tensor | None
    impute: preprocess.ImputeState


def host_inputs(model: TIOFormer, range_mm: torch.Tensor, status: torch.Tensor,
                impute: preprocess.ImputeState) -> HostInputs:
    """The first part of the frame step, before any learned weight: the reliability mask (Eq. 2), the causal
    preprocessing and, for a model with a geometry token, the range-flow solve of the frame pair. The traced
    runtimes run it compiled (estimator.preprocess_kernel) and trace only :func:`network_step`."""
    range_m, a = preprocess.metric_reliability(range_mm, status)
    x, new_impute = preprocess.preprocess_step(range_m, a, impute)
    enc = model.geometry_encoder
    return HostInputs(x, preprocess.view_validity(a), None if enc is None else enc.features(x), new_impute)


def network_step(model: TIOFormer, x: torch.Tensor, imu: torch.Tensor, imu_offset: torch.Tensor,
                 has_prev: torch.Tensor, geometry: torch.Tensor | None, view_valid: torch.Tensor | None,
                 memory: MemoryState) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None, MemoryState]:
    """The second part of the frame step, from :func:`host_inputs`' tensors: the IMU calibration of the model, the
    model step and the state guard (an env without a previous frame, has_prev False, or whose increment is not
    finite, gets zero deltas and keeps its memory). Returns (delta_p, delta_phi, view_attn, memory)."""
    imu = model_imu(imu, imu_offset, model.config.imu_calibration)
    dp, dphi, alpha, new_memory = model._step(x, imu, memory, view_valid, geometry)
    ok = has_prev & torch.isfinite(dp).all(-1) & torch.isfinite(dphi).all(-1)
    okc = ok.unsqueeze(-1)
    dp, dphi = torch.where(okc, dp, torch.zeros_like(dp)), torch.where(okc, dphi, torch.zeros_like(dphi))
    return dp, dphi, alpha, new_memory.where(ok, memory)


def frame_step(model: TIOFormer, range_mm: torch.Tensor, status: torch.Tensor, imu: torch.Tensor,
               imu_offset: torch.Tensor, impute: preprocess.ImputeState, memory: MemoryState) -> StepOutput:
    """One frame for every env after the host-side input handling (ModelStep's inputs): :func:`host_inputs`, then
    :func:`network_step`."""
    h = host_inputs(model, range_mm, status, impute)
    dp, dphi, alpha, new_memory = network_step(model, h.x, imu, imu_offset, impute.has_prev, h.geometry,
                                               h.view_valid, memory)
    return StepOutput(dp, dphi, alpha, new_memory, h.impute)
