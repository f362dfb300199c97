"""Training recipes: the runs, in order, that make a variant's checkpoint from scratch
(`tio-gym train-estimator --recipe NAME --variant V`).

A recipe is a sequence of stages; stage k + 1 starts from stage k's best checkpoint (fine-tuning). Each stage
trains in OUT/stage<k>/<variant>/; a stage whose run there records all of its epochs is not trained again, and
`resume=True` continues the unfinished stage from its last.pt, so an interrupted recipe goes on where it stopped.

- ``paper``: one run with the paper's objective (estimator.losses.LossConfig) on windows of 64 increments.
- ``flight``: that run for 8 epochs, with the gated range-flow geometry (TIOFormerConfig.geometry
  "range_flow_gated": the solve's token and its translation blended into the head's) for the variants that
  read the ToF, then 2 epochs on windows of 192 increments (12.8 s, about the 4-7 m test segments at the
  flights' 0.33 m/s) with L_mh^p over horizons up to 128 frames at weight 0.2. The error that ends a test segment
  is carried by residuals slower than 1 s (on the 64-window model, increments with their residual's 1 s moving
  average removed integrate to 0.016 m of its 0.443 m ATE on every third test flight of the paper preset's
  flight collection); the paper's horizons (4-32 frames) at weight 0.02 leave them to L_step, which scores
  frames one by one. The epochs are sized for the recipe's training data (Recipe.collection: five paper preset
  collections, 28,700 s of training flights, at error scales 1, 1, 0.7, 1.4 and 2 of the flight preset's, so that
  the model meets sensor errors on both sides of the ones it is evaluated at: docs/RESULTS.md's sensor-model rows
  give the TIO-Former's ATE under each).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tio_gym.training import VARIANTS, plain, train_variant


@dataclass(frozen=True)
class Stage:
    """One run of a recipe (tio_gym.training.train_variant's arguments of the same names).

    Attributes:
        epochs: epochs of the run.
        window: increments per training and validation window [frames].
        lr: peak AdamW learning rate; None: the variant's (Variant.lr).
        aux_start, aux_full: the auxiliary loss terms' curriculum (fractions of the run's steps).
        horizons_p, w_mh_p: L_mh^p's horizons [frames] and weight; None: the paper's.
    """

    epochs: int
    window: int = 64
    lr: float | None = None
    aux_start: float = 0.35
    aux_full: float = 0.65
    horizons_p: tuple[int, ...] | None = None
    w_mh_p: float | None = None

    def __post_init__(self) -> None:
        if self.epochs < 1 or self.window < 1:
            raise ValueError(f"Stage epochs={self.epochs} and window={self.window} must be >= 1")


@dataclass(frozen=True)
class Recipe:
    """A named sequence of stages; ``geometry`` is TIOFormerConfig.geometry for the variants that read the ToF
    (None: each variant's own); ``collection`` the `tio-gym collect` commands whose folders, given together
    as --data, are the data the stages' epochs are sized for (empty: any dataset)."""

    name: str
    stages: tuple[Stage, ...]
    geometry: str | None = None
    collection: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not self.stages:
            raise ValueError(f"recipe {self.name!r} has no stage")

    @property
    def folders(self) -> tuple[str, ...]:
        """The dataset folders its collection commands write (their --out), in order."""
        return tuple(line.rsplit(" --out ", 1)[1] for line in self.collection)


RECIPES: dict[str, Recipe] = {r.name: r for r in (
    Recipe("paper", (Stage(30),)),
    Recipe("flight", (Stage(8), Stage(2, window=192, lr=1e-4, aux_start=0.0, aux_full=0.0,
                                      horizons_p=(8, 16, 32, 64, 128), w_mh_p=0.2)), geometry="range_flow_gated",
           collection=tuple(f"tio-gym collect --preset paper --workers 2 {a}" for a in (
               "--realism flight --out data/flight",
               "--realism flight --seed 500 --out data/flight_s500",
               "--realism flight:0.7 --seed 2000 --out data/flight_x0.7",
               "--realism flight:1.4 --seed 2500 --out data/flight_x1.4",
               "--realism flight:2 --seed 250 --out data/flight_x2"))),
)}


def _complete(stage_dir: Path, variant: str, epochs: int) -> bool:
    """Whether a stage's run folder records all of its epochs (its last.pt and summary)."""
    run = stage_dir / variant
    if not (run / "last.pt").is_file() or not (run / "train_summary.json").is_file():
        return False
    return json.loads((run / "train_summary.json").read_text()).get("epochs_run", 0) >= epochs


def train_recipe(recipe: str, variant: str, data: str | os.PathLike | list[str | os.PathLike],
                 out_dir: str | os.PathLike, seed: int = 0, resume: bool = False, ship: bool = False,
                 ship_to: str | os.PathLike | None = None, progress: bool = True,
                 max_steps_per_epoch: int | None = None, threads: int = 2,
                 cnn_channels: tuple[int, int, int] | None = None) -> dict[str, Any]:
    """Run the stages of `recipe` for `variant` (module docstring); returns the last stage's summary (its
    ``recipe``: name, stage and stage count). ship / ship_to: the last stage's best checkpoint (train_variant).
    cnn_channels: f_D's convolution widths for every stage (train_variant; default: the variant's own)."""
    if recipe not in RECIPES:
        raise ValueError(f"unknown recipe {recipe!r}; expected one of {', '.join(RECIPES)}")
    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; expected one of {', '.join(VARIANTS)}")
    r = RECIPES[recipe]
    geometry = r.geometry if VARIANTS[variant].model.inputs != "imu_only" else None
    init: Path | None = None
    for k, stage in enumerate(r.stages, start=1):
        stage_dir = Path(out_dir) / f"stage{k}"
        last = k == len(r.stages)
        # A complete stage resumes with no epoch left: its summary without training again.
        summary = train_variant(
            variant, data, stage_dir, stage.epochs, seed=seed,
            resume=(resume and (stage_dir / variant / "last.pt").is_file()) or _complete(stage_dir, variant, stage.epochs),
            ship=ship and last, ship_to=ship_to if last else None, progress=progress,
            max_steps_per_epoch=max_steps_per_epoch, threads=threads, aux_start=stage.aux_start,
            aux_full=stage.aux_full, init=init, lr=stage.lr, window=stage.window, geometry=geometry,
            horizons_p=stage.horizons_p, w_mh_p=stage.w_mh_p, cnn_channels=cnn_channels,
            recipe={"name": recipe, "stage": k, "stages": len(r.stages)})
        best = Path(summary["best_path"])
        # The next stage's train_variant reads the lineage of its init checkpoint from <best>.train.json.
        tmp = best.with_suffix(".train.json.tmp")
        tmp.write_text(json.dumps(plain(summary), indent=1))
        os.replace(tmp, best.with_suffix(".train.json"))
        init = best
    return summary
