"""The report of a `tio-gym stress` sweep: figures from the cell results (mean and sample std over seeds,
with counts), the Markdown report with the paper comparison, and the PNG figures (tio_gym.stress)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from envs.degradation import VIEW_LOSS_MODES
from envs.tof import VIEW_NAMES
from tio_gym.training import VARIANTS
from tio_gym.stress_config import (
    ATTENTION_MIN_SPEED_M_S, CLOSED_ENV_ID, IMU_REFERENCE, REFERENCE_SOURCES, Cell, StressConfig,
)

# The paper's figures the sweep is compared against (Experiments: directional degradation, controlled missing).
PAPER_VIEW_LOSS_REL_ATE_PCT = {"cross_attention": 57.0, "concat": 152.0}  # mean over 1-5 lost views
PAPER_MAX_AUG_ATE_RATIO_AT_70 = 2.5  # the augmented model stays below this multiple of its clean ATE
PAPER_TIO_ATE_M, PAPER_AIRIO_ATE_M = 0.118, 0.351  # m, the paper's main table: TIO-Former and AirIO (IMU) ATE_p
# A model whose clean ATE is not below this fraction of the zero-motion ATE has learnt too little motion for
# its robustness to mean anything (our threshold: 10 % better than holding still).
NO_MOTION_LEARNT_FRAC = 0.9


def _stat(values: list[float]) -> dict[str, float | int]:
    """Mean, sample std (0 for one value) and count."""
    v = np.asarray(values, dtype=np.float64)
    return {"mean": float(v.mean()), "std": float(v.std(ddof=1)) if len(v) > 1 else 0.0, "n": int(len(v))}


def summarise(config: StressConfig, cells: list[Cell], done: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """The sweep's figures from its cell results (module docstring)."""
    res = {c.key: done[c.key]["result"] for c in cells}
    by = {(c.experiment, c.variant, c.degradation, c.seed, c.scene): res[c.key] for c in cells}
    out: dict[str, Any] = {}
    for exp, variants, degr in (
        ("views", config.view_variants, [(m, k, f"view_loss={k}:{m}") for m in config.view_modes
                                         for k in config.view_counts]),
        ("pixels", config.pixel_variants, [(config.pixel_mode, r, f"pixel_loss={r:g}:{config.pixel_mode}")
                                           for r in config.pixel_ratios]),
    ):
        if exp not in config.experiments:
            continue
        table = {}
        for v in variants:
            clean = by[(exp, v, "", 0, "")]
            ate0 = float(np.mean(clean["ate_p"]))
            rows = [{"mode": None, "level": 0, "degradation": "", "ate_p": _stat([ate0]),
                     "rel_ate_pct": _stat([0.0]), "ate_ratio": _stat([1.0]),
                     "failure_pct": _stat([100.0 * float(np.mean(clean["failed"]))]), "segments": len(clean["ate_p"])}]
            for mode, level, d in degr:
                per = [by[(exp, v, d, s, "")] for s in config.seeds]
                ates = [float(np.mean(p["ate_p"])) for p in per]
                rows.append({"mode": mode, "level": level, "degradation": d, "ate_p": _stat(ates),
                             "rel_ate_pct": _stat([100.0 * (a / ate0 - 1.0) for a in ates]),
                             "ate_ratio": _stat([a / ate0 for a in ates]),
                             "failure_pct": _stat([100.0 * float(np.mean(p["failed"])) for p in per]),
                             "segments": len(per[0]["ate_p"])})
            table[v] = {"label": VARIANTS[v].label, "clean_ate_p": ate0, "rows": rows}
        out[exp] = table
    for name, key in (("zero_motion", "reference"), (IMU_REFERENCE, "reference_imu")):
        if ("reference", name, "", 0, "") in by:
            ref = by[("reference", name, "", 0, "")]
            out[key] = {"ate_p": float(np.mean(ref["ate_p"])), "failure_pct": 100.0 * float(np.mean(ref["failed"])),
                        "segments": len(ref["ate_p"])}
    if "views" in out:
        out["views_headline"] = {
            v: {"fusion": VARIANTS[v].model.fusion,
                "mean_rel_ate_pct": float(np.mean([r["rel_ate_pct"]["mean"] for r in t["rows"][1:]])),
                "mean_ate_increase_m": float(np.mean([r["ate_p"]["mean"] - t["clean_ate_p"] for r in t["rows"][1:]])),
                "mean_failure_pct": float(np.mean([r["failure_pct"]["mean"] for r in t["rows"][1:]]))}
            for v, t in out["views"].items()}
    if "pixels" in out:
        top = max(config.pixel_ratios)
        out["pixels_headline"] = {
            v: {"augment": VARIANTS[v].augment, "fusion": VARIANTS[v].model.fusion, "ratio": top,
                "ate_ratio": next(r["ate_ratio"] for r in t["rows"][1:] if r["level"] == top),
                "failure_pct": next(r["failure_pct"] for r in t["rows"][1:] if r["level"] == top)}
            for v, t in out["pixels"].items()}
    if "closed" in config.experiments:
        def episodes(variant: str, deg: str, scene: str) -> list:
            """Every closed-loop episode of one variant, degradation and scene, over the seeds."""
            return [e for s in config.seeds for e in by[("closed", variant, deg, s, scene)]["episodes"]]

        rows = []
        sources = [(r, "") for r in config.closed_references] + [(config.closed_variant, d)
                                                                  for d in config.closed_degradations]
        for variant, d in sources:
            per_seed = []
            for s in config.seeds:
                eps = [e for scene in config.scenes for e in by[("closed", variant, d, s, scene)]["episodes"]]
                per_seed.append(eps)
            per_scene = {scene: episodes(variant, d, scene) for scene in config.scenes}
            # Scenes where every episode equals its clean one: the degradation changed nothing the loop saw.
            same = ([] if not d or "" not in config.closed_degradations else
                    [scene for scene, eps in per_scene.items() if eps == episodes(variant, "", scene)])
            rows.append({
                "state_source": variant if variant in REFERENCE_SOURCES else "estimator", "variant": variant,
                "degradation": d,
                "success_pct": _stat([100.0 * np.mean([e["success"] for e in eps]) for eps in per_seed]),
                "crash_pct": _stat([100.0 * np.mean([e["crashed"] for e in eps]) for eps in per_seed]),
                "final_error_m": _stat([float(np.median([e["final_error_m"] for e in eps])) for eps in per_seed]),
                "ate_m": _stat([float(np.mean([e["ate_m"] for e in eps])) for eps in per_seed]),
                "episodes": sum(len(eps) for eps in per_seed),
                "same_as_clean_scenes": same,
                "by_scene": {scene: {
                    "success_pct": 100.0 * float(np.mean([e["success"] for e in eps])),
                    "crash_pct": 100.0 * float(np.mean([e["crashed"] for e in eps]))}
                    for scene, eps in per_scene.items()}})
        out["closed"] = rows
    if "sensors" in config.experiments:
        out["sensors"] = _sensors(config, cells, res)
    if "attention" in config.experiments:
        r = by[("attention", config.attention_variant, "", 0, "")]
        sums, counts = np.array(r["attention_sum"]), np.array(r["counts"])
        mean = np.where(counts[:, None] > 0, sums / np.maximum(counts, 1)[:, None], np.nan)
        out["attention"] = {"variant": config.attention_variant, "motion": list(VIEW_NAMES), "views": list(VIEW_NAMES),
                            "mean": mean.tolist(), "frames": counts.tolist(),
                            "diagonal_share": float(np.nanmean(np.diag(mean)))}
    return out


