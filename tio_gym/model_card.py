"""The estimator's model card: estimator/checkpoints/MODEL_CARD.md, written from MODEL_CARD.template.md.

`write_model_card` fills the template's `{placeholders}` (FIELDS) with the tables of `evaluate_all`'s report and
of each checkpoint's `<variant>.train.json` (`tio-gym eval-estimator --data DIR --model-card`). The template
holds the prose; this module only turns figures into markdown.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any

from estimator.checkpoint import CHECKPOINT_DIR
from estimator.losses import LossConfig
from tio_gym.evaluation import markdown_table
from tio_gym.training import VARIANTS

TEMPLATE = CHECKPOINT_DIR / "MODEL_CARD.template.md"
FIELDS = ("data", "files", "training_data", "training", "recipes", "test_flights", "realism", "main_table", "seeds",
          "gyro_note", "by_scene", "by_trajectory", "agreement", "ablation", "envelope")


def lineage(summary: dict[str, Any]) -> list[dict[str, Any]]:
    """The training runs behind a checkpoint, oldest first (a fine-tune records its init run as init_from)."""
    runs = [summary]
    while runs[0].get("init_from"):
        runs.insert(0, runs[0]["init_from"])
    return runs


def imu_calibration(summary: dict[str, Any]) -> str:
    """The imu_calibration of a training summary's model ('none' where the summary names none)."""
    return summary["model_config"].get("imu_calibration", "none")


def collect_command(folder: str) -> str:
    """The `tio-gym collect` line that re-makes a dataset folder: a recipe's (tio_gym.recipes.Recipe.collection)
    that writes it, else by the presets' naming convention (data/<preset>, further collections
    data/<preset>_s<first seed>), else a comment line."""
    from tio_gym.recipes import RECIPES

    for recipe in RECIPES.values():
        for line in recipe.collection:
            if line.endswith(f" --out {folder}"):
                return line
    m = re.fullmatch(r"data/(paper|agile|curved)(?:_s(\d+))?", folder)
    if not m:
        return f"# {folder}: a further dataset folder, collected separately"
    seed = f" --seed {m.group(2)}" if m.group(2) else ""
    return f"tio-gym collect --preset {m.group(1)}{seed} --workers 2 --out {folder}"


def train_command(name: str, run: dict[str, Any]) -> str:
    """The `tio-gym train-estimator` line of one training run of variant `name`."""
    tc = run["train_config"]
    w = run.get("warm_start_from")
    cal = imu_calibration(run)
    return (f"tio-gym train-estimator --data {run['data']} --variant {name} --epochs {tc['epochs']} "
            f"--aux-start {tc['aux_start_frac']:g} --aux-full {tc['aux_full_frac']:g}"
            + (f" --lr {tc['lr']:g}" if tc["lr"] != VARIANTS[name].lr else "")
            + (f" --window {tc['window']}" if tc["window"] != 64 else "")
            + (f" --init {run['init']}" if run.get("init") else "")
            + (f" --warm-start {w['path']}" if w else "")
            + (f" --imu-calibration {cal}" if cal != VARIANTS[name].model.imu_calibration else "")
            + _model_options(name, run.get("model_config", {}))
            + _loss_options(tc.get("loss", {})) + " --ship")


def recipe_command(name: str, summary: dict[str, Any]) -> str | None:
    """The one `tio-gym train-estimator --recipe` line that re-makes a file trained by the last stage of a recipe
    (tio_gym.recipes), or None for a file trained otherwise."""
    rec = summary.get("recipe")
    if not rec or rec.get("stage") != rec.get("stages"):
        return None
    return (f"tio-gym train-estimator --recipe {rec['name']} --variant {name} --data {summary['data']}"
            + _width_option(name, summary.get("model_config", {})) + " --ship")


def _model_options(name: str, model_config: dict[str, Any]) -> str:
    """The `--geometry` / `--memory` / `--cnn-channels` options of a run whose model differs from variant
    `name`'s there."""
    own = VARIANTS[name].model
    return "".join(f" --{field} {model_config[field]}" for field in ("geometry", "memory")
                   if model_config.get(field, getattr(own, field)) != getattr(own, field)) \
        + _width_option(name, model_config)


