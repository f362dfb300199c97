"""The four runtimes of the per-frame model step, each an estimator.step.ModelStep, and the one call that builds
them:

    step = model_step(model, batch_size=8, runtime="onnx")

``auto`` picks the fastest of them that computes the model (fastest_runtime); the step's ``runtime`` names it.

- ``torch`` (TorchStep): estimator.step.frame_step in eager PyTorch, any dtype and device and any batch size;
  the only runtime that returns the view attention.
- ``torchscript`` (TorchScriptStep): the step's learned part (estimator.step.network_step) traced
  (estimator.export.StepGraph with frame=True) and frozen as a TorchScript module for a fixed batch size:
  PyTorch's own JIT, no extra dependency, without the Python overhead of the eager module.
- ``onnx`` (OnnxStep): the exported ONNX graph of that part in ONNX Runtime on one thread, loaded from the
  on-disk cache (estimator.onnx_cache) or exported into it on the first use of a model and batch size.
- ``numba`` (NumbaStep): that part as one compiled function (estimator.network_kernel) over the model's weights
  packed once, without the per-node dispatch of a graph runtime; the configurations it computes are listed there
  (ValueError for another).

The traced ones and ``numba`` run the step's host part (estimator.step.host_inputs: Eq. 2, the causal
imputation, Eq. 3 and the range-flow solve) compiled by numba (estimator.preprocess_kernel) into the arrays the
learned part reads.

The traced runtimes and ``numba`` need a float32 model (ONNX and numba: on the CPU) and give the eager numbers up
to float32 rounding (tests/test_streaming.py, tests/test_export.py, tests/test_network_kernel.py); which is
fastest is measured by `tio-gym bench --only latency`.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from . import preprocess
from .memory import MemoryState
from .model import TIOFormer
from .step import ModelStep, StepOutput, frame_step

# "auto" names no runtime of its own: the fastest that computes the model (fastest_runtime).
RUNTIMES = ("auto", "torch", "onnx", "torchscript", "numba")


def _onnx_installed() -> bool:
    import importlib.util

    return all(importlib.util.find_spec(name) is not None for name in ("onnx", "onnxruntime"))


def fastest_runtime(model: TIOFormer) -> str:
    """The runtime "auto" picks for `model`: ``numba`` for a float32 model on the CPU whose configuration
    estimator.network_kernel computes, else ``onnx`` for a float32 model on the CPU when the `onnx` extra is
    installed, else ``torch``. The order is `tio-gym bench --only latency`'s: at batch 1 and 8 numba's step is
    the fastest, ONNX Runtime's the next (the graph's per-node dispatch), eager PyTorch the slowest."""
    from .network_kernel import unsupported_feature

    p = next(model.parameters())
    if p.dtype != torch.float32 or p.device.type != "cpu":
        return "torch"
    if unsupported_feature(model) is None:
        return "numba"
    return "onnx" if _onnx_installed() else "torch"


def _float32(model: TIOFormer, runtime: str) -> None:
    dtype = next(model.parameters()).dtype
    if dtype != torch.float32:
        raise ValueError(f"the {runtime} runtime needs a float32 model, got {dtype}; runtime='torch' runs any dtype")


def _on_cpu(model: TIOFormer, runtime: str) -> None:
    device = next(model.parameters()).device
    if device.type != "cpu":
        raise ValueError(f"the {runtime} runtime runs on the CPU, the model is on {device}; move the model there or "
                         "use runtime='torch'")


def _batch(batch_size: int) -> int:
    if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
        raise ValueError(f"batch_size={batch_size!r}: expected an integer >= 1")
    return batch_size


class TorchStep:
    """frame_step of `model` in eager PyTorch (module docstring): any batch size, dtype and device."""

    runtime = "torch"
    batch_size = None

    def __init__(self, model: TIOFormer):
        self.model = model.eval()

    @torch.no_grad()
    def __call__(self, range_mm: torch.Tensor, status: torch.Tensor, imu: torch.Tensor, imu_offset: torch.Tensor,
                 impute: preprocess.ImputeState, memory: MemoryState) -> StepOutput:
        return frame_step(self.model, range_mm, status, imu, imu_offset, impute, memory)


class _TracedStep:
    """What the traced runtimes and the numba one share: the host-side part of the frame compiled (estimator.preprocess_kernel)
    into arrays the graph reads, and the StepOutput of the graph's outputs."""

    def _host(self, model: TIOFormer, batch_size: int) -> None:
        from .export import state_names
        from .preprocess_kernel import HostFrame

        _float32(model, self.runtime)
        self.batch_size = _batch(batch_size)
        self.names = state_names(model)
        self.host = HostFrame(model, self.batch_size)

    def _preprocess(self, range_mm: torch.Tensor, status: torch.Tensor, impute: preprocess.ImputeState) -> None:
        self.host(range_mm.numpy(), status.numpy(), impute.prev_filled.numpy(), impute.prev_A.numpy(),
                  impute.has_prev.numpy())

    def _output(self, dp: torch.Tensor, dphi: torch.Tensor, memory, filled: np.ndarray | None = None,
                a: np.ndarray | None = None) -> StepOutput:
        """The StepOutput of the outputs; the next preprocessing state is filled and a (B, 6, 8, 8), arrays of the
        step's own, by default copies of the host's."""
        h = self.host
        filled, a = (h.filled.copy(), h.a.copy()) if filled is None else (filled, a)
        impute = preprocess.ImputeState(torch.from_numpy(filled), torch.from_numpy(a),
                                        torch.ones(self.batch_size, dtype=torch.bool))
        return StepOutput(dp, dphi, None, MemoryState(dict(zip(self.names, memory))), impute)


