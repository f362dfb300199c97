"""ONNX export of the streaming TIO-Former step, and a parity check against PyTorch.

The graph is one streaming step with the memory as explicit inputs and outputs:
    inputs  x (B, 6, 4, 8, 8) [m], imu (B, 8, 6), [view_valid (B, 6) bool, mean_pool fusion only],
            then the state tensors in_<name> (MemoryState order)
    outputs delta_p (B, 3) [m], delta_phi (B, 3) [rad], then out_<name> (the next state)
Shapes are fixed for the given batch (default 1) unless dynamic_batch=True. The pose integration stays
outside the graph, on the host, and by default so does the preprocessing (imputation, gated difference).

With ``frame=True`` the graph is estimator.step.network_step, the learned part of a streaming frame: it
takes what estimator.step.host_inputs makes of the sensor's readings (the traced runtimes compute that on the host,
compiled: estimator.preprocess_kernel), holds the model's IMU calibration as well and guards the state (an env
without a previous frame or with a non-finite increment gets zero deltas and keeps its memory):
    inputs  x (B, 6, 4, 8, 8) [m], imu (B, 8, 6) as measured, imu_offset (B, 6) (read only by a model calibrated
            at rest; the exporter drops it otherwise), has_prev (B,) bool, [geometry (B, NUM_FEATURES) the
            range-flow features, geometry token only], [view_valid (B, 6) bool, mean_pool fusion only], then the
            state tensors in_<name>
    outputs delta_p, delta_phi, then out_<name>
the form the onnx and torchscript runtimes of the step run (estimator.runtimes), one call per frame.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .constants import FRAME_DT_S, GRAVITY_MPS2
from .memory import MemoryState
from .model import TIOFormer
from . import range_flow
from .preprocess import X_CHANNELS
from .pose import integrate_step
from .step import network_step

OPSET = 17


class StepGraph(nn.Module):
    """The streaming step with the memory as explicit tensors, the form ONNX export and the TorchScript
    runtime trace: (x, imu, [view_valid], *state) -> (delta_p, delta_phi, *next state), or with ``frame``
    (x, imu, imu_offset, has_prev, [geometry], [view_valid], *state) -> (delta_p, delta_phi, *next state)
    (module docstring)."""

    def __init__(self, model: TIOFormer, names: tuple[str, ...], frame: bool = False):
        super().__init__()
        self.model, self.names, self.frame = model, names, frame
        self.masked = model.config.fusion == "mean_pool"
        self.geometry = frame and model.geometry_encoder is not None

    def forward(self, *inputs):
        if self.frame:
            x, imu, imu_offset, has_prev = inputs[:4]
            k = 4
            geometry = inputs[k] if self.geometry else None
            k += self.geometry
            view_valid = inputs[k] if self.masked else None
            k += self.masked
            memory = MemoryState(dict(zip(self.names, inputs[k:])))
            dp, dphi, _, new = network_step(self.model, x, imu, imu_offset, has_prev, geometry, view_valid, memory)
            return (dp, dphi) + tuple(new[n] for n in self.names)
        x, imu = inputs[:2]
        view_valid, state = (inputs[2], inputs[3:]) if self.masked else (None, inputs[2:])
        dp, dphi, _, new = self.model._step(x, imu, MemoryState(dict(zip(self.names, state))), view_valid)
        return (dp, dphi) + tuple(new[n] for n in self.names)


def _extra_inputs(model: TIOFormer) -> tuple[str, ...]:
    return ("view_valid",) if model.config.fusion == "mean_pool" else ()


def state_names(model: TIOFormer) -> tuple[str, ...]:
    """Names of the memory tensors, in graph order."""
    return model.init_state(1).names()


def step_signature(model: TIOFormer, batch_size: int, frame: bool = False
                   ) -> tuple[tuple[torch.Tensor, ...], list[str], list[str]]:
    """Example inputs (zeros, an empty memory) and the input and output names of the StepGraph of `model`."""
    names = state_names(model)
    state = model.init_state(batch_size)
    p = next(model.parameters())
    x = torch.zeros(batch_size, 6, X_CHANNELS, 8, 8, device=p.device)
    imu = torch.zeros(batch_size, 8, 6, device=p.device)
    memory = tuple(state[n] for n in names)
    extra = (torch.ones(batch_size, 6, dtype=torch.bool, device=p.device),) if _extra_inputs(model) else ()
    if frame:
        head = (x, imu, torch.zeros(batch_size, 6, device=p.device),
                torch.zeros(batch_size, dtype=torch.bool, device=p.device))
        inputs = ["x", "imu", "imu_offset", "has_prev"]
        if model.geometry_encoder is not None:
            head += (torch.zeros(batch_size, range_flow.NUM_FEATURES, device=p.device),)
            inputs.append("geometry")
        args = head + extra + memory
    else:
        args = (x, imu) + extra + memory
        inputs = ["x", "imu"]
    inputs += list(_extra_inputs(model))
    return args, inputs + [f"in_{n}" for n in names], ["delta_p", "delta_phi"] + [f"out_{n}" for n in names]


def _inverse_symbolic(g, x):
    """aten::linalg_inv as ONNX Runtime's contrib operator (batched matrix inverse; ONNX itself has none)."""
    return g.op("com.microsoft::Inverse", x)


