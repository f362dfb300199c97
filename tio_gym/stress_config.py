"""What a `tio-gym stress` sweep is (tio_gym.stress runs it, tio_gym.stress_report reports it): its
configuration (`StressConfig`, the named presets, a YAML sweep file over one), the unit it is cut into (`Cell`)
and the names both share."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from envs.degradation import PIXEL_LOSS_MODES, VIEW_LOSS_MODES, parse_degradation
from envs.realism import DEFAULT_REALISM
from envs.scenes import SCENE_NAMES
from envs.state_source import (DEFAULT_ESTIMATOR_ROTATION, DEFAULT_ESTIMATOR_RUNTIME, ESTIMATOR_ROTATIONS,
                                ESTIMATOR_RUNTIMES)
from estimator.checkpoint import CHECKPOINT_DIR
from tio_gym.training import VARIANTS

ATTENTION_MIN_SPEED_M_S = 0.1  # m/s, frames slower than this have no meaningful direction of motion
CLOSED_ENV_ID = "tio_gym/Waypoints-v0"
EXPERIMENTS = ("views", "pixels", "closed", "attention", "sensors")
REFERENCE_SOURCES = ("ground_truth", "imu_only")  # closed-loop state sources that need no checkpoint
# The open-loop references beside zero motion: the learned IMU-only model, the level a fused model falls back
# towards when it loses its ToF (run when the checkpoint folder holds it).
IMU_REFERENCE = "imu_only"
# The sensors experiment's folders: the test paths of the default collection (`collect --preset paper`, seed 0,
# the test split of data/flight) recorded under sensor models the flight recipe does not train on, each with
# the command that records it: the flight preset's errors scaled 0x, 0.5x and 2x, its flights with every noise
# source off, and the datasheet preset (issue card: within 1.5x of the nominal ATE on each).
SENSOR_COLLECTIONS: dict[str, str] = {
    f"data/paper-{suffix}-test": f"tio-gym collect --preset paper {options} --split test"
    for suffix, options in (("flightx0", "--realism flight:0"), ("flightx0.5", "--realism flight:0.5"),
                            ("flightx2", "--realism flight:2"), ("nonoise", "--no-noise"),
                            ("datasheet", "--realism datasheet"))}


def _tuple(value: Any, name: str) -> tuple:
    if isinstance(value, (str, bytes)) or not hasattr(value, "__iter__"):
        raise ValueError(f"stress config {name}={value!r}: expected a list")
    return tuple(value)


@dataclass(frozen=True)
class StressConfig:
    """What `tio-gym stress` sweeps; an empty list (or attention_variant "") turns an experiment off.

    Attributes:
        data: dataset folder whose test split gives the open-loop segments.
        checkpoints: folder of the estimator checkpoints (<variant>.pt); default the shipped ones.
        seeds: degradation / episode seeds; every figure is a mean and std over them.
        view_counts: numbers K of lost views (1..6); view_modes: persistent | random | burst.
        view_variants: checkpoints compared under view loss (the paper: cross-attention, concat).
        pixel_ratios: missing-pixel fractions RHO in (0, 1]; pixel_mode: discrete | patch | burst.
        pixel_variants: checkpoints compared under missing pixels (augmented against not, per fusion).
        max_segments: open loop on at most this many test segments, evenly spaced (None = all).
        scenes: closed-loop scenes.
        closed_degradations: degradation strings flown closed loop ("" = clean). The default's black and glass
            already return next to nothing (envs/materials.py), white_paint is the scenes' walls.
        closed_episodes: episodes per scene, degradation and seed (episode k of seed s: reset seed 1000 s + k).
        closed_variant: the checkpoint the closed-loop estimator runs.
        closed_references: state sources flown clean beside it (ground_truth: the ceiling, imu_only: the floor).
        closed_max_steps: frames per closed-loop episode (None = the env's default).
        closed_reference_shaping: the follower's velocity commands go through the onboard loop's reference
            shaper (envs.onboard.ActionConfig.reference_shaping), as `tio-gym fly --reference-shaping` flies it.
        closed_runtime: the closed-loop estimator's runtime (envs.flights.FlightConfig.estimator_runtime).
        closed_rotation: where the closed-loop estimator's attitude comes from (envs.flights.FlightConfig.
            estimator_rotation; the envs' default, the calibrated gyro's, or the model's).
        attention_variant: the checkpoint whose view attention is mapped ("" = off; needs cross-attention).
        closed_realism: the closed-loop envs' sensing realism (envs.realism).
        sensor_data: dataset folders whose test splits hold data's test paths under other sensor models.
        sensor_variants: checkpoints evaluated on them.
    """

    data: str = "data/flight"
    checkpoints: str = str(CHECKPOINT_DIR)
    seeds: tuple[int, ...] = (0, 1, 2)
    view_counts: tuple[int, ...] = (1, 2, 3, 4, 5)
    view_modes: tuple[str, ...] = VIEW_LOSS_MODES
    view_variants: tuple[str, ...] = ("tio_former", "concat")
    pixel_ratios: tuple[float, ...] = (0.1, 0.3, 0.5, 0.7)
    pixel_mode: str = "discrete"
    pixel_variants: tuple[str, ...] = ("tio_former", "no_aug", "concat", "concat_no_aug")
    max_segments: int | None = None
    scenes: tuple[str, ...] = ("corridor", "office", "pantry", "meeting_room")
    closed_degradations: tuple[str, ...] = ("", "view_loss=1:persistent", "view_loss=3:random",
                                            "pixel_loss=0.3:patch", "pixel_loss=0.5:burst", "range_noise=0.02",
                                            "no_return=black+glass", "no_return=white_paint")
    closed_episodes: int = 2
    closed_variant: str = "tio_former"
    closed_references: tuple[str, ...] = REFERENCE_SOURCES
    closed_max_steps: int | None = None
    closed_reference_shaping: bool = True
    closed_runtime: str = DEFAULT_ESTIMATOR_RUNTIME
    closed_rotation: str = DEFAULT_ESTIMATOR_ROTATION
    attention_variant: str = "tio_former"
    closed_realism: str = DEFAULT_REALISM
    sensor_data: tuple[str, ...] = tuple(SENSOR_COLLECTIONS)
    sensor_variants: tuple[str, ...] = ("tio_former",)

    def __post_init__(self) -> None:
        for name in ("seeds", "view_counts", "view_modes", "view_variants", "pixel_ratios", "pixel_variants",
                     "scenes", "closed_degradations", "closed_references", "sensor_data", "sensor_variants"):
            object.__setattr__(self, name, _tuple(getattr(self, name), name))
        if not self.seeds or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in self.seeds):
            raise ValueError(f"stress config seeds={list(self.seeds)}: expected at least one integer >= 0")
        if len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"stress config seeds={list(self.seeds)}: repeated seed")
        for k in self.view_counts:
            if isinstance(k, bool) or not isinstance(k, int) or not 1 <= k <= 6:
                raise ValueError(f"stress config view_counts: {k!r} is not a number of lost views in 1..6")
        _choices("view_modes", self.view_modes, VIEW_LOSS_MODES)
        if self.pixel_mode not in PIXEL_LOSS_MODES:
            raise ValueError(f"stress config pixel_mode={self.pixel_mode!r}; expected one of {PIXEL_LOSS_MODES}")
        for r in self.pixel_ratios:
            if isinstance(r, bool) or not isinstance(r, (int, float)) or not 0.0 < r <= 1.0:
                raise ValueError(f"stress config pixel_ratios: {r!r} is not a missing-pixel fraction in (0, 1]")
        for name in ("view_variants", "pixel_variants", "sensor_variants"):
            _choices(name, getattr(self, name), tuple(VARIANTS))
        for name in ("closed_variant", "attention_variant"):
            v = getattr(self, name)
            if v and v not in VARIANTS:
                raise ValueError(f"stress config {name}={v!r}; expected one of {', '.join(VARIANTS)}")
        if self.attention_variant and VARIANTS[self.attention_variant].model.fusion != "cross_attention":
            raise ValueError(f"stress config attention_variant={self.attention_variant!r} has no view attention "
                             f"(fusion {VARIANTS[self.attention_variant].model.fusion})")
        _choices("scenes", self.scenes, SCENE_NAMES)
        _choices("closed_references", self.closed_references, REFERENCE_SOURCES)
        for d in self.closed_degradations:
            if not isinstance(d, str):
                raise ValueError(f"stress config closed_degradations: {d!r} is not a degradation string")
            parse_degradation(d)  # ValueError naming the bad term
        for name in ("closed_episodes",):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"stress config {name}={v!r}; expected an integer >= 1")
        for name in ("max_segments", "closed_max_steps"):
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
                raise ValueError(f"stress config {name}={v!r}; expected an integer >= 1 or null")
        if not isinstance(self.closed_reference_shaping, bool):
            raise ValueError(f"stress config closed_reference_shaping={self.closed_reference_shaping!r}; "
                             "expected true or false")
        if self.closed_runtime not in ESTIMATOR_RUNTIMES:
            raise ValueError(f"stress config closed_runtime={self.closed_runtime!r}; expected one of "
                             f"{', '.join(ESTIMATOR_RUNTIMES)}")
        if self.closed_rotation not in ESTIMATOR_ROTATIONS:
            raise ValueError(f"stress config closed_rotation={self.closed_rotation!r}; expected one of "
                             f"{', '.join(ESTIMATOR_ROTATIONS)}")
        from envs.realism import parse_realism

        parse_realism(self.closed_realism)  # ValueError naming the bad string
        if self.closed_degradations and not self.scenes:
            raise ValueError("stress config: closed_degradations need at least one scene")

    @property
    def experiments(self) -> tuple[str, ...]:
        """The experiments this config runs."""
        on = {"views": bool(self.view_counts and self.view_modes and self.view_variants),
              "pixels": bool(self.pixel_ratios and self.pixel_variants),
              "closed": bool(self.closed_degradations), "attention": bool(self.attention_variant),
              "sensors": bool(self.sensor_data and self.sensor_variants)}
        return tuple(e for e in EXPERIMENTS if on[e])


def _choices(name: str, values: tuple, allowed: tuple) -> None:
    bad = [v for v in values if v not in allowed]
    if bad:
        raise ValueError(f"stress config {name}: {bad} not in {list(allowed)}")


PRESETS: dict[str, StressConfig] = {
    "paper": StressConfig(),
    # Minutes on a laptop: the shape of every figure, not its precision.
    "quick": StressConfig(seeds=(0,), view_counts=(1, 3, 5), view_modes=("persistent",), pixel_ratios=(0.3, 0.7),
                          max_segments=24, scenes=("office",), closed_degradations=("", "view_loss=3:persistent"),
                          closed_episodes=1, sensor_data=()),
    # The closed-loop figure of the env issue: the waypoint follower, 2 x 10 episodes per named scene, on the
    # estimator beside ground truth (the ceiling) and IMU dead reckoning (the floor).
    "closed_loop": StressConfig(seeds=(0, 1), view_counts=(), pixel_ratios=(), attention_variant="",
                                closed_degradations=("",), closed_episodes=10, sensor_data=()),
    # The open-loop experiments (lost views, missing pixels, view attention, sensor models) on 20 evenly spaced
    # test segments: docs/RESULTS.md's sweep, about a quarter of an hour on one core.
    "open_loop": StressConfig(max_segments=20, closed_degradations=()),
}


def load_config(path: str | os.PathLike, base: StressConfig | None = None) -> StressConfig:
    """A StressConfig from a YAML mapping of its field names (over `base`, default the paper preset)."""
    import yaml

    try:
        raw = yaml.safe_load(Path(path).read_text())
    except yaml.YAMLError as e:
        raise ValueError(f"sweep file {path}: not valid YAML ({str(e).splitlines()[0]})") from None
    if raw is None:
        raw = {}
    if not isinstance(raw, dict):
        raise ValueError(f"sweep file {path}: expected a mapping of stress settings, got {type(raw).__name__}")
    known = {f.name for f in dataclasses.fields(StressConfig)}
    unknown = sorted(set(map(str, raw)) - known)
    if unknown:
        raise ValueError(f"sweep file {path}: unknown key(s) {unknown}; allowed: {sorted(known)}")
    if "closed_degradations" in raw and isinstance(raw["closed_degradations"], list):
        raw["closed_degradations"] = ["" if d is None else d for d in raw["closed_degradations"]]
    try:
        return dataclasses.replace(base or PRESETS["paper"], **raw)
    except TypeError as e:
        raise ValueError(f"sweep file {path}: {e}") from None


@dataclass(frozen=True)
class Cell:
    """One unit of the sweep; `context` pins what its result depends on besides its fields."""

    experiment: str  # views | pixels | closed | attention | reference
    variant: str  # checkpoint name, or a REFERENCE_SOURCES state source (closed loop)
    degradation: str = ""
    seed: int = 0
    scene: str = ""
    context: tuple[tuple[str, Any], ...] = field(default=(), compare=True)

    @property
    def key(self) -> str:
        blob = json.dumps(dataclasses.asdict(self), sort_keys=True, default=str).encode()
        return f"{self.experiment}_{hashlib.sha1(blob).hexdigest()[:16]}"
