"""`tio-gym stress`: how the estimator, and the waypoint follower that trusts it, hold up under
degraded sensing (the paper's Experiments on directional degradation, controlled missing and
view attention), swept over degradations x scenes x seeds.

Four experiments, each a set of independent cells (one model x degradation x seed on the recorded
test segments, or one scene x degradation x seed of closed-loop episodes), run on a backend
(tio_gym.backend) and saved one file per cell as it finishes, so an interrupted sweep resumes from
the cells it finished:

- ``views``: open loop on the 4-7 m test segments with K views lost (persistent / random / burst),
  cross-attention (``tio_former``) against concatenation fusion (``concat``): the relative ATE increase
  ATE_K / ATE_clean - 1 and the failure rate (segments with EDR > 20 %, estimator.metrics);
- ``pixels``: open loop with a fraction RHO of the valid pixels lost, the augmented model against the
  one trained without augmentation (``no_aug``): ATE, ATE / ATE_clean and the failure rate;
- ``closed``: the waypoint follower (policies.waypoint) in tio_gym/Waypoints-v0 on the estimator,
  each scene under each degradation, with ground truth as the ceiling: success and crash rate; by default
  on the loop of the headline closed-loop figures (`tio-gym fly --reference-shaping --estimator-runtime onnx`);
- ``attention``: the IMU-guided view attention (mean over heads) by the dominant direction of the
  true body-frame motion, over frames faster than ATTENTION_MIN_SPEED_M_S;
- ``sensors``: open loop on the same test paths recorded under other sensor models (``sensor_data``: e.g.
  the training preset's errors scaled 0x, 0.5x and 2x, its flights without noise, the datasheet preset),
  each model's ATE there as a multiple of its ATE on ``data``: how far it holds on a sensor it was not
  trained on.

Open-loop degradations are the envs' own (envs.degradation.DegradationApplier on the raw frames;
segment k draws from ``numpy.random.default_rng([seed, k])``); the terms that act on the simulator
(imu_noise, no_return) are closed-loop only. Every figure is a mean with the sample standard deviation
over seeds and the count behind it. With one trained model per variant, the seeds vary the
degradation draws (open loop) and the episodes (closed loop), not the training.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from envs.degradation import DegradationApplier, parse_degradation
from estimator.constants import FRAME_DT_S
from estimator.data import FlightSequence
from tio_gym.backend import check_backend, run_items
from tio_gym.dataset import MANIFEST
from tio_gym.stress_config import (
    ATTENTION_MIN_SPEED_M_S, CLOSED_ENV_ID, IMU_REFERENCE, REFERENCE_SOURCES, SENSOR_COLLECTIONS, Cell, StressConfig,
)

# Dominant body-frame motion axis -> the view looking that way (docs/design.md section 4 boresights).
MOTION_TO_VIEW = {(0, 1): 0, (1, -1): 1, (0, -1): 2, (2, -1): 3, (1, 1): 4, (2, 1): 5}


def _sha1(path: Path) -> str:
    return hashlib.sha1(path.read_bytes()).hexdigest()[:16]


def checkpoint_path(config: StressConfig, variant: str) -> Path:
    """The checkpoint file of a variant; FileNotFoundError naming the command that makes it."""
    path = Path(config.checkpoints) / f"{variant}.pt"
    if not path.is_file():
        data, note = config.data, ""
        if _lacks_train_split(config.data):  # e.g. a folder of `tio-gym import-bag`: test flights only
            data, note = "DATASET", f" on a dataset with a train split ({config.data} has none)"
        from tio_gym.recipes import RECIPES

        recipe = RECIPES["flight"]
        raise FileNotFoundError(
            f"checkpoint {path} is missing; make it with `tio-gym train-estimator --recipe {recipe.name} --variant "
            f"{variant} --data {' '.join(recipe.folders)} --ship` (the shipped models' recipe, on its collections) or "
            f"`tio-gym train-estimator --data {data} --variant {variant} --ship`{note} (or point --checkpoints at a "
            f"folder holding it)")
    return path


# The experiments that compare several checkpoints: a variant whose file is missing is left out of its
# comparison (and named in the report) while at least one of the experiment's variants remains.
_COMPARED = (("views", "view_variants"), ("pixels", "pixel_variants"), ("sensors", "sensor_variants"))


def present_variants(config: StressConfig) -> tuple[StressConfig, dict[str, str]]:
    """`config` without the compared variants whose checkpoints are missing, and the left-out variants with the
    message naming how to make each; FileNotFoundError where an experiment would keep none."""
    left_out: dict[str, str] = {}
    fields = {}
    for experiment, name in _COMPARED:
        variants = getattr(config, name)
        if experiment not in config.experiments or not variants:
            continue
        kept = []
        for v in variants:
            try:
                checkpoint_path(config, v)
                kept.append(v)
            except FileNotFoundError as e:
                left_out[v] = str(e)
        if not kept:
            raise FileNotFoundError(left_out[variants[0]])
        fields[name] = tuple(kept)
    return dataclasses.replace(config, **fields), left_out


def _lacks_train_split(folder: str) -> bool:
    """Whether a dataset folder's manifest reads and lists no train flight (False where it cannot be read)."""
    from tio_gym.dataset import read_manifest

    try:
        return not any(e["split"] == "train" for e in read_manifest(folder))
    except (OSError, ValueError):
        return False


