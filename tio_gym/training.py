"""The estimator variants the harness trains, the dataset splits they read, and training one of them
(`tio-gym train-estimator`); tio_gym.evaluation scores them, tio_gym.model_card describes them."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import h5py
import numpy as np

from estimator.data import FlightSequence
from estimator.imu_calibration import imu_rest_offset
from estimator.losses import LossConfig
from estimator.model import TIOFormerConfig
from tio_gym.dataset import DatasetError, read_attrs, split_files
from tio_gym.ship import ESTIMATOR_SHIP_DIR, ship_dir


@dataclass(frozen=True)
class Variant:
    """A named estimator to train: its model configuration and whether training augments the ToF."""

    name: str
    label: str  # its name in tables
    model: TIOFormerConfig
    augment: bool = True
    # Peak AdamW learning rate of the variant's recipe. At 1e-3 the ToF path of the models with the view
    # Transformer collapses to a constant output within the first few hundred steps (a model trained on ToF
    # alone predicts the mean motion; a fused one ignores its ToF); at 3e-4 it learns.
    lr: float = 3e-4


# The paper's method, its baselines (Table I) and the ablations the stress sweeps need.
# Every variant that reads the IMU takes it calibrated at rest (estimator.imu_calibration). The
# cross-attention variants give each view its own value projection (TIOFormerConfig.view_values): with
# Eq. 5's shared W_V the fused feature carries no direction of the ToF's motion and the model does not learn
# to use it. The shipped checkpoints' own configurations travel in their files (PRETRAINED_CONFIG).
_CAL = dict(imu_calibration="at_rest")
_ATTN = dict(view_values="per_view")
VARIANTS: dict[str, Variant] = {v.name: v for v in (
    Variant("tio_former", "TIO-Former", TIOFormerConfig(**_CAL, **_ATTN)),
    Variant("naive", "Naive ToF+IMU", TIOFormerConfig(fusion="concat", memory="none", **_CAL)),
    Variant("imu_only", "IMU-only (learned)", TIOFormerConfig(inputs="imu_only", **_CAL)),
    Variant("tof_only", "ToF-only", TIOFormerConfig(inputs="tof_only", **_ATTN)),
    Variant("concat", "TIO-Former, concat fusion", TIOFormerConfig(fusion="concat", **_CAL)),
    Variant("no_aug", "TIO-Former, no augmentation", TIOFormerConfig(**_CAL, **_ATTN), augment=False),
    Variant("concat_no_aug", "TIO-Former, concat fusion, no augmentation", TIOFormerConfig(fusion="concat", **_CAL),
            augment=False),
    Variant("memoryless", "TIO-Former, memoryless", TIOFormerConfig(memory="none", **_CAL, **_ATTN)),
)}


def _read_frames(path: Path) -> FlightSequence:
    """The 15 Hz part of one sequence file, as the estimator consumes it, with the flight's at-rest IMU
    offsets from the raw stream's still start-up samples (t <= 0, SimConfig.rest_s)."""
    attrs = read_attrs(path)
    if attrs.get("ground_truth") == "none":
        raise DatasetError(f"{path}: the flight has no ground truth (imported without --pose-topic); the estimator "
                           "harness needs the true poses to train on or to score against")
    try:
        with h5py.File(path, "r") as f:
            g = f["frames"]
            n_rest = int(np.searchsorted(f["imu/t"][()], 1e-9, side="right"))  # the stream is time-ordered
            if n_rest == 0:
                raise DatasetError(f"{path}: the IMU stream has no sample at or before frame 0 (t <= 0)")
            rest_imu = np.concatenate([f["imu/gyro"][:n_rest], f["imu/acc"][:n_rest]], axis=1)
            if not np.isfinite(rest_imu).all():
                raise DatasetError(f"{path}: the IMU samples before frame 0 hold non-finite values")
            seq = FlightSequence(
                range_mm=g["range_mm"][()], status=g["status"][()], imu=g["imu"][()], pos=g["pos"][()],
                quat=g["quat"][()], vel=g["vel"][()], name=path.stem, scene=str(attrs["scene"]),
                trajectory=str(attrs["trajectory"]), imu_offset=imu_rest_offset(rest_imu), t=g["t"][()])
    except (OSError, KeyError) as e:
        raise DatasetError(f"{path}: cannot read the frames ({e})") from None
    return seq


def load_split(folder: str | os.PathLike, split: str) -> list[FlightSequence]:
    """Every flight of one split of a dataset folder."""
    return [_read_frames(p) for p in split_files(folder, split)]


def still_period_s(folder: str | os.PathLike) -> float:
    """The still period before frame 0 [s] (SimConfig.rest_s) of a dataset's first train flight: minus the
    time of its first raw IMU sample."""
    files = split_files(folder, "train")
    if not files:
        raise ValueError(f"{folder}: no train flight")
    try:
        with h5py.File(files[0], "r") as f:
            return float(-f["imu/t"][0])
    except (OSError, KeyError) as e:
        raise DatasetError(f"{files[0]}: cannot read the IMU stream ({e})") from None


def _loss_config(horizons_p: Sequence[int] | None, w_mh_p: float | None) -> LossConfig:
    """The paper's objective with the given L_mh^p horizons [frames] and weight where not None."""
    changes: dict[str, Any] = {}
    if horizons_p is not None:
        changes["horizons_p"] = tuple(int(h) for h in horizons_p)
    if w_mh_p is not None:
        changes["w_mh_p"] = float(w_mh_p)
    return LossConfig(**changes)