def _pm(s: dict[str, float], digits: int = 1, unit: str = "") -> str:
    return f"{s['mean']:.{digits}f}{unit} ± {s['std']:.{digits}f}" if s["n"] > 1 else f"{s['mean']:.{digits}f}{unit}"


def _sensor_label(folder: str) -> str:
    """The sensor model a dataset folder was recorded with, read from its first file's `config` attribute:
    for a simulated folder its realism, and "no noise" when both sensors' noise was off; for a folder of
    `tio-gym import-bag` the real sensors, "recorded" with its bag (or the number of bags)."""
    from tio_gym.dataset import read_attrs

    files = sorted(Path(folder).glob("*.h5"))
    if not files:
        return "unknown"
    config = read_attrs(files[0])["config"]
    if "bag" in config:
        return f"recorded ({Path(config['bag']).name})" if len(files) == 1 else f"recorded ({len(files)} bags)"
    label = config.get("realism", "datasheet")
    if not config["tof"]["noise"] and not config["imu"]["noise"]:
        label += ", no noise"
    return label


def _sensors(config: StressConfig, cells: list[Cell], res: dict[str, Any]) -> dict[str, Any]:
    """Per sensor variant: its ATE on each sensor folder and the multiple of its ATE on config.data."""
    out = {}
    for v in config.sensor_variants:
        rows = []
        for c in cells:
            if c.experiment == "sensors" and c.variant == v:
                folder = dict(c.context)["data"]
                r = res[c.key]
                rows.append({"data": folder, "sensor": _sensor_label(folder), "ate_p": float(np.mean(r["ate_p"])),
                             "failure_pct": 100.0 * float(np.mean(r["failed"])), "segments": len(r["ate_p"])})
        nominal = rows[0]["ate_p"]
        for r in rows:
            r["ate_ratio"] = r["ate_p"] / nominal
        out[v] = {"label": VARIANTS[v].label, "nominal_ate_p": nominal, "rows": rows}
    return out