def plan(config: StressConfig) -> list[Cell]:
    """Every cell of the sweep, in a fixed order."""
    exps = config.experiments
    ckpt = {}
    needed = set()
    if "views" in exps:
        needed |= set(config.view_variants)
    if "pixels" in exps:
        needed |= set(config.pixel_variants)
    if "closed" in exps:
        needed.add(config.closed_variant)
    if "attention" in exps:
        needed.add(config.attention_variant)
    if "sensors" in exps:
        needed |= set(config.sensor_variants)
    for v in sorted(needed):
        ckpt[v] = _sha1(checkpoint_path(config, v))
    open_ctx = (("data", str(Path(config.data).resolve())), ("max_segments", config.max_segments))
    cells: list[Cell] = []

    def open_cells(experiment: str, variants: tuple[str, ...], degradations: list[str]) -> None:
        for v in variants:
            ctx = open_ctx + (("checkpoint", ckpt[v]),)
            cells.append(Cell(experiment, v, "", 0, context=ctx))  # clean: no draw, one seed suffices
            cells.extend(Cell(experiment, v, d, s, context=ctx) for d in degradations for s in config.seeds)

    if "views" in exps:
        open_cells("views", config.view_variants,
                   [f"view_loss={k}:{m}" for m in config.view_modes for k in config.view_counts])
    if "pixels" in exps:
        open_cells("pixels", config.pixel_variants,
                   [f"pixel_loss={r:g}:{config.pixel_mode}" for r in config.pixel_ratios])
    if "closed" in exps:
        ctx = (("episodes", config.closed_episodes), ("max_steps", config.closed_max_steps),
               ("reference_shaping", config.closed_reference_shaping), ("realism", config.closed_realism))
        for scene in config.scenes:
            for s in config.seeds:
                cells.extend(Cell("closed", ref, "", s, scene, ctx) for ref in config.closed_references)
                cells.extend(Cell("closed", config.closed_variant, d, s, scene,
                                  ctx + (("checkpoint", ckpt[config.closed_variant]),
                                         ("runtime", config.closed_runtime), ("rotation", config.closed_rotation)))
                             for d in config.closed_degradations)
    if "views" in exps or "pixels" in exps:  # the zero-motion reference on the same segments
        cells.append(Cell("reference", "zero_motion", context=open_ctx))
        imu_only = Path(config.checkpoints) / f"{IMU_REFERENCE}.pt"
        if imu_only.is_file():  # and the learned IMU-only model, where the folder holds it
            cells.append(Cell("reference", IMU_REFERENCE, context=open_ctx + (("checkpoint", _sha1(imu_only)),)))
    if "attention" in exps:
        cells.append(Cell("attention", config.attention_variant, "", 0,
                          context=open_ctx + (("checkpoint", ckpt[config.attention_variant]),)))
    if "sensors" in exps:
        for v in config.sensor_variants:
            for folder in (config.data, *config.sensor_data):
                cells.append(Cell("sensors", v, "", 0, context=(("data", str(Path(folder).resolve())),
                                                                ("max_segments", config.max_segments),
                                                                ("checkpoint", ckpt[v]))))
    return cells


# ---------------------------------------------------------------------------------------------- cells