def train_variant(variant: str, data: str | os.PathLike | list[str | os.PathLike], out_dir: str | os.PathLike, epochs: int,
                  seed: int = 0, resume: bool = False, ship: bool = False,
                  ship_to: str | os.PathLike | None = None, progress: bool = True,
                  max_steps_per_epoch: int | None = None, threads: int = 2, aux_start: float = 0.35,
                  aux_full: float = 0.65, init: str | os.PathLike | None = None, lr: float | None = None,
                  imu_calibration: str | None = None, warm_start: str | os.PathLike | None = None,
                  window: int = 64, geometry: str | None = None, horizons_p: Sequence[int] | None = None,
                  w_mh_p: float | None = None, memory: str | None = None,
                  cnn_channels: Sequence[int] | None = None,
                  recipe: dict[str, Any] | None = None) -> dict[str, Any]:
    """Train one named variant on a dataset's train split (validating on val); optionally ship the best
    checkpoint as <variant>.pt with the training summary <variant>.train.json beside it.

    ship: into the source checkout's estimator/checkpoints (tio_gym.ship; ValueError, before training, for an
    installed package); ship_to: into this folder instead (implies ship).

    data: one dataset folder, or several whose train splits (and val splits) are pooled.
    aux_start / aux_full: the curriculum of the auxiliary loss terms (TrainConfig.aux_start_frac /
    aux_full_frac); 1 and 1 train on L_step alone (the paper's single-step ablation).
    init: a checkpoint of the same architecture to start from (fine-tuning), recorded in the summary.
    lr: peak AdamW learning rate (TrainConfig.lr); None: the variant's recipe (Variant.lr).
    imu_calibration: TIOFormerConfig.imu_calibration for this run (default: the variant's own); an init
    checkpoint may differ in it.
    warm_start: a checkpoint of any variant whose tensors that match this one's in name and shape start the
    run (estimator.train.warm_start), recorded in the summary with the first 12 hex digits of its SHA-256.
    window: increments per training (and validation) window [frames] (TrainConfig.window).
    geometry: TIOFormerConfig.geometry for this run (default: the variant's own).
    horizons_p, w_mh_p: horizons [frames] and weight of L_mh^p (estimator.losses.LossConfig; None: the paper's).
    memory: TIOFormerConfig.memory for this run (default: the variant's own).
    cnn_channels: TIOFormerConfig.cnn_channels, f_D's three convolution widths, for this run (default: the
    variant's own).
    recipe: the run's place in a recipe (tio_gym.recipes: name, stage, stages), recorded in the summary."""
    from estimator.train import TrainConfig, train

    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; expected one of {', '.join(VARIANTS)}")
    if warm_start is not None and not Path(warm_start).is_file():
        raise ValueError(f"warm start checkpoint {warm_start} is not a file")
    dest = ship_dir(ESTIMATOR_SHIP_DIR, ship_to) if ship or ship_to is not None else None
    v = VARIANTS[variant]
    folders = [data] if isinstance(data, (str, os.PathLike)) else list(data)
    if not folders:
        raise ValueError("train_variant needs at least one dataset folder")
    train_seqs = [s for f in folders for s in load_split(f, "train")]
    val_seqs = [s for f in folders for s in load_split(f, "val")]
    cfg = TrainConfig(epochs=epochs, seed=seed, augment=v.augment, num_threads=threads, select_by="ate_p",
                      max_steps_per_epoch=max_steps_per_epoch, aux_start_frac=aux_start, aux_full_frac=aux_full,
                      lr=v.lr if lr is None else lr,
                      window=window, loss=_loss_config(horizons_p, w_mh_p))
    out = Path(out_dir) / variant
    # The summary of the run that made the init checkpoint, read now (shipping overwrites it), so the model
    # card can list every run behind a fine-tuned checkpoint.
    init_info = None if init is None else Path(init).with_suffix(".train.json")
    init_from = None
    if init_info is not None and init_info.is_file():
        init_from = {k: v for k, v in json.loads(init_info.read_text()).items() if k != "history"}
    model_config = v.model if imu_calibration is None else dataclasses.replace(v.model, imu_calibration=imu_calibration)
    if geometry is not None:
        model_config = dataclasses.replace(model_config, geometry=geometry)
    if memory is not None:
        model_config = dataclasses.replace(model_config, memory=memory)
    if cnn_channels is not None:
        model_config = dataclasses.replace(model_config, cnn_channels=tuple(int(c) for c in cnn_channels))
    t0 = time.perf_counter()
    warm_sha = None if warm_start is None else hashlib.sha256(Path(warm_start).read_bytes()).hexdigest()[:12]
    summary = train(model_config, train_seqs, val_seqs, out, cfg, progress=progress, resume=resume, init_checkpoint=init,
                    warm_start_checkpoint=warm_start)
    summary = {"variant": variant, "data": " ".join(str(f) for f in folders), "train_flights": len(train_seqs),
               "val_flights": len(val_seqs), "wall_s": time.perf_counter() - t0,
               "rest_s": {str(f): round(still_period_s(f), 6) for f in folders},
               "init": None if init is None else str(init), "init_from": init_from,
               "warm_start_from": None if warm_start is None else {"path": str(warm_start), "sha256": warm_sha},
               "resumed": bool(resume), "recipe": recipe, **summary}
    if dest is not None:
        dest.mkdir(parents=True, exist_ok=True)
        tmp = dest / f".{variant}.pt.tmp"
        shutil.copyfile(summary["best_path"], tmp)
        os.replace(tmp, dest / f"{variant}.pt")
        (dest / f"{variant}.train.json").write_text(json.dumps(plain(summary), indent=1))
    return summary


def plain(obj: Any) -> Any:
    """A JSON-ready copy of a summary or report: numpy scalars, paths, tuples and dataclasses as plain values."""
    if isinstance(obj, dict):
        return {str(k): plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [plain(v) for v in obj]
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    if dataclasses.is_dataclass(obj):
        return plain(dataclasses.asdict(obj))
    return obj