class TorchScriptStep(_TracedStep):
    """frame_step with its learned part (estimator.step.network_step, export.StepGraph with frame=True: memory
    and previous frame as explicit tensors) a frozen TorchScript trace for `batch_size` envs, freezing folding the
    weights in as constants, and its host part compiled (estimator.preprocess_kernel)."""

    runtime = "torchscript"

    def __init__(self, model: TIOFormer, batch_size: int):
        import warnings

        from .export import StepGraph, step_signature

        self._host(model, batch_size)
        self.geometry, self.masked = model.geometry_encoder is not None, model.config.fusion == "mean_pool"
        args, _, _ = step_signature(model, self.batch_size, frame=True)
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # tracer warnings on shape arithmetic, constant for a fixed batch
            traced = torch.jit.trace(StepGraph(model.eval(), self.names, frame=True), args, check_trace=False)
            self.graph = torch.jit.optimize_for_inference(torch.jit.freeze(traced.eval()))

    @torch.no_grad()
    def __call__(self, range_mm: torch.Tensor, status: torch.Tensor, imu: torch.Tensor, imu_offset: torch.Tensor,
                 impute: preprocess.ImputeState, memory: MemoryState) -> StepOutput:
        self._preprocess(range_mm, status, impute)
        h = self.host
        extra = ((torch.from_numpy(h.features),) if self.geometry else ()) + (
            (torch.from_numpy(h.view_valid),) if self.masked else ())
        out = self.graph(torch.from_numpy(h.x), imu, imu_offset, impute.has_prev, *extra,
                         *(memory[n] for n in self.names))
        return self._output(out[0], out[1], out[2:])


# ONNX tensor element types of the step graph's inputs and outputs, as numpy dtypes.
_ONNX_DTYPES = {"tensor(float)": np.float32, "tensor(bool)": np.bool_, "tensor(int64)": np.int64}


def _bound_array(arg) -> np.ndarray:
    """A host array for a graph input or output `arg` (an onnxruntime NodeArg of fixed shape) to be bound to."""
    if arg.type not in _ONNX_DTYPES or not all(isinstance(d, int) for d in arg.shape):
        raise ValueError(f"the ONNX step graph's {arg.name} is {arg.type} {arg.shape}; expected a fixed shape of "
                         f"one of {sorted(_ONNX_DTYPES)}")
    return np.zeros(arg.shape, dtype=_ONNX_DTYPES[arg.type])


class OnnxStep(_TracedStep):
    """frame_step with its learned part the exported graph (estimator.export with frame=True) in ONNX Runtime, one
    thread, for `batch_size` envs, from estimator.onnx_cache, and its host part compiled
    (estimator.preprocess_kernel)."""

    runtime = "onnx"

    def __init__(self, model: TIOFormer, batch_size: int):
        import onnxruntime as ort

        from .onnx_cache import onnx_session

        _on_cpu(model, self.runtime)
        self._host(model, batch_size)
        self.session = onnx_session(model, self.batch_size, frame=True)
        # Every input and output is bound once to a host array of the graph's fixed shape (IOBinding): the host
        # kernel writes x, geometry and view_valid straight into the arrays the graph reads; a call copies the other
        # arguments (imu, imu_offset, has_prev and the memory, in state_names order) into theirs and the results out
        # of the output arrays, without the per-call feed dict, input validation and output allocation of
        # session.run. The arrays make a step object single-threaded (one per env batch, as StreamingOdometry holds
        # it). The exporter drops the inputs the graph does not read (imu_offset of a model without IMU
        # calibration).
        h = self.host
        graph_inputs = {i.name: i for i in self.session.get_inputs()}
        self._binding = self.session.io_binding()
        for name, array in (("x", h.x), ("geometry", h.features), ("view_valid", h.view_valid)):
            if name in graph_inputs:
                self._binding.bind_cpu_input(name, array)
        copied = ("imu", "imu_offset", "has_prev") + tuple(f"in_{n}" for n in self.names)
        bound = [(k, name, _bound_array(graph_inputs[name])) for k, name in enumerate(copied) if name in graph_inputs]
        for _, name, array in bound:
            self._binding.bind_cpu_input(name, array)
        self._inputs = tuple((k, array) for k, _, array in bound)
        self._outputs = tuple(_bound_array(o) for o in self.session.get_outputs())
        self._output_values = [ort.OrtValue.ortvalue_from_numpy(a) for a in self._outputs]  # alive while bound
        for o, value in zip(self.session.get_outputs(), self._output_values):
            self._binding.bind_ortvalue_output(o.name, value)

    def __call__(self, range_mm: torch.Tensor, status: torch.Tensor, imu: torch.Tensor, imu_offset: torch.Tensor,
                 impute: preprocess.ImputeState, memory: MemoryState) -> StepOutput:
        self._preprocess(range_mm, status, impute)
        args = (imu, imu_offset, impute.has_prev, *(memory[n] for n in self.names))
        for k, array in self._inputs:
            np.copyto(array, args[k].numpy())
        self.session.run_with_iobinding(self._binding)
        out = [torch.from_numpy(a.copy()) for a in self._outputs]
        return self._output(out[0], out[1], out[2:])