def report_markdown(config: StressConfig, summary: dict[str, Any]) -> str:
    """The sweep's report: tables (mean ± std over seeds, with counts), the paper comparison, figures."""
    n_seeds = len(config.seeds)
    lines = ["# tio-gym stress report", "",
             f"Dataset `{config.data}` (test split, 4-7 m segments"
             + (f", at most {config.max_segments}" if config.max_segments else "") + f"); checkpoints "
             f"`{config.checkpoints}`; seeds {list(config.seeds)}. Each figure is the mean ± sample std over "
             f"the {n_seeds} seed(s); with one trained model per variant the seeds vary the degradation draws "
             "and the episodes, not the training. Failure: a segment whose EDR exceeds 20 %.", ""]
    if "reference" in summary:
        r = summary["reference"]
        lines += [f"Reference: holding the initial pose (zero motion) scores ATE_p {r['ate_p']:.3f} m and "
                  f"{r['failure_pct']:.1f} % failures on these {r['segments']} segments. An estimator near that "
                  "figure has learnt little of the motion from its ToF, and losing ToF cannot cost it much: read "
                  "the relative increases below against each model's clean ATE.", ""]
    if "reference_imu" in summary:
        r = summary["reference_imu"]
        lines += [f"The learned IMU-only model (`{IMU_REFERENCE}`) scores ATE_p {r['ate_p']:.3f} m and "
                  f"{r['failure_pct']:.1f} % failures on them: the level a fused model falls back towards as it "
                  "loses its ToF.", ""]
    if "views" in summary:
        lines += ["## Lost views (open loop)", "",
                  "Relative ATE increase against the clean run (ATE_K / ATE_clean - 1) and the failure rate.", ""]
        lines += ["| variant | mode | K | ATE_p (m) | rel. ATE increase (%) | failure (%) | segments x seeds |",
                  "| --- | --- | --- | --- | --- | --- | --- |"]
        for v, t in summary["views"].items():
            for r in t["rows"]:
                lines.append(f"| {t['label']} | {r['mode'] or 'clean'} | {r['level']} | {_pm(r['ate_p'], 3)} | "
                             f"{_pm(r['rel_ate_pct'])} | {_pm(r['failure_pct'])} | "
                             f"{r['segments']} x {r['ate_p']['n']} |")
        lines += ["", "Mean over K = " + ", ".join(map(str, config.view_counts)) + " and the modes "
                  + ", ".join(config.view_modes) + ", against the paper (Fig. on directional degradation):", ""]
        lines += ["| variant | fusion | mean rel. ATE increase (%) | paper (%) | mean failure (%) |",
                  "| --- | --- | --- | --- | --- |"]
        head = summary["views_headline"]
        for v, h in head.items():
            paper = PAPER_VIEW_LOSS_REL_ATE_PCT.get(h["fusion"])
            lines.append(f"| {VARIANTS[v].label} | {h['fusion']} | {h['mean_rel_ate_pct']:.1f} | "
                         f"{'-' if paper is None else f'{paper:.0f}'} | {h['mean_failure_pct']:.1f} |")
        ref_ate = summary["reference"]["ate_p"] if "reference" in summary else None
        clean = {v: t["clean_ate_p"] for v, t in summary["views"].items()}
        lines += ["", _views_verdict(head, clean, ref_ate), "", _views_absolute(head, summary["views"]), ""]
        if "reference" in summary:
            ref = summary["reference"]["ate_p"]
            lines += ["Clean ATE against holding still: " + "; ".join(
                f"{t['label']} {t['clean_ate_p']:.3f} m ({100 * (t['clean_ate_p'] / ref - 1):+.0f} % against "
                f"{ref:.3f} m)" for t in summary["views"].values()) + ".", ""]
        lines += ["![views](views.png)", ""]
    if "pixels" in summary:
        lines += ["## Missing pixels (open loop)", "",
                  f"Mode `{config.pixel_mode}`; the largest ratio lies outside the training perturbations "
                  "(rho up to 0.5).", "",
                  "| variant | missing ratio | ATE_p (m) | ATE / clean | failure (%) | segments x seeds |",
                  "| --- | --- | --- | --- | --- | --- |"]
        for v, t in summary["pixels"].items():
            for r in t["rows"]:
                lines.append(f"| {t['label']} | {r['level']:g} | {_pm(r['ate_p'], 3)} | {_pm(r['ate_ratio'], 2)} | "
                             f"{_pm(r['failure_pct'])} | {r['segments']} x {r['ate_p']['n']} |")
        ref_ate = summary["reference"]["ate_p"] if "reference" in summary else None
        clean = {v: t["clean_ate_p"] for v, t in summary["pixels"].items()}
        imu_ate = summary["reference_imu"]["ate_p"] if "reference_imu" in summary else None
        lines += ["", _pixels_verdict(summary["pixels_headline"], clean, ref_ate, imu_ate), "",
                  "![pixels](pixels.png)", ""]
    if "closed" in summary:
        lines += ["## Closed loop: the waypoint follower on the estimate", "",
                  f"`{CLOSED_ENV_ID}`, scenes {', '.join(config.scenes)}, {config.closed_episodes} episode(s) per "
                  f"scene and seed, reference shaping {'on' if config.closed_reference_shaping else 'off'}, "
                  f"estimator runtime {config.closed_runtime}, attitude from the {config.closed_rotation}. "
                  "Success: every waypoint reached within 0.25 m "
                  "(true position).", "",
                  "| state source | degradation | success (%) | crash (%) | median final error (m) | ATE of the "
                  "estimate (m) | episodes |", "| --- | --- | --- | --- | --- | --- | --- |"]
        for r in summary["closed"]:
            lines.append(f"| {r['state_source']} | {r['degradation'] or 'none'} | {_pm(r['success_pct'])} | "
                         f"{_pm(r['crash_pct'])} | {_pm(r['final_error_m'], 2)} | {_pm(r['ate_m'], 2)} | "
                         f"{r['episodes']} |")
        for r in summary["closed"]:
            if r.get("same_as_clean_scenes"):
                lines += ["", f"Under `{r['degradation']}` every episode in {', '.join(r['same_as_clean_scenes'])} is "
                          "identical to its clean episode: the degradation changed nothing the loop saw there (a "
                          "`no_return` material that already returns nothing where the drone flies, envs/materials.py, "
                          "or one the scene does not hold)."]
        lines += ["", "By scene (success / crash %, all seeds):", "",
                  "| state source | degradation | " + " | ".join(config.scenes) + " |",
                  "| --- | --- |" + " --- |" * len(config.scenes)]
        for r in summary["closed"]:
            cells = [f"{r['by_scene'][s]['success_pct']:.0f} / {r['by_scene'][s]['crash_pct']:.0f}"
                     for s in config.scenes]
            lines.append(f"| {r['state_source']} | {r['degradation'] or 'none'} | " + " | ".join(cells) + " |")
        lines += ["", "![closed loop](closed.png)", ""]
    if "attention" in summary:
        a = summary["attention"]
        lines += ["## View attention by direction of motion", "",
                  f"Mean IMU-guided attention of `{a['variant']}` (mean over heads) on the clean test segments, "
                  f"rows the dominant body-frame direction of the true motion (frames faster than "
                  f"{ATTENTION_MIN_SPEED_M_S} m/s), columns the views. A uniform split is 0.167.", "",
                  "| motion | frames | " + " | ".join(VIEW_NAMES) + " |", "| --- | --- |" + " --- |" * 6]
        for i, name in enumerate(VIEW_NAMES):
            vals = " | ".join("-" if math.isnan(x) else f"{x:.3f}" for x in a["mean"][i])
            lines.append(f"| {name} | {a['frames'][i]} | {vals} |")
        lines += ["", f"Mean weight on the view facing the motion: {a['diagonal_share']:.3f} (uniform 0.167).", "",
                  "![attention](attention.png)", ""]
    if "sensors" in summary:
        lines += ["## Sensor models the estimator was not trained on (open loop)", "",
                  "The same test paths recorded under other sensor models; each ATE_p also as a multiple of the "
                  "model's ATE_p on the dataset above (the first row). A model that keys on the geometry stays "
                  "near 1x; one that learnt its training sensor's error as a cue does not.", "",
                  "| variant | sensor model | data | ATE_p (m) | x nominal | failure (%) | segments |",
                  "| --- | --- | --- | --- | --- | --- | --- |"]
        for t in summary["sensors"].values():
            for r in t["rows"]:
                lines.append(f"| {t['label']} | {r['sensor']} | `{Path(r['data']).name}` | {r['ate_p']:.3f} | "
                             f"{r['ate_ratio']:.2f} | {r['failure_pct']:.1f} | {r['segments']} |")
        lines.append("")
    run = summary.get("run", {})
    if run:
        lines += [f"{run['cells']} cells ({run['resumed']} resumed from an earlier run) on the `{run['backend']}` "
                  f"backend with {run['workers']} worker(s): {run['wall_s']:.0f} s wall, "
                  f"{run['cell_s_total']:.0f} s of cell time.", ""]
        for variant, message in run.get("left_out", {}).items():
            lines += [f"Left out of its comparison, `{variant}`: {message}.", ""]
    return "\n".join(lines)