def _width_option(name: str, model_config: dict[str, Any]) -> str:
    """`--cnn-channels` of a run whose view encoder's widths differ from variant `name`'s."""
    widths = tuple(model_config.get("cnn_channels", VARIANTS[name].model.cnn_channels))
    return "" if widths == VARIANTS[name].model.cnn_channels else " --cnn-channels " + " ".join(map(str, widths))


def _loss_options(loss: dict[str, Any]) -> str:
    """The `--horizons-p` / `--w-mh-p` options of a run whose objective differs from the paper's there."""
    paper = LossConfig()
    hs = tuple(loss.get("horizons_p", paper.horizons_p))
    w = float(loss.get("w_mh_p", paper.w_mh_p))
    return ((" --horizons-p " + " ".join(str(h) for h in hs) if hs != paper.horizons_p else "")
            + (f" --w-mh-p {w:g}" if w != paper.w_mh_p else ""))


def _table(head: list[str], rows: list[list[str]]) -> str:
    return "\n".join(["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
                     + ["| " + " | ".join(r) + " |" for r in rows])


def _rest(summary: dict[str, Any]) -> str:
    """The still period before frame 0 of a checkpoint's last training flights (SimConfig.rest_s)."""
    periods = sorted(set((summary.get("rest_s") or {}).values()))
    return " and ".join(f"{r:g} s" for r in periods) if periods else "not recorded"


def _trained(ckpt: Path) -> list[tuple[str, dict[str, Any]]]:
    return [(name, json.loads((ckpt / f"{name}.train.json").read_text())) for name in VARIANTS
            if (ckpt / f"{name}.pt").is_file() and (ckpt / f"{name}.train.json").is_file()]


def _files(trained: list[tuple[str, dict[str, Any]]], report: dict[str, Any]) -> str:
    rows_by_method = {r["method"]: r for r in report["rows"]}
    rows = []
    for name, s in trained:
        m, r = s["model_config"], rows_by_method.get(VARIANTS[name].label)
        rows.append([f"`{name}.pt`", VARIANTS[name].label,
                     f"fusion {m['fusion']}, memory {m['memory']}, inputs {m['inputs']}",
                     "calibrated at rest" if imu_calibration(s) == "at_rest" else "as measured",
                     "yes" if s["train_config"].get("augment", True) else "no", f"{s['num_parameters']:,}",
                     "-" if r is None else f"{r['ate_p']:.3f}", "-" if r is None else f"{r['edr_pct']:.2f}"])
    return _table(["file", "method", "model", "IMU", "augmentation", "parameters", "test ATE_p (m)", "test EDR (%)"],
                  rows)


def _training_data(trained: list[tuple[str, dict[str, Any]]]) -> str:
    sets = sorted({(r["data"], r["train_flights"], r["val_flights"]) for _, s in trained for r in lineage(s)})
    lines = ["Simulated flights collected by `tio-gym collect` (docs/design.md section 6), split 70:15:15 per scene "
             "with the canonical paths in the test split only. The training runs read these pools of folders:", ""]
    lines += [f"- `{d}`: {n_tr} training and {n_va} validation flights" for d, n_tr, n_va in sets]
    lines += ["", "Every flight starts with the drone held still before frame 0 (`SimConfig.rest_s`; the training "
              "table gives the period of each file's last run). A model whose IMU is calibrated at rest takes every "
              "IMU window less the offsets read over that period (`estimator/imu_calibration.py`)."]
    return "\n".join(lines)


def _training(trained: list[tuple[str, dict[str, Any]]]) -> str:
    if not trained:
        return "No checkpoint with a training summary."
    rows = []
    for name, s in trained:
        runs = lineage(s)
        # train_wall_s counts every epoch of a resumed run; a summary without it has wall_s, the time of the
        # process that finished the run.
        wall = sum(r.get("train_wall_s", r.get("wall_s", float("nan"))) for r in runs)
        partial = any(r.get("resumed") and "train_wall_s" not in r for r in runs)
        rows.append([f"`{name}.pt`", " + ".join(str(r["epochs_run"]) for r in runs),
                     " + ".join(str(r["global_step"]) for r in runs),
                     f"{s['best_epoch']} ({s['best_val'].get('ate_p', float('nan')):.3f} m)",
                     f"{s['train_frames_per_s']:.0f}", f"{wall / 60:.1f} min" + (" (after a resume)" if partial else ""),
                     _rest(s)])
    tc = trained[0][1]["train_config"]
    scale_min = sorted({r["train_config"]["loss"].get("scale_min_path_m", 0.0) for _, s in trained
                        for r in lineage(s) if r["train_config"]["aux_start_frac"] < 1} - {0.0})
    bullets = [
        f"Windows of {tc['window']} frames, batch {tc['batch_size']}, AdamW at lr {tc['lr']:g} with a cosine schedule "
        f"and {tc['warmup_frac']:.0%} warm-up, except where a run's command sets `--window` or `--lr`.",
        "The paper's degradation augmentation (lost views, missing pixels, range noise) where the table above says so.",
        "The objective each command names: the paper's auxiliary loss terms off for the first `--aux-start` of the "
        "steps and at the paper's weights from `--aux-full`. 1 and 1 train on L_step alone (the paper's single-step "
        "ablation), 0 and 0 on the paper's objective from the first step."
        + (" L_scale counts only windows with at least " + " or ".join(f"{m:g} m" for m in scale_min)
           + " of true path (estimator/losses.py)." if scale_min else ""),
        "The best checkpoint by validation ATE, on a 2-core CPU machine without a GPU."]
    return (_table(["file", "epochs (per run)", "optimiser steps (per run)", "best epoch of the last run (val ATE)",
                    "train frames/s", "wall", "at rest before frame 0"], rows) + "\n\n" + "\n".join(f"- {b}" for b in bullets))


def _recipes(trained: list[tuple[str, dict[str, Any]]], report: dict[str, Any]) -> str:
    folders = sorted({f for _, s in trained for r in lineage(s) for f in r["data"].split()},
                     key=lambda f: (f != "data/paper", f))
    lines = ["The datasets, then each file's training runs in order: a run with `--init` fine-tunes the file the "
             "run before it shipped.", "", "```bash"] + [collect_command(f) for f in folders] + ["```"]
    for name, s in trained:
        lines += ["", f"`{name}.pt`:", ""]
        if line := recipe_command(name, s):
            lines += ["```bash", line, "```", "", f"Its {s['recipe']['stages']} stages as they ran:", ""]
        lines += ["```bash"] + [train_command(name, r) for r in lineage(s)] + ["```"]
        for run in lineage(s):
            if w := run.get("warm_start_from"):
                ws = run.get("warm_start") or {"loaded": [], "kept": []}
                n = len(ws["loaded"])
                lines += ["", f"The `{name}` run on `{run['data']}` was warm-started from `{w['path']}` (SHA-256 "
                              f"`{w['sha256']}...`): the {n} of its {n + len(ws['kept'])} tensors that model shares in "
                              "name and shape, the others freshly initialised."]
    summaries = dict(trained)
    for name, spread in report.get("seeds", {}).items():
        line = recipe_command(name, summaries[name]) if name in summaries else None
        if line is not None and len(spread["rows"]) > 1:
            lines += ["", f"`{name}`'s other seeds (not shipped: the seeds table under Evaluation), each the recipe's "
                          "command with its seed and run folder:", "", "```bash"]
            lines += [line.removesuffix(" --ship") + f" --seed {r['seed']} --out {_run_root(r['checkpoint'])}"
                      for r in spread["rows"][1:]] + ["```"]
    lines += ["", "The evaluation and this card:", "", "```bash",
              f"tio-gym eval-estimator --data {report['data']} --model-card{seed_options(report)}", "```"]
    return "\n".join(lines)


def _run_root(checkpoint: str) -> str:
    """The --out of the recipe run whose last stage wrote `checkpoint` (OUT/stageN/VARIANT/best.pt)."""
    parts = Path(checkpoint).parts
    return str(Path(*parts[:-3])) if len(parts) > 3 and parts[-3].startswith("stage") else str(Path(checkpoint).parent)


def seed_options(report: dict[str, Any]) -> str:
    """eval-estimator's --seed-checkpoints options that give the report's seeds."""
    return "".join(f" --seed-checkpoints {n}={r['checkpoint']}" for n, spread in report.get("seeds", {}).items()
                   for r in spread["rows"][1:])


def seeds_table(report: dict[str, Any], cite: str = "") -> str:
    """The seeds table: each variant trained with several seeds, its figures per seed, mean and spread; cite goes
    before the colon of its lead-in (docs/RESULTS.md's source number)."""
    seeds = report.get("seeds") or {}
    if not seeds:
        return ""
    rows = []
    for name, spread in seeds.items():
        for r in spread["rows"]:
            rows.append([name, str(r["seed"]), f"`{r['sha256']}`", f"{r['ate_p']:.3f}", f"{r['ate_p_aligned']:.3f}",
                         f"{r['edr_pct']:.2f}"])
        m, sd = spread["mean"], spread["std"]
        rows.append([f"**{name}, mean +- std ({spread['n']} seeds)**", "", "", f"{m['ate_p']:.3f} +- {sd['ate_p']:.3f}",
                     f"{m['ate_p_aligned']:.3f} +- {sd['ate_p_aligned']:.3f}",
                     f"{m['edr_pct']:.2f} +- {sd['edr_pct']:.2f}"])
    return ("The same recipe trained with other seeds (the first row of each variant is the shipped file; the "
            f"spread is the sample standard deviation, as the paper reports its learned models over three seeds){cite}:\n\n"
            + _table(["variant", "seed", "SHA-256", "ATE_p (m)", "ATE_p aligned (m)", "EDR (%)"], rows) + "\n\n")


def _by(report: dict[str, Any], key: str) -> str:
    cols = sorted(next(iter(report[key].values())))
    return _table(["method", *cols], [[m, *(f"{by[k]:.3f}" for k in cols)] for m, by in report[key].items()])


def _agreement(report: dict[str, Any]) -> str:
    parts = []
    if "agreement" in report:
        rows = [[m, f"{int(h)} frame{'s' if int(h) > 1 else ''}", *(f"{v:.2f}" for v in a["corr"] + a["slope"])]
                for m, by_h in report["agreement"].items() if not m.startswith("zero motion")
                for h, a in sorted(by_h.items(), key=lambda kv: int(kv[0]))]
        parts += ["Pearson correlation and least-squares slope (1 = unbiased, below 1 = the motion shrunk) of the "
                  "predicted against the true body-frame translation, summed over one frame and over one second "
                  "(15 frames) (`estimator.metrics.increment_agreement`):", "",
                  _table(["method", "horizon", "corr x", "corr y", "corr z", "slope x", "slope y", "slope z"], rows)]
    skip = ("zero motion", "IMU dead")
    if "agreement_by_condition" in report:
        names = list(next(iter(report["agreement_by_condition"].values())))
        rows = [[m, *(f"{c['slope'][0]:.2f} / {c['slope'][1]:.2f} ({c['num_windows'][0]} / {c['num_windows'][1]})"
                      for c in by_c.values())]
                for m, by_c in report["agreement_by_condition"].items() if not m.startswith(skip)]
        parts += ["", "The one-second slope on body x / y over only the windows of each condition "
                  "(`estimator.evaluate.CONDITIONS`: *views* is the larger valid-zone share of the two views along the "
                  "axis, *yaw* the true yaw rate; windows per axis in brackets):", "", _table(["method", *names], rows)]
    if "agreement_by_trajectory" in report:
        kinds = sorted(next(iter(report["agreement_by_trajectory"].values())))
        rows = [[m, *(f"{by_k[k]['slope'][0]:.3f} / {by_k[k]['slope'][1]:.3f} ({by_k[k]['corr'][0]:.3f} / "
                      f"{by_k[k]['corr'][1]:.3f})" for k in kinds)]
                for m, by_k in report["agreement_by_trajectory"].items() if not m.startswith(skip)]
        parts += ["", "By trajectory kind: the one-second slope on body x / y (a path flown a few per cent short of its "
                  "true length ends that many per cent of the way off; correlation on x / y in brackets):", "",
                  _table(["method", *kinds], rows)]
    return "\n".join(parts) if parts else "Not evaluated."


def _ablation(report: dict[str, Any]) -> str:
    a = report.get("input_ablation")
    if a is None:
        return "No fused checkpoint was evaluated."
    rows = [[r["method"], f"{r['ate_p']:.3f}", f"{r['edr_pct']:.2f}",
             *(f"{v:.2f}" for v in a["slope_1s"][r["method"]] + a["corr_1s"][r["method"]])] for r in a["rows"]]
    return (f"`{a['variant']}.pt` evaluated with one input's information removed at inference "
            "(`estimator.evaluate.ablate_inputs`: every IMU sample at rest, or the ToF scene seen but never moving), "
            "with its one-second slope and correlation per body axis. A slope that collapses names the input the "
            "translation comes from; an ATE that rises while the slopes hold points at the rotation (a heading error "
            "turns the whole path):\n\n"
            + _table(["method", "ATE_p (m)", "EDR (%)", "slope x", "slope y", "slope z", "corr x", "corr y", "corr z"],
                     rows))


def _envelope(report: dict[str, Any]) -> str:
    e = report.get("envelope")
    if not e:
        return "The test flights' envelope was not recorded."
    return ("The flights' envelope (every test frame; median / 99th percentile / maximum): true speed "
            f"{e['speed_mps_p50']:.2f} / {e['speed_mps_p99']:.2f} / {e['speed_mps_max']:.2f} m/s, horizontal "
            f"acceleration {e['acc_xy_mps2_p50']:.2f} / {e['acc_xy_mps2_p99']:.2f} / {e['acc_xy_mps2_max']:.2f} m/s^2, "
            f"tilt {e['tilt_deg_p50']:.1f} / {e['tilt_deg_p99']:.1f} / {e['tilt_deg_max']:.1f} deg. A closed loop that "
            "flies faster or banks harder (`tio-gym fly` reports each episode's maxima) asks the models for motion "
            "they have not seen.")


def card_fields(report: dict[str, Any], checkpoint_dir: str | os.PathLike = CHECKPOINT_DIR) -> dict[str, str]:
    """The template's FIELDS from `evaluate_all`'s report and the training summaries in checkpoint_dir."""
    trained = _trained(Path(checkpoint_dir))
    gyro = any(r["method"].endswith(", gyro attitude") for r in report["rows"])
    return {
        "data": str(report["data"]), "files": _files(trained, report), "training_data": _training_data(trained),
        "training": _training(trained), "recipes": _recipes(trained, report),
        "test_flights": str(report["test_flights"]), "realism": str(report.get("realism", "datasheet")),
        "main_table": markdown_table(report["rows"]), "seeds": seeds_table(report),
        "gyro_note": ("A row '..., gyro attitude' is the same checkpoint with its delta_phi replaced by the attitude "
                      "increments of the IMU windows less the flight's at-rest offsets (`StreamingOdometry(rotation="
                      "\"gyro\")`, `tio-gym fly --estimator-rotation gyro`, the envs' default): the model's translation "
                      "on the calibrated gyro's attitude, a deviation from the paper's Eq. 1.\n\n") if gyro else "",
        "by_scene": _by(report, "ate_by_scene"), "by_trajectory": _by(report, "ate_by_trajectory"),
        "agreement": _agreement(report), "ablation": _ablation(report), "envelope": _envelope(report)}


def write_model_card(report: dict[str, Any], checkpoint_dir: str | os.PathLike = CHECKPOINT_DIR,
                     template: str | os.PathLike = TEMPLATE, out_dir: str | os.PathLike | None = None) -> Path:
    """Write out_dir/MODEL_CARD.md (default checkpoint_dir, whose training summaries it describes) from the
    template and `evaluate_all`'s report (atomically); returns its path."""
    text = Path(template).read_text().format_map(card_fields(report, checkpoint_dir))
    folder = Path(checkpoint_dir if out_dir is None else out_dir)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "MODEL_CARD.md"
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)
    return path
