"""TIO-Former streaming ToF-inertial odometry: preprocessing, model, bounded memory, streaming, checkpoints."""

from .checkpoint import load_checkpoint, load_pretrained, save_checkpoint
from .model import TIOFormer, TIOFormerConfig
from .streaming import Estimate, StreamingOdometry

__all__ = [
    "Estimate",
    "StreamingOdometry",
    "TIOFormer",
    "TIOFormerConfig",
    "load_checkpoint",
    "load_pretrained",
    "save_checkpoint",
]
