"""The per-frame model step behind one protocol: every runtime is an estimator.ModelStep with the same inputs
and outputs and the eager step's numbers; estimator.export and estimator.streaming import the step module, not
each other."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from estimator import ModelStep, StepOutput, StreamingOdometry, model_step
from estimator import preprocess
from estimator.runtimes import RUNTIMES
from estimator.step import frame_step
from test_streaming import frames, small_model

torch.set_num_threads(1)


def _stream(step: ModelStep, model, b: int = 2, t: int = 12) -> list[StepOutput]:
    """`t` frames of `frames(b, t)` through `step` from an empty state, the IMU offsets of frame 0's window."""
    r, s, imu = (torch.from_numpy(np.ascontiguousarray(a)).float() for a in frames(b, t, seed=5))
    impute, memory = preprocess.init_state(b), model.init_state(b)
    offset = torch.zeros(b, 6)
    outs = []
    for k in range(t):
        out = step(r[k], s[k], imu[k], offset, impute, memory)
        impute, memory = out.impute, out.memory
        outs.append(out)
    return outs


@pytest.mark.parametrize("cfg", [dict(imu_calibration="at_rest"), dict(geometry="range_flow_gated")])
@pytest.mark.parametrize("runtime", [r for r in RUNTIMES if r != "auto"])  # auto: tests/test_network_kernel.py
def test_every_runtime_is_a_model_step_with_the_eager_numbers(runtime, cfg):
    if runtime == "onnx":
        pytest.importorskip("onnxruntime")
    model = small_model(**cfg)
    step = model_step(model, batch_size=2, runtime=runtime)
    assert isinstance(step, ModelStep) and step.runtime == runtime
    assert step.batch_size == (None if runtime == "torch" else 2)
    eager = _stream(lambda *a: frame_step(model, *a), model)
    got = _stream(step, model)
    assert all(isinstance(o, StepOutput) for o in got)
    assert not eager[0].delta_p.any() and eager[-1].delta_p.abs().max() > 1e-4  # frame 0 fills; then it moves
    for e, g in zip(eager, got):
        torch.testing.assert_close(g.delta_p, e.delta_p, rtol=0, atol=1e-5)
        torch.testing.assert_close(g.delta_phi, e.delta_phi, rtol=0, atol=1e-5)
        torch.testing.assert_close(g.impute.prev_filled, e.impute.prev_filled, rtol=0, atol=1e-5)
        assert torch.equal(g.impute.has_prev, e.impute.has_prev)
        for name in e.memory.names():
            torch.testing.assert_close(g.memory[name], e.memory[name], rtol=0, atol=1e-4)
        assert (g.view_attn is None) == (runtime != "torch")


def test_streaming_odometry_runs_the_model_step_of_its_runtime():
    odo = StreamingOdometry(small_model(), num_envs=3, runtime="torchscript")
    assert isinstance(odo.model_step, ModelStep) and (odo.model_step.runtime, odo.model_step.batch_size) == (
        "torchscript", 3)


@pytest.mark.parametrize("runtime", ["torchscript", "onnx", "numba"])
def test_a_traced_runtime_refuses_a_float64_model_naming_the_eager_one(runtime):
    with pytest.raises(ValueError, match=f"the {runtime} runtime needs a float32 model.*runtime='torch'"):
        model_step(small_model().double(), 1, runtime)
    with pytest.raises(ValueError, match="runtime='tensorrt'"):
        model_step(small_model(), 1, "tensorrt")
    with pytest.raises(ValueError, match="batch_size=0"):
        model_step(small_model(), 0, runtime)


def test_export_and_streaming_import_the_step_module_not_each_other():
    code = ("import sys, importlib\n"
            "for m, other in (('estimator.export', 'estimator.streaming'), ('estimator.streaming', 'estimator.export')):\n"
            "    for k in [k for k in sys.modules if k.startswith('estimator')]:\n"
            "        del sys.modules[k]\n"
            "    importlib.import_module(m)\n"
            "    assert 'estimator.step' in sys.modules and other not in sys.modules, (m, other)\n")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).resolve().parent.parent, timeout=120)