def _views_verdict(head: dict[str, dict[str, float]], clean: dict[str, float], reference: float | None) -> str:
    """The paper comparison of the lost-view sweep; `clean` holds each variant's clean ATE [m] and
    `reference` the zero-motion ATE [m] on the same segments (None when not run)."""
    ca = [v for v, h in head.items() if h["fusion"] == "cross_attention"]
    cc = [v for v, h in head.items() if h["fusion"] == "concat"]
    if not (ca and cc):
        return "The paper's comparison needs one cross-attention and one concat variant."
    a, c = head[ca[0]]["mean_rel_ate_pct"], head[cc[0]]["mean_rel_ate_pct"]
    pa, pc = PAPER_VIEW_LOSS_REL_ATE_PCT["cross_attention"], PAPER_VIEW_LOSS_REL_ATE_PCT["concat"]
    text = (f"The paper: cross-attention {pa:.0f} % against concatenation {pc:.0f} % (cross-attention degrades "
            f"{pc - pa:.0f} points less). Here: {a:.1f} % against {c:.1f} % ({c - a:+.1f} points); sizes "
            f"{a - pa:+.1f} points from the paper's cross-attention figure, {c - pc:+.1f} from its concatenation "
            "figure. ")
    learnt = reference is None or clean[ca[0]] < NO_MOTION_LEARNT_FRAC * reference
    if a >= c:
        return text + "**The simulation disagrees with the paper's direction**: cross-attention does not degrade less."
    if not learnt:
        return text + (f"**This does not reproduce the paper's finding**: the cross-attention model's clean ATE "
                       f"({clean[ca[0]]:.3f} m) is no better than holding still ({reference:.3f} m), so it has "
                       "little ToF information to lose; its small increase reflects what it has not learnt, "
                       "not robustness.")
    return text + "The direction agrees with the paper."