def degrade_sequence(seq: FlightSequence, degradation: str, rng: np.random.Generator) -> FlightSequence:
    """A copy of a recorded flight whose ToF frames went through the envs' DegradationApplier."""
    deg = parse_degradation(degradation)
    if deg.imu_noise_scale != 1.0 or deg.no_return:
        raise ValueError(f"degradation {degradation!r}: imu_noise and no_return act on the simulator; "
                         f"fly them closed loop (closed_degradations), not on recorded flights")
    applier = DegradationApplier(deg)
    applier.reset(rng)
    range_mm, status = np.empty_like(seq.range_mm), np.empty_like(seq.status)
    for t in range(seq.num_frames):
        range_mm[t], status[t] = applier.apply(seq.range_mm[t], seq.status[t])
    return dataclasses.replace(seq, range_mm=range_mm, status=status)


@functools.lru_cache(maxsize=2)
def _check_folder(folder: str) -> None:
    """FileNotFoundError naming the command that records a sensors-experiment folder that is not there."""
    if (Path(folder) / MANIFEST).is_file():
        return
    for name, command in SENSOR_COLLECTIONS.items():
        if Path(name).resolve() == Path(folder).resolve():
            raise FileNotFoundError(f"{name}: no dataset there (the sensors experiment's test paths); record it "
                                    f"with `{command}`, or leave the experiment out with --sensor-data none")


def _segments(data: str, max_segments: int | None) -> tuple[FlightSequence, ...]:
    from estimator.data import segment_sequences
    from tio_gym.training import load_split

    segs = segment_sequences(load_split(data, "test"))
    if not segs:
        raise ValueError(f"{data}: no 4-7 m segment in the test split")
    if max_segments is not None and len(segs) > max_segments:
        idx = np.unique(np.linspace(0, len(segs) - 1, max_segments).round().astype(int))
        segs = [segs[i] for i in idx]
    return tuple(segs)


@functools.lru_cache(maxsize=4)
def _model(path: str) -> Any:
    from estimator import load_checkpoint

    return load_checkpoint(path)[0]


def _open_cell(cell: Cell, config: StressConfig) -> dict[str, Any]:
    from estimator.evaluate import evaluate

    segs = list(_segments(dict(cell.context).get("data", config.data), config.max_segments))
    if cell.degradation:
        segs = [degrade_sequence(s, cell.degradation, np.random.default_rng([cell.seed, k]))
                for k, s in enumerate(segs)]
    estimator = "zero_motion" if cell.variant == "zero_motion" else _model(str(checkpoint_path(config, cell.variant)))
    res = evaluate(estimator, segs, segment=False, keep_trajectories=False)
    per = res["per_sequence"]
    return {"ate_p": [m["ate_p"] for m in per], "edr_pct": [m["edr_pct"] for m in per],
            "failed": [bool(m["failed"]) for m in per]}


def _closed_cell(cell: Cell, config: StressConfig) -> dict[str, Any]:
    from policies.waypoint import WaypointFollower
    from tio_gym.fly import FlyConfig, fly_episode, make_env

    ref = cell.variant in REFERENCE_SOURCES
    model = None if ref else _model(str(checkpoint_path(config, cell.variant)))
    fly_config = FlyConfig(CLOSED_ENV_ID, "waypoint", state_source=cell.variant if ref else "estimator",
                           scene=cell.scene, degradation=cell.degradation, max_episode_steps=config.closed_max_steps,
                           estimator_runtime=config.closed_runtime, estimator_rotation=config.closed_rotation,
                           reference_shaping=config.closed_reference_shaping, realism=config.closed_realism)
    env = make_env(CLOSED_ENV_ID, **fly_config.env_kwargs(model=model))
    try:
        actor = WaypointFollower.from_env(env)
        records = [fly_episode(env, actor, 1000 * cell.seed + k, "waypoints")["record"]
                   for k in range(config.closed_episodes)]
    finally:
        env.close()
    return {"episodes": records}