class NumbaStep(_TracedStep):
    """frame_step with its learned part the compiled kernel of estimator.network_kernel (the weights packed once
    at construction) for `batch_size` envs, and its host part compiled (estimator.preprocess_kernel), as OnnxStep
    runs them; one call computes every env of the batch."""

    runtime = "numba"

    def __init__(self, model: TIOFormer, batch_size: int):
        from .frame_kernel import odometry_frame
        from .network_kernel import NetworkKernel

        _on_cpu(model, self.runtime)
        self._host(model, batch_size)
        self.kernel = NetworkKernel(model.eval())
        self._frame = odometry_frame
        self._kv_names = tuple(n for n in self.names if n.startswith("kv_"))

    def _state(self, imu: torch.Tensor, imu_offset: torch.Tensor, impute: preprocess.ImputeState,
               memory: MemoryState) -> tuple:
        """The kernel's state arguments from the step's (contiguous numpy views) and new output arrays for the next
        state: a step replaces the state, never mutates it (StreamingOdometry holds the previous one for its
        inactive envs). Returns (inputs, outputs, dp, dphi)."""
        b, c = self.batch_size, np.ascontiguousarray
        kv_in = tuple(c(memory[n].numpy()) for n in self._kv_names)
        kv_out = tuple(np.empty_like(a) for a in kv_in)
        inputs = (c(imu.numpy()), c(imu_offset.numpy()), c(impute.has_prev.numpy()), kv_in,
                  c(memory["n_local"].numpy()), c(memory["n_fifo"].numpy()))
        outputs = (kv_out, np.empty(b, np.int64), np.empty(b, np.int64))
        return inputs, outputs, np.empty((b, 3), np.float32), np.empty((b, 3), np.float32)

    def _memory_output(self, outputs: tuple) -> list[torch.Tensor]:
        kv_out, n_local, n_fifo = outputs
        out = dict(zip(self._kv_names, kv_out), n_local=n_local, n_fifo=n_fifo)
        return [torch.from_numpy(out[n]) for n in self.names]

    def __call__(self, range_mm: torch.Tensor, status: torch.Tensor, imu: torch.Tensor, imu_offset: torch.Tensor,
                 impute: preprocess.ImputeState, memory: MemoryState) -> StepOutput:
        self._preprocess(range_mm, status, impute)
        h = self.host
        (imu_a, offset, has_prev, kv_in, n_local, n_fifo), outputs, dp, dphi = self._state(imu, imu_offset, impute,
                                                                                          memory)
        self.kernel(h.x, imu_a, offset, has_prev, h.features, kv_in, n_local, n_fifo, dp, dphi, *outputs)
        return self._output(torch.from_numpy(dp), torch.from_numpy(dphi), self._memory_output(outputs))

    def arrays(self, impute: preprocess.ImputeState, memory: MemoryState) -> ArrayState:
        """The ArrayState of a torch state (views of its CPU tensors' memory, no copy)."""
        return ArrayState.of(impute, memory, self.names, self._kv_names)

    def advance(self, range_mm: np.ndarray, status: np.ndarray, imu: np.ndarray, imu_offset: np.ndarray,
                state: ArrayState, pos: np.ndarray, quat: np.ndarray, offset64: np.ndarray, gyro: bool,
                frame_dt: float) -> tuple[ArrayState, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """This step and StreamingOdometry's pose update of Eq. 1 (estimator.pose_kernel.advance_poses) in one
        compiled call (estimator.frame_kernel), on numpy arrays throughout: range_mm, status (B, 6, 8, 8), imu (B, 8,
        6) finite and imu_offset (B, 6), float32 C-contiguous; state the streaming state; pos (B, 3), quat (B, 4),
        offset64 (B, 6) float64, gyro, frame_dt [s]. Returns (the next state, in arrays of its own: a step replaces
        the state, never mutates it; the next pos and quat, the model's delta_p and the attitude increment used,
        float64 (B, 3))."""
        h, b = self.host, self.batch_size
        kv_out = tuple(np.empty_like(a) for a in state.kv)
        n_local, n_fifo = np.empty(b, np.int64), np.empty(b, np.int64)
        dp, dphi = np.empty((b, 3), np.float32), np.empty((b, 3), np.float32)
        dp64, pos_out, quat_out, dphi_out = np.empty((b, 3)), np.empty((b, 3)), np.empty((b, 4)), np.empty((b, 3))
        # The next preprocessing state in arrays of its own (the host's are the other runtimes' scratch).
        filled, a = np.empty_like(h.filled), np.empty_like(h.a)
        with self.kernel.one_blas_thread():
            self._frame(h.consts, self.kernel.weights_args, h.x, filled, a, h.view_valid, h.features, range_mm,
                           status, state.prev_filled, state.prev_a, state.has_prev, imu, imu_offset, state.kv,
                           state.n_local, state.n_fifo, pos, quat, offset64, gyro, frame_dt, dp, dphi, kv_out,
                           n_local, n_fifo, dp64, pos_out, quat_out, dphi_out)
        nxt = ArrayState(filled, a, np.ones(b, dtype=bool), kv_out, n_local, n_fifo, state.names, state.kv_names)
        return nxt, pos_out, quat_out, dp64, dphi_out


class ArrayState(NamedTuple):
    """The numba runtime's streaming state in numpy arrays, as StreamingOdometry holds it for that runtime: the
    preprocessing state (prev_filled, prev_a (B, 6, 8, 8) float32, has_prev (B,) bool) and the memory (kv the
    ``kv_<i>`` caches in kv_names order, n_local, n_fifo (B,) int64; names the MemoryState's order). The torch
    states it converts to and from share its memory (CPU tensors, no copy). A NamedTuple: one is made every frame.
    """

    prev_filled: np.ndarray
    prev_a: np.ndarray
    has_prev: np.ndarray
    kv: tuple[np.ndarray, ...]
    n_local: np.ndarray
    n_fifo: np.ndarray
    names: tuple[str, ...]
    kv_names: tuple[str, ...]

    @classmethod
    def of(cls, impute: preprocess.ImputeState, memory: MemoryState, names: tuple[str, ...],
           kv_names: tuple[str, ...]) -> ArrayState:
        empty = np.empty(0)
        return cls(empty, empty, empty, (), empty, empty, names, kv_names).with_impute(impute).with_memory(memory)

    def impute(self) -> preprocess.ImputeState:
        return preprocess.ImputeState(*(torch.from_numpy(a) for a in (self.prev_filled, self.prev_a, self.has_prev)))

    def memory(self) -> MemoryState:
        arrays = dict(zip(self.kv_names, self.kv), n_local=self.n_local, n_fifo=self.n_fifo)
        return MemoryState({n: torch.from_numpy(arrays[n]) for n in self.names})

    def with_impute(self, impute: preprocess.ImputeState) -> ArrayState:
        c = np.ascontiguousarray
        return self._replace(prev_filled=c(impute.prev_filled.numpy()), prev_a=c(impute.prev_A.numpy()),
                             has_prev=c(impute.has_prev.numpy()))

    def with_memory(self, memory: MemoryState) -> ArrayState:
        c = np.ascontiguousarray
        return self._replace(kv=tuple(c(memory[n].numpy()) for n in self.kv_names),
                             n_local=c(memory["n_local"].numpy()), n_fifo=c(memory["n_fifo"].numpy()))


def model_step(model: TIOFormer, batch_size: int = 1, runtime: str = "torch") -> ModelStep:
    """The ModelStep of `model` in `runtime` (one of RUNTIMES, module docstring) for `batch_size` envs; ValueError
    for another runtime or a model the runtime cannot run."""
    if not isinstance(model, TIOFormer):
        raise ValueError(f"model must be a TIOFormer, got {type(model).__name__}")
    if runtime == "auto":
        runtime = fastest_runtime(model)
    if runtime == "torch":
        return TorchStep(model)
    if runtime == "torchscript":
        return TorchScriptStep(model, batch_size)
    if runtime == "onnx":
        return OnnxStep(model, batch_size)
    if runtime == "numba":
        return NumbaStep(model, batch_size)
    raise ValueError(f"runtime={runtime!r}; expected one of {RUNTIMES}")