def _views_absolute(head: dict[str, dict[str, float]], views: dict[str, dict[str, Any]]) -> str:
    """The lost-view comparison in metres: a relative increase divides by each model's own clean ATE, so the
    model with the lower clean ATE shows a larger relative increase for the same metres lost."""
    ca = [v for v, h in head.items() if h["fusion"] == "cross_attention"]
    cc = [v for v, h in head.items() if h["fusion"] == "concat"]
    if not (ca and cc):
        return ""
    rows_a, rows_c = views[ca[0]]["rows"][1:], views[cc[0]]["rows"][1:]
    lower = sum(ra["ate_p"]["mean"] < rc["ate_p"]["mean"] for ra, rc in zip(rows_a, rows_c))
    return (f"In metres: the cross-attention model's ATE is the lower in {lower} of {len(rows_a)} degraded cells "
            f"(mode x K); its mean ATE increase is {100 * head[ca[0]]['mean_ate_increase_m']:.1f} cm against "
            f"{100 * head[cc[0]]['mean_ate_increase_m']:.1f} cm for concatenation.")


def _pixels_verdict(head: dict[str, dict[str, Any]], clean: dict[str, float], reference: float | None,
                    imu_only: float | None = None) -> str:
    """The paper comparison of the missing-pixel sweep, one sentence per fusion with an augmented and an
    unaugmented variant (`clean`, `reference` as in _views_verdict; `imu_only` the learned IMU-only model's
    ATE [m] on the same segments, None when not run)."""
    limit = PAPER_MAX_AUG_ATE_RATIO_AT_70
    top = next(iter(head.values()))["ratio"]
    text = (f"The paper: at 70 % missing pixels the augmented model keeps ATE under {limit}x its clean value "
            f"while the unaugmented one diverges. Here, at {100 * top:.0f} %:")
    pairs = 0
    for fusion in dict.fromkeys(h["fusion"] for h in head.values()):
        aug = [v for v, h in head.items() if h["fusion"] == fusion and h["augment"]]
        raw = [v for v, h in head.items() if h["fusion"] == fusion and not h["augment"]]
        if not (aug and raw):
            continue
        pairs += 1
        a, r = head[aug[0]], head[raw[0]]
        ok_aug = a["ate_ratio"]["mean"] < limit
        diverged = r["ate_ratio"]["mean"] >= limit or r["failure_pct"]["mean"] >= 50.0
        text += (f" {fusion} fusion: augmented {a['ate_ratio']['mean']:.2f}x (failure {a['failure_pct']['mean']:.0f} %),"
                 f" unaugmented {r['ate_ratio']['mean']:.2f}x (failure {r['failure_pct']['mean']:.0f} %). ")
        ga, gr = 100 * (a["ate_ratio"]["mean"] - 1), 100 * (r["ate_ratio"]["mean"] - 1)
        text += (f"Augmentation {'reduces' if ga < gr else 'does not reduce'} the ATE increase ({ga:+.0f} % "
                 f"against {gr:+.0f} %{', as in the paper' if ga < gr else ''}). ")
        text += ("The augmented model stays under the bound" if ok_aug else
                 f"**The augmented model exceeds the paper's bound by {a['ate_ratio']['mean'] - limit:.2f}x**")
        text += ("; the unaugmented one diverges (as the paper)." if diverged else
                 f"; **the unaugmented one does not diverge here** (ATE under {limit}x clean, failure under 50 %), "
                 "unlike the paper.")
        if not diverged and imu_only is not None:
            text += (f" It ends at {r['ate_ratio']['mean'] * clean[raw[0]]:.3f} m, against {imu_only:.3f} m for the "
                     f"learned IMU-only model, which is itself {imu_only / clean[raw[0]]:.2f}x the unaugmented model's "
                     f"clean ATE: a model that loses its ToF falls back towards the IMU-only level, and with this "
                     f"simulator's IMU that level lies under the {limit}x bound (the paper's own learned IMU "
                     f"baseline, AirIO {PAPER_AIRIO_ATE_M} m, is {PAPER_AIRIO_ATE_M / PAPER_TIO_ATE_M:.1f}x its "
                     f"TIO-Former's {PAPER_TIO_ATE_M} m).")
        weak = [v for v in (aug[0], raw[0]) if reference is not None and clean[v] >= NO_MOTION_LEARNT_FRAC * reference]
        if weak:
            text += (" These figures say little where a model's clean ATE is no better than holding still ("
                     + ", ".join(f"{v} {clean[v]:.3f} m" for v in weak) + f" against {reference:.3f} m): such a "
                     "model relies little on the pixels it loses.")
    if not pairs:
        return "The paper's comparison needs an augmented and an unaugmented variant of one fusion."
    return text


