"""TIO-Former streaming ToF-inertial odometry: preprocessing, model, bounded memory, streaming, checkpoints.

The public names below load on first use (PEP 562), so that the numpy modules the envs import on every
physics step (estimator.rotations, estimator.constants) do not bring torch with them.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

# Public name -> the module that defines it.
_PUBLIC = {
    "Estimate": "streaming",
    "ModelStep": "step",
    "StepOutput": "step",
    "StreamingOdometry": "streaming",
    "TIOFormer": "model",
    "TIOFormerConfig": "model",
    "imu_rest_offset": "imu_calibration",
    "load_checkpoint": "checkpoint",
    "load_pretrained": "checkpoint",
    "model_step": "runtimes",
    "save_checkpoint": "checkpoint",
}
__all__ = [
    "Estimate",
    "ModelStep",
    "StepOutput",
    "StreamingOdometry",
    "TIOFormer",
    "TIOFormerConfig",
    "imu_rest_offset",
    "load_checkpoint",
    "load_pretrained",
    "model_step",
    "save_checkpoint",
]

if TYPE_CHECKING:
    from .checkpoint import load_checkpoint, load_pretrained, save_checkpoint
    from .imu_calibration import imu_rest_offset
    from .model import TIOFormer, TIOFormerConfig
    from .runtimes import model_step
    from .step import ModelStep, StepOutput
    from .streaming import Estimate, StreamingOdometry


def __getattr__(name: str) -> Any:
    if name not in _PUBLIC:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{_PUBLIC[name]}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
