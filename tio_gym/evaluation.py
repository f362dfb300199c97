"""Evaluation of the estimator variants (`tio-gym eval-estimator`, `tio-gym export-onnx`): IMU dead reckoning and
every available checkpoint against the baselines on a dataset's test segments, the paper's main table with
trajectory plots, and the ONNX export's parity with PyTorch."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from estimator.checkpoint import CHECKPOINT_DIR
from estimator.data import FlightSequence
from tio_gym.dataset import DatasetError, file_sha256, read_attrs, split_files
from tio_gym.training import VARIANTS, load_split, plain

# Table labels of the input ablations (estimator.evaluate.INPUT_ABLATIONS).
ABLATION_LABELS = {"imu_at_rest": "IMU held at rest (inference)", "tof_static": "ToF without motion (inference)"}

TABLE_COLUMNS = (("ate_p", "ATE_p (m)", 3), ("ate_p_aligned", "ATE_p aligned (m)", 3), ("rpe_p", "RPE_p (m)", 4),
                 ("rpe_r_deg", "RPE_R (deg)", 3), ("edr_pct", "EDR (%)", 2), ("failure_rate_pct", "fail (%)", 1))


def markdown_table(rows: list[dict[str, Any]]) -> str:
    """The paper's main-table layout from evaluate() rows ("-" for a metric a row lacks: rows of reports
    written before that metric existed)."""
    head = "| Method | " + " | ".join(c[1] for c in TABLE_COLUMNS) + " | segments |"
    sep = "| --- |" + " --- |" * (len(TABLE_COLUMNS) + 1)
    lines = [head, sep]
    for r in rows:
        cells = ["-" if r.get(k) is None else f"{r[k]:.{d}f}" for k, _, d in TABLE_COLUMNS]
        lines.append(f"| {r['method']} | " + " | ".join(cells) + f" | {r['num_sequences']} |")
    return "\n".join(lines)


def flight_envelope(seqs: list[FlightSequence]) -> dict[str, float]:
    """Percentiles (50, 99) and maxima of the true speed [m/s], horizontal acceleration [m/s^2] (frame
    differences of the velocity) and tilt [deg] over every frame of the flights: the envelope an estimator
    trained on such flights has seen, to hold a closed loop against (`tio-gym fly` reports its maxima)."""
    from envs.rotations import quat_to_tilt
    from estimator.constants import FRAME_DT_S

    speed = np.concatenate([np.linalg.norm(s.vel, axis=1) for s in seqs])
    acc = np.concatenate([np.linalg.norm(np.diff(s.vel[:, :2], axis=0), axis=1) / FRAME_DT_S for s in seqs])
    tilt = np.degrees(np.concatenate([quat_to_tilt(s.quat) for s in seqs]))
    out = {}
    for name, x in (("speed_mps", speed), ("acc_xy_mps2", acc), ("tilt_deg", tilt)):
        out.update({f"{name}_p50": float(np.percentile(x, 50)), f"{name}_p99": float(np.percentile(x, 99)),
                    f"{name}_max": float(x.max())})
    return out


def dataset_realism(folder: str | os.PathLike, split: str = "test") -> str:
    """The sensing realism (docs/design.md section 4a) of a split's flights, comma-joined when they differ:
    `SimConfig.realism` from each file's config attribute, "datasheet" for files recorded before the presets
    (the model they ran), "recorded" for imported real flights."""
    names = set()
    for path in split_files(folder, split):
        attrs = read_attrs(path)
        names.add("recorded" if attrs.get("trajectory") == "recorded"
                  else str((attrs.get("config") or {}).get("realism", "datasheet")))
    return ", ".join(sorted(names))


SEED_METRICS = ("ate_p", "ate_p_aligned", "edr_pct")  # the figures given as mean and spread over seeds


def training_seed(checkpoint: str | os.PathLike) -> int:
    """The training seed of a checkpoint: from its training summary, `<name>.train.json` beside a shipped file or
    `train_summary.json` in a run folder; ValueError naming the file where neither records one."""
    path = Path(checkpoint)
    for summary in (path.with_suffix(".train.json"), path.parent / "train_summary.json"):
        if summary.is_file():
            try:
                seed = json.loads(summary.read_text())["train_config"]["seed"]
            except (json.JSONDecodeError, KeyError, TypeError):
                raise ValueError(f"{summary}: no training seed recorded (train_config.seed)") from None
            if isinstance(seed, bool) or not isinstance(seed, int):
                raise ValueError(f"{summary}: training seed {seed!r} is not an integer")
            return seed
    raise ValueError(f"{path}: no training summary beside it (train_summary.json or {path.stem}.train.json) to read "
                     "its seed from")


def _sha256(path: Path) -> str:
    """The first 12 hex digits of a file's SHA-256 (the model card's form)."""
    return file_sha256(path)[:12]


def _seed_spread(variant: str, shipped: Path, reference: Any, row: dict[str, Any], extra: list[str],
                 test: list[FlightSequence]) -> dict[str, Any]:
    """The variant's figures per training seed (the shipped file's `row`, its model's config `reference`, then each
    of `extra`, checkpoints of that architecture trained with other seeds) with their mean and sample standard
    deviation."""
    from estimator.checkpoint import load_checkpoint
    from estimator.evaluate import evaluate

    rows = [{"seed": training_seed(shipped), "checkpoint": str(shipped), "sha256": _sha256(shipped)}
            | {k: row[k] for k in SEED_METRICS}]
    for path in map(Path, extra):
        if not path.is_file():
            raise FileNotFoundError(f"--seed-checkpoints {variant}={path}: no such checkpoint")
        model = load_checkpoint(path)[0]
        if model.config != reference:
            diff = sorted(k for k, v in model.config.to_dict().items() if reference.to_dict().get(k) != v)
            raise ValueError(f"--seed-checkpoints {variant}={path}: not {variant}'s architecture (differs in {diff})")
        seed = training_seed(path)
        if seed in [r["seed"] for r in rows]:
            raise ValueError(f"--seed-checkpoints {variant}={path}: seed {seed} is already evaluated")
        res = evaluate(model, test, name=f"{VARIANTS[variant].label}, seed {seed}", keep_trajectories=False)["row"]
        rows.append({"seed": seed, "checkpoint": str(path), "sha256": _sha256(path)}
                    | {k: res[k] for k in SEED_METRICS})
    values = {k: np.array([r[k] for r in rows], dtype=float) for k in SEED_METRICS}
    return {"rows": rows, "n": len(rows), "mean": {k: float(v.mean()) for k, v in values.items()},
            "std": {k: float(v.std(ddof=1)) if v.size > 1 else 0.0 for k, v in values.items()}}


def evaluate_all(data: str | os.PathLike, out_dir: str | os.PathLike, variants: list[str] | None = None,
                 checkpoint_dir: str | os.PathLike = CHECKPOINT_DIR, plots: int = 6,
                 save_trajectories: bool = False, seed_checkpoints: dict[str, list[str]] | None = None
                 ) -> dict[str, Any]:
    """Evaluate IMU dead reckoning and every available checkpoint on the test split's 4-7 m segments, and
    the fused checkpoint (tio_former, else the first with both inputs) with each input ablation
    (``input_ablation`` of the report, None without such a checkpoint); write table.md, results.json and
    trajectory plots into out_dir.

    save_trajectories: also write, per segment and method (the keys of the report's ``ate_by_scene``: strapdown,
    zero_motion, each variant, ``<variant>_gyro``), the truth and the open-loop estimate at the frame times as
    TUM files ``out_dir/trajectories/<flight>_seg<k>_<method>_true.tum`` and ``..._estimate.tum``
    (tio_gym.tum; the estimate is the one whose ATE_p the table averages), listed in the report's
    ``trajectories``.

    seed_checkpoints: variant -> checkpoints of its architecture trained with other seeds; the report's ``seeds``
    gives each evaluated variant's figures per seed (its file in checkpoint_dir first) with their mean and spread,
    as the paper reports learned models."""
    from estimator.checkpoint import load_checkpoint
    from estimator.evaluate import AGREEMENT_HORIZONS, INPUT_ABLATIONS, evaluate

    test = load_split(data, "test")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    names = variants or [n for n in VARIANTS if (Path(checkpoint_dir) / f"{n}.pt").is_file()]
    results = {"strapdown": evaluate("strapdown", test, name="IMU dead reckoning"),
               "zero_motion": evaluate("zero_motion", test, name="zero motion (reference)")}
    models = {}
    for n in names:
        if n not in VARIANTS:
            raise ValueError(f"unknown variant {n!r}; expected one of {', '.join(VARIANTS)}")
        path = Path(checkpoint_dir) / f"{n}.pt"
        if not path.is_file():
            raise FileNotFoundError(f"no checkpoint {path}; train it with `tio-gym train-estimator --variant {n}`")
        models[n], _ = load_checkpoint(path)
        results[n] = evaluate(models[n], test, name=VARIANTS[n].label)
    for n in [n for n in ("tio_former", "naive") if n in models]:  # the attitude of the calibrated gyro instead
        results[f"{n}_gyro"] = evaluate(models[n], test, name=f"{VARIANTS[n].label}, gyro attitude", rotation="gyro")
    probe = next((n for n in sorted(names, key=lambda n: n != "tio_former")
                  if VARIANTS[n].model.inputs == "tof_imu"), None)
    ablation = None
    if probe is not None:  # what the fused model draws on: each modality's information removed at inference
        label = VARIANTS[probe].label
        names_by_mode = {mode: f"{label}, {ABLATION_LABELS[mode]}" for mode in INPUT_ABLATIONS}
        runs = [(label, results[probe])] + [
            (name, evaluate(models[probe], test, name=name, keep_trajectories=False, ablate=mode))
            for mode, name in names_by_mode.items()]
        ablation = {"variant": probe, "rows": [r["row"] for _, r in runs],
                    "slope_1s": {name: r["agreement"][max(AGREEMENT_HORIZONS)]["slope"] for name, r in runs},
                    "corr_1s": {name: r["agreement"][max(AGREEMENT_HORIZONS)]["corr"] for name, r in runs}}
    seeds = {}
    for n, extra in (seed_checkpoints or {}).items():
        if n not in models:
            raise ValueError(f"--seed-checkpoints {n}=...: {n} is not among the evaluated variants")
        seeds[n] = _seed_spread(n, Path(checkpoint_dir) / f"{n}.pt", models[n].config, results[n]["row"], list(extra),
                                test)
    rows = [r["row"] for r in results.values()]
    table = markdown_table(rows)
    by_scene = {k: {s: g["ate_p"] for s, g in r["by_scene"].items()} for k, r in results.items()}
    by_traj = {k: {s: g["ate_p"] for s, g in r["by_trajectory"].items()} for k, r in results.items()}
    agreement = {r["row"]["method"]: r["agreement"] for r in results.values()}
    by_condition = {r["row"]["method"]: r["agreement_by_condition"] for r in results.values()}
    by_kind = {r["row"]["method"]: r["agreement_by_trajectory"] for r in results.values()}
    report = {"data": str(data), "test_flights": len(test), "realism": dataset_realism(data),
              "envelope": flight_envelope(test), "rows": rows,
              "ate_by_scene": by_scene,
              "ate_by_trajectory": by_traj, "agreement": agreement, "agreement_by_condition": by_condition,
              "agreement_by_trajectory": by_kind, "input_ablation": ablation, "seeds": seeds}
    (out / "table.md").write_text(table + "\n")
    (out / "results.json").write_text(json.dumps(plain(report), indent=1))
    report["plots"] = [str(p) for p in _plot_trajectories(results, out, plots)]
    if save_trajectories:
        report["trajectories"] = _save_trajectories(results, out / "trajectories")
    return report


def _save_trajectories(results: dict[str, Any], folder: Path) -> list[list[str]]:
    """TUM files of every kept segment trajectory of every method (evaluate_all's save_trajectories)."""
    from tio_gym.tum import save_pair

    written = []
    for key, res in results.items():
        for tr in res.get("trajectories", []):
            pair = save_pair(folder, f"{tr['name']}_{key}", tr["t"], tr["pos_gt"], tr["quat_gt"], tr["pos_est"],
                             tr["quat_est"])
            written.append([str(p) for p in pair])
    return written


def _plot_trajectories(results: dict[str, Any], out: Path, count: int) -> list[Path]:
    """Top-view plots of the first `count` segments: truth and every method, from the initial pose, unaligned."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    first = next(iter(results.values()))["trajectories"]
    picks = np.linspace(0, len(first) - 1, min(count, len(first))).round().astype(int)
    paths = []
    for k in sorted(set(picks.tolist())):
        fig, ax = plt.subplots(figsize=(5, 5))
        gt = first[k]["pos_gt"]
        ax.plot(gt[:, 0], gt[:, 1], "k-", lw=2, label="truth")
        for res in results.values():
            est = res["trajectories"][k]["pos_est"]
            ax.plot(est[:, 0], est[:, 1], lw=1, label=res["row"]["method"])
        ax.plot(*gt[0, :2], "ko")
        pad = max(1.0, 0.5 * float(np.ptp(gt[:, :2], axis=0).max()))  # frame the truth; drifting estimates leave
        ax.set_xlim(gt[:, 0].min() - pad, gt[:, 0].max() + pad)
        ax.set_ylim(gt[:, 1].min() - pad, gt[:, 1].max() + pad)
        ax.set(title=first[k]["name"], xlabel="x (m)", ylabel="y (m)", aspect="equal")
        ax.legend(fontsize=7)
        path = out / f"traj_{k:03d}.png"
        fig.savefig(path, dpi=90, bbox_inches="tight")
        plt.close(fig)
        paths.append(path)
    return paths


def export_and_check(variant: str, out_dir: str | os.PathLike, data: str | os.PathLike,
                     flights: int = 5) -> dict[str, Any]:
    """Export a shipped checkpoint's streaming step to ONNX and compare ONNX Runtime with PyTorch over
    the dataset's random test flights: the maximum integrated position discrepancy (the paper's delta_max)."""
    import torch

    from estimator.checkpoint import load_checkpoint
    from estimator.export import export_onnx, onnx_parity
    from estimator.preprocess import preprocess_raw_sequence

    path = CHECKPOINT_DIR / f"{variant}.pt"
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint {path}; train it with `tio-gym train-estimator --variant {variant} --ship`")
    model, _ = load_checkpoint(path)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    onnx_path = export_onnx(model, out / f"{variant}_step.onnx")
    test = [s for s in load_split(data, "test") if s.trajectory == "random"][:flights]
    if not test:
        raise DatasetError(f"{data}: no random flight in the test split to check parity on")
    worst, steps, lengths, ms_mean, ms_p95 = 0.0, 0, [], [], []
    for seq in test:
        with torch.no_grad():
            x, _ = preprocess_raw_sequence(torch.as_tensor(seq.range_mm.astype(np.int32)), torch.as_tensor(seq.status))
        res = onnx_parity(model, onnx_path, inputs=(x.reshape(-1, 6, 4, 8, 8).numpy(), seq.imu[1:]))
        worst = max(worst, res["max_pos_discrepancy_m"])
        steps += res["steps"]
        lengths.append(seq.path_length_m)
        ms_mean.append(res["ort_step_ms_mean"])
        ms_p95.append(res["ort_step_ms_p95"])
    return {"path": str(onnx_path), "max_pos_discrepancy_m": worst, "flights": len(test), "steps": steps,
            "flight_m_max": max(lengths), "ort_step_ms_mean": float(np.mean(ms_mean)),
            "ort_step_ms_p95": float(np.max(ms_p95))}