# ------------------------------------------------------------------------------------------- figures


def _save(fig: Any, path: Path) -> Path:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def figures(summary: dict[str, Any], out: Path) -> list[Path]:
    """Write the sweep's PNG figures into out; their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    if "views" in summary:
        modes = sorted({r["mode"] for t in summary["views"].values() for r in t["rows"][1:]},
                       key=VIEW_LOSS_MODES.index)
        fig, axes = plt.subplots(2, len(modes), figsize=(4 * len(modes), 6.5), squeeze=False)
        for j, mode in enumerate(modes):
            for v, t in summary["views"].items():
                rows = [r for r in t["rows"][1:] if r["mode"] == mode]
                k = [r["level"] for r in rows]
                for i, key in enumerate(("rel_ate_pct", "failure_pct")):
                    axes[i, j].errorbar(k, [r[key]["mean"] for r in rows], yerr=[r[key]["std"] for r in rows],
                                        marker="o", capsize=3, label=t["label"])
            axes[0, j].set(title=f"{mode} view loss", ylabel="relative ATE increase (%)")
            axes[1, j].set(xlabel="lost views K", ylabel="failure rate (%)")
        axes[0, 0].legend(fontsize=8)
        paths.append(_save(fig, out / "views.png"))
    if "pixels" in summary:
        fig, axes = plt.subplots(1, 2, figsize=(10, 4))
        for v, t in summary["pixels"].items():
            rho = [r["level"] for r in t["rows"]]
            for ax, key in zip(axes, ("ate_p", "failure_pct")):
                ax.errorbar(rho, [r[key]["mean"] for r in t["rows"]], yerr=[r[key]["std"] for r in t["rows"]],
                            marker="o", capsize=3, label=t["label"])
        axes[0].set(xlabel="missing-pixel ratio", ylabel="ATE_p (m)")
        axes[1].set(xlabel="missing-pixel ratio", ylabel="failure rate (%)")
        axes[0].legend(fontsize=8)
        paths.append(_save(fig, out / "pixels.png"))
    if "closed" in summary:
        rows = summary["closed"]
        names = [(r["state_source"] if r["state_source"] != "estimator" else r["degradation"] or "estimator, clean")
                 for r in rows]
        x = np.arange(len(rows))
        fig, ax = plt.subplots(figsize=(max(6, 1.3 * len(rows)), 4))
        for off, key, label in ((-0.2, "success_pct", "success"), (0.2, "crash_pct", "crash")):
            ax.bar(x + off, [r[key]["mean"] for r in rows], 0.4, yerr=[r[key]["std"] for r in rows], capsize=3,
                   label=label)
        ax.set_xticks(x, names, rotation=30, ha="right", fontsize=8)
        ax.set(ylabel="% of episodes", ylim=(0, 105), title="waypoint follower, closed loop")
        ax.legend(fontsize=8)
        paths.append(_save(fig, out / "closed.png"))
    if "attention" in summary:
        a = summary["attention"]
        fig, ax = plt.subplots(figsize=(5.5, 4.5))
        im = ax.imshow(np.array(a["mean"], dtype=float), cmap="magma", vmin=0)
        ax.set_xticks(range(6), VIEW_NAMES)
        ax.set_yticks(range(6), [f"{m} ({n})" for m, n in zip(VIEW_NAMES, a["frames"])])
        ax.set(xlabel="view", ylabel="dominant motion (frames)", title="IMU-guided view attention")
        fig.colorbar(im, ax=ax)
        paths.append(_save(fig, out / "attention.png"))
    return paths