def export_onnx(model: TIOFormer, path, batch_size: int = 1, dynamic_batch: bool = False, opset: int = OPSET,
                frame: bool = False) -> Path:
    """Write the streaming step of `model` (eval, CPU, float32) as an ONNX graph at path, the runtimes' frame form
    when `frame` (module docstring); returns the path."""
    if opset < 17:
        raise ValueError(f"opset {opset} < 17 is not supported")
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    model = model.eval()
    args, inputs, outputs = step_signature(model, batch_size, frame)
    dyn = {n: {0: "batch"} for n in inputs + outputs} if dynamic_batch else None
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.onnx.register_custom_op_symbolic("aten::linalg_inv", _inverse_symbolic, opset)
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice
        torch.onnx.export(
            StepGraph(model, state_names(model), frame), args, str(path),
            input_names=inputs, output_names=outputs, dynamic_axes=dyn, opset_version=opset, dynamo=False,
        )
    return path


def synthetic_inputs(num_steps: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A smooth, deterministic input stream (x (T, 6, 4, 8, 8) m, imu (T, 8, 6)) for parity checks."""
    t = np.arange(num_steps + 1)[:, None, None, None] * FRAME_DT_S  # s
    base = 1.5 + rng.uniform(-0.5, 0.5, size=(1, 6, 8, 8))
    rng_m = base + 0.3 * np.sin(0.7 * t + rng.uniform(0, 6.3, size=(1, 6, 1, 1)))
    diff = rng_m[1:] - rng_m[:-1]
    x = np.stack([rng_m[:-1], rng_m[1:], diff, np.ones_like(diff)], axis=2).astype(np.float32)  # every zone valid
    imu = rng.normal(0.0, 0.2, size=(num_steps, 8, 6)).astype(np.float32)
    imu[..., 5] += GRAVITY_MPS2  # the accelerometer's z reads +g at rest
    return x, imu


def onnx_parity(model: TIOFormer, path, num_steps: int = 300, seed: int = 0, inputs=None) -> dict:
    """Run onnxruntime and PyTorch side by side for num_steps (batch 1) and integrate both (Eq. 1).

    inputs: optional (x (T, 6, 4, 8, 8), imu (T, 8, 6)); else `synthetic_inputs` (all views valid). Returns dict with
    max_pos_discrepancy_m (max_t ||p_onnx - p_torch||), max_delta_discrepancy, and mean/p95 ORT step ms.
    """
    import time

    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    x_all, imu_all = inputs if inputs is not None else synthetic_inputs(num_steps, np.random.default_rng(seed))
    names = state_names(model)
    state = model.init_state(1)
    ort_state = [state[n].numpy() for n in names]
    pos_t, pos_o = np.zeros((1, 3)), np.zeros((1, 3))
    q_t, q_o = np.array([[0.0, 0.0, 0.0, 1.0]]), np.array([[0.0, 0.0, 0.0, 1.0]])
    max_pos = max_delta = 0.0
    times = []
    model = model.eval()
    for k in range(len(x_all)):
        x = torch.as_tensor(x_all[k][None], dtype=torch.float32)
        imu = torch.as_tensor(imu_all[k][None], dtype=torch.float32)
        with torch.no_grad():
            out, state = model.step(x, imu, state)
        feeds = {"x": x.numpy(), "imu": imu.numpy()}
        if _extra_inputs(model):
            feeds["view_valid"] = np.ones((1, 6), dtype=bool)
        feeds.update({f"in_{n}": v for n, v in zip(names, ort_state)})
        t0 = time.perf_counter()
        res = sess.run(None, feeds)
        times.append(time.perf_counter() - t0)
        ort_state = res[2:]
        dp_t, dphi_t = out["delta_p"].double().numpy(), out["delta_phi"].double().numpy()
        dp_o, dphi_o = res[0].astype(np.float64), res[1].astype(np.float64)
        max_delta = max(max_delta, float(np.abs(dp_t - dp_o).max()), float(np.abs(dphi_t - dphi_o).max()))
        pos_t, q_t = integrate_step(pos_t, q_t, dp_t, dphi_t)
        pos_o, q_o = integrate_step(pos_o, q_o, dp_o, dphi_o)
        max_pos = max(max_pos, float(np.linalg.norm(pos_t - pos_o)))
    ms = np.array(times) * 1e3
    return {
        "max_pos_discrepancy_m": max_pos,
        "max_delta_discrepancy": max_delta,
        "ort_step_ms_mean": float(ms.mean()),
        "ort_step_ms_p95": float(np.percentile(ms, 95)),
        "steps": len(x_all),
    }
