"""TIO-Former checkpoints: atomic save, safe load (torch.load(weights_only=True)), the shipped model.

File content (a plain dict, loadable without unpickling code): format, version, config (the
TIOFormerConfig as a plain dict), state_dict, extra (JSON-like metadata from the caller: training figures,
dataset, seed).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import torch

from .model import TIOFormer, TIOFormerConfig

FORMAT = "tio-gym/tio_former"
VERSION = 1
CHECKPOINT_DIR = Path(__file__).resolve().parent / "checkpoints"
# The shipped tio_former.pt, the `flight` recipe's (tio_gym/recipes.py): the paper's model fed IMU windows
# calibrated at rest (estimator.imu_calibration), a value projection per view, and the gated range-flow
# geometry path (estimator/range_flow.py).
PRETRAINED_CONFIG = TIOFormerConfig(imu_calibration="at_rest", view_values="per_view", geometry="range_flow_gated")
_PLAIN = (str, int, float, bool, type(None))


def _check_plain(value, where: str) -> None:
    """Raise ValueError unless value is made of dict/list/tuple/str/number/bool/None/tensor only."""
    if isinstance(value, _PLAIN) or isinstance(value, torch.Tensor):
        return
    if isinstance(value, dict):
        for k, v in value.items():
            if not isinstance(k, (str, int)):
                raise ValueError(f"{where} has a non-string key {k!r}")
            _check_plain(v, f"{where}[{k!r}]")
        return
    if isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            _check_plain(v, f"{where}[{i}]")
        return
    raise ValueError(f"{where} holds a {type(value).__name__}; checkpoints take only plain data and tensors")


def save_checkpoint(path, model: TIOFormer, extra: dict | None = None) -> Path:
    """Write model (config + weights) and `extra` to path atomically (temporary file + os.replace)."""
    if not isinstance(model, TIOFormer):
        raise ValueError(f"save_checkpoint needs a TIOFormer, got {type(model).__name__}")
    extra = {} if extra is None else extra
    if not isinstance(extra, dict):
        raise ValueError(f"extra must be a dict, got {type(extra).__name__}")
    _check_plain(extra, "extra")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": FORMAT,
        "version": VERSION,
        "config": model.config.to_dict(),
        "state_dict": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
        "extra": extra,
    }
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(payload, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    return path


def load_checkpoint(path, map_location="cpu") -> tuple[TIOFormer, dict]:
    """(model in eval mode, extra) from a checkpoint written by save_checkpoint.

    FileNotFoundError if absent; ValueError for an unreadable file, another format, an invalid config or
    weights that do not match the config.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # torch raises several types for truncated or foreign files
        raise ValueError(f"checkpoint {path} is not a readable torch file ({type(e).__name__}: {e})") from e
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise ValueError(f"checkpoint {path} is not a {FORMAT} checkpoint")
    if payload.get("version") != VERSION:
        raise ValueError(f"checkpoint {path} has version {payload.get('version')}, expected {VERSION}")
    for key in ("config", "state_dict"):
        if not isinstance(payload.get(key), dict):
            raise ValueError(f"checkpoint {path} lacks its {key!r} dict")
    try:
        config = TIOFormerConfig.from_dict(payload["config"])
    except (TypeError, ValueError) as e:
        raise ValueError(f"checkpoint {path} has an invalid config: {e}") from e
    model = TIOFormer(config)
    state = payload["state_dict"]
    want = model.state_dict()
    missing, unexpected = sorted(set(want) - set(state)), sorted(set(state) - set(want))
    bad = sorted(k for k in set(want) & set(state) if tuple(want[k].shape) != tuple(state[k].shape))
    if missing or unexpected or bad:
        raise ValueError(
            f"checkpoint {path} weights do not match its config: missing {missing[:5]}, unexpected "
            f"{unexpected[:5]}, wrong shape {bad[:5]}"
        )
    model.load_state_dict(state)
    return model.eval(), payload.get("extra", {})


def load_pretrained(name: str = "tio_former", expected_config: TIOFormerConfig | None = None) -> TIOFormer:
    """The checkpoint shipped in the repo, estimator/checkpoints/<name>.pt, in eval mode on the CPU.

    Its architecture is checked against `expected_config` (default: PRETRAINED_CONFIG for the shipped
    ``tio_former``, no check for other names); a mismatch raises ValueError.
    """
    path = CHECKPOINT_DIR / f"{name}.pt"
    if not path.is_file():
        raise FileNotFoundError(
            f"no pretrained estimator {name!r}: {path} is missing; train one with `tio-gym train-estimator` "
            f"(or estimator.train) and save it there"
        )
    model = load_checkpoint(path)[0]
    if expected_config is None and name == "tio_former":
        expected_config = PRETRAINED_CONFIG
    if expected_config is not None and model.config != expected_config:
        diff = {k: v for k, v in model.config.to_dict().items() if expected_config.to_dict().get(k) != v}
        raise ValueError(f"pretrained estimator {name!r} ({path}) has config {diff}, expected "
                         f"{ {k: expected_config.to_dict()[k] for k in diff} }")
    return model