def _attention_cell(cell: Cell, config: StressConfig) -> dict[str, Any]:
    from estimator.evaluate import model_outputs

    model = _model(str(checkpoint_path(config, cell.variant)))
    sums, counts = np.zeros((6, 6)), np.zeros(6, dtype=np.int64)
    for seg in _segments(config.data, config.max_segments):
        attn = model_outputs(model, seg)["view_attn"]
        if attn is None:
            raise ValueError(f"variant {cell.variant} has no view attention")
        alpha = attn.mean(axis=1)  # (T-1, V): mean over heads
        dp = seg.targets()[0]
        fast = np.linalg.norm(dp, axis=1) / FRAME_DT_S > ATTENTION_MIN_SPEED_M_S
        axis = np.abs(dp).argmax(axis=1)
        sign = np.sign(dp[np.arange(len(dp)), axis]).astype(int)
        for t in np.flatnonzero(fast):
            d = MOTION_TO_VIEW[(int(axis[t]), int(sign[t]))]
            sums[d] += alpha[t]
            counts[d] += 1
    return {"attention_sum": sums.tolist(), "counts": counts.tolist()}


def run_cell(args: tuple[Cell, StressConfig]) -> dict[str, Any]:
    """One cell's result (module docstring), on one torch thread so every backend gives the same numbers."""
    import torch

    cell, config = args
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    try:
        if cell.experiment in ("views", "pixels", "reference", "sensors"):
            result = _open_cell(cell, config)
        elif cell.experiment == "closed":
            result = _closed_cell(cell, config)
        else:
            result = _attention_cell(cell, config)
    finally:
        torch.set_num_threads(threads)
    return {"cell": dataclasses.asdict(cell), "key": cell.key, "result": result, "wall_s": time.perf_counter() - t0}


# ------------------------------------------------------------------------------------------ the sweep


def _write_json(path: Path, obj: Any) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(obj, indent=1, default=float))
    os.replace(tmp, path)


def _load_done(cells_dir: Path, cells: list[Cell]) -> dict[str, dict[str, Any]]:
    """Results of the planned cells already on disk (unreadable or foreign files are redone)."""
    done = {}
    for cell in cells:
        path = cells_dir / f"{cell.key}.json"
        if not path.is_file():
            continue
        try:
            rec = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError):
            continue
        if rec.get("key") == cell.key and "result" in rec:
            done[cell.key] = rec
    return done


def stress(config: StressConfig, out_dir: str | os.PathLike = "runs/stress", backend: str = "local",
           workers: int = 1, address: str | None = None, progress: bool = True) -> dict[str, Any]:
    """Run (or resume) the sweep, then write OUT/report.md, OUT/results.json and the figures; returns
    the summary."""
    from tqdm import tqdm

    check_backend(backend, address)
    if not config.experiments:
        raise ValueError("stress config turns every experiment off; nothing to run")
    config, left_out = present_variants(config)
    for message in left_out.values():
        print(f"stress: left out of its comparison: {message}", file=sys.stderr)
    cells = plan(config)
    # Fail early on a missing or empty dataset: every folder the open-loop cells read, as they name it.
    for folder in dict.fromkeys(dict(c.context).get("data", config.data) for c in cells
                                if c.experiment in ("views", "pixels", "attention", "sensors")):
        _check_folder(folder)
        _segments(folder, config.max_segments)
    out = Path(out_dir)
    cells_dir = out / "cells"
    try:
        cells_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OSError(f"output folder {out} is not writable ({e.strerror})") from None
    done = _load_done(cells_dir, cells)
    todo = [c for c in cells if c.key not in done]
    t0 = time.perf_counter()
    bar = tqdm(total=len(cells), initial=len(done), unit="cell", desc="stress", disable=not progress, file=sys.stderr)
    results = run_items(run_cell, [(c, config) for c in todo], backend, workers, address)
    try:
        for rec in results:
            _write_json(cells_dir / f"{rec['key']}.json", rec)
            done[rec["key"]] = rec
            bar.update(1)
    finally:
        bar.close()
        results.close()
    from tio_gym.stress_report import figures, report_markdown, summarise

    summary = summarise(config, cells, done)
    summary["run"] = {"cells": len(cells), "resumed": len(cells) - len(todo), "backend": backend, "workers": workers,
                      "wall_s": time.perf_counter() - t0,
                      "cell_s_total": float(sum(done[c.key]["wall_s"] for c in cells)), "left_out": left_out}
    summary["figures"] = [str(p) for p in figures(summary, out)]
    _write_json(out / "results.json", {"config": dataclasses.asdict(config), **summary})
    report = report_markdown(config, summary)
    (out / ".report.md.tmp").write_text(report)
    os.replace(out / ".report.md.tmp", out / "report.md")
    summary["report"] = str(out / "report.md")
    return summary
