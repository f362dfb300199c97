"""The realism calibration report: where the learned estimators stand on a realism preset's flights against
the paper's real ones, and what each imperfection of the preset contributes.

Procedure (`tio-gym calibrate-realism`):

1. Every variant in the checkpoint folder, trained from scratch on the preset's training flights, is
   evaluated open loop on the preset's held-out test split (4-7 m segments from the true initial pose, no
   alignment, docs/design.md section 10; and after evo's rigid alignment, the form the paper's ATE:EDR
   proportions match, estimator.metrics). Each ATE is given as a multiple of the TIO-Former's beside the
   same multiple on the paper's real flights (Tables I, III and IV of the paper, three-seed means).
2. Sensitivity: for each imperfection of the flight preset (envs.realism.TERMS), the same test paths are
   recorded with that one imperfection off (`flight-TERM`, `collect --split test`) and the same models
   are evaluated on them. The table gives each baseline's ATE ratio with the term off: how much of the
   ratio that term carries at inference. (Retraining per term would also show what the models learn to
   use; it costs one training per term and variant.)
"""

from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path
from typing import Any

from tio_gym.dataset import file_sha256

# ATE_p [m] and EDR [%] on the paper's real flights (mean over three seeds): Table I (TIO-Former, Naive),
# Table III (sensor modality, coverage, range representation, fusion) and Table IV (memory).
PAPER = {
    "tio_former": (0.118, 7.18), "imu_only": (0.816, 39.48), "tof_only": (0.156, 8.76),
    "naive": (0.462, 28.46), "concat": (0.128, 7.82), "memoryless": (0.525, 32.04),
    "single_frame": (0.306, 14.29), "down_only": (0.937, 47.52), "lateral_only": (0.129, 7.29),
}
# ATE_p [m] and EDR [%] of the paper's learned inertial odometry baselines on the same real flights (Table I,
# mean over three seeds): how much motion the real drone's IMU carries for a learner built for it.
PAPER_IMU_LEARNERS = {"AirIO": (0.351, 24.49), "TLIO": (1.084, 57.46)}
# The calibration's targets: each sensor-only baseline's ATE as a multiple of the TIO-Former's (issue card).
TARGET_RATIOS = {"imu_only": (5.0, 9.0), "tof_only": (1.1, 1.6)}
SENSITIVITY_BASELINES = ("tio_former", "imu_only", "tof_only")
# The parts of the realism model (envs.realism.TERMS) whose errors reach each sensor-only baseline's inputs: the
# vehicle and the air move the flown path, which both sensors see.
BASELINE_INPUTS = {"imu_only": {"imu", "quad", "air"}, "tof_only": {"tof", "quad", "air"}}


def split_folder(data: str | os.PathLike, realism: str) -> Path:
    """Where `collect --preset paper --realism REALISM --split test` writes next to `data` (data/paper-...)."""
    parent = Path(data).parent
    return parent / f"paper-{realism.replace(':', 'x')}-test"


def _evaluate(models: dict[str, Any], folder: str | os.PathLike) -> dict[str, dict[str, float]]:
    from estimator.evaluate import evaluate
    from tio_gym.training import load_split

    test = load_split(folder, "test")
    return {n: {k: float(v) for k, v in evaluate(m, test, name=n, keep_trajectories=False)["row"].items()
                if k != "method"} for n, m in models.items()}


CACHE_FILE = "evaluations.json"  # OUT/evaluations.json: each evaluation of the run, kept across restarts


def _cached_evaluate(models: dict[str, Any], digests: dict[str, str], folder: str | os.PathLike,
                     cache: Path) -> dict[str, dict[str, float]]:
    """_evaluate of the models not yet in `cache` (a JSON object keyed by test folder, variant and checkpoint
    SHA-256, `digests`), each result written to it atomically as soon as it is known, so that a stopped run resumes where it
    was; an unreadable cache file counts as empty."""
    try:
        done = json.loads(cache.read_text()) if cache.is_file() else {}
    except (OSError, ValueError):
        done = {}
    if not isinstance(done, dict):
        done = {}
    out: dict[str, dict[str, float]] = {}
    for n, m in models.items():
        key = f"{Path(folder).resolve()}|{n}|{digests[n]}"
        if key not in done:
            done[key] = _evaluate({n: m}, folder)[n]
            cache.parent.mkdir(parents=True, exist_ok=True)
            tmp = cache.with_name(f".{cache.name}.tmp")
            tmp.write_text(json.dumps(done, indent=1))
            os.replace(tmp, cache)
        out[n] = done[key]
    return out


def calibrate(checkpoints: str | os.PathLike, data: str | os.PathLike, realism: str = "flight",
              terms: tuple[str, ...] | None = None, workers: int = 2, out_dir: str | os.PathLike = "runs/calibrate",
              progress: bool = True, jobs: list | None = None) -> dict[str, Any]:
    """Run the procedure of the module docstring; returns the report and writes OUT/calibration.json and
    OUT/realism.md (and OUT/evaluations.json, each evaluation as it finishes: a rerun into the same OUT evaluates
    only what is missing). terms: the imperfections of the sensitivity table (default every TERMS entry; () skips
    it); their test sets are collected where missing, with `workers` processes, from the test split of
    `jobs` (default the paper preset's, tio_gym.collect.paper_jobs: the job list `data` was collected from)."""
    from envs.realism import TERMS, sim_config
    from estimator.checkpoint import load_checkpoint
    from tio_gym.collect import collect, paper_jobs
    from tio_gym.training import VARIANTS

    ckpt = Path(checkpoints)
    names = [n for n in VARIANTS if (ckpt / f"{n}.pt").is_file()]
    if "tio_former" not in names:
        raise FileNotFoundError(f"{ckpt}: no tio_former.pt; the ratios are to the TIO-Former's ATE")
    models = {n: load_checkpoint(ckpt / f"{n}.pt")[0] for n in names}
    digests = {n: file_sha256(ckpt / f"{n}.pt") for n in names}  # read once: the cache keys of every evaluation
    cache = Path(out_dir) / CACHE_FILE
    t0 = time.time()
    nominal = _cached_evaluate(models, digests, data, cache)
    segment_m = _mean_segment_length(data)
    ref, ref_aligned = nominal["tio_former"]["ate_p"], nominal["tio_former"]["ate_p_aligned"]
    rows = []
    for n in names:
        r = nominal[n]
        paper = PAPER.get(n)
        rows.append({"variant": n, "ate_p": r["ate_p"], "edr_pct": r["edr_pct"], "ratio": r["ate_p"] / ref,
                     "ate_p_aligned": r["ate_p_aligned"], "ratio_aligned": r["ate_p_aligned"] / ref_aligned,
                     "endpoint_share": r["ate_p"] / (r["edr_pct"] / 100.0 * segment_m),
                     "endpoint_share_aligned": r["ate_p_aligned"] / (r["edr_pct"] / 100.0 * segment_m),
                     "paper_endpoint_share": paper[0] / (paper[1] / 100.0 * segment_m) if paper else None,
                     "paper_ate_p": paper[0] if paper else None,
                     "paper_ratio": paper[0] / PAPER["tio_former"][0] if paper else None,
                     "target": TARGET_RATIOS.get(n)})
    terms = tuple(TERMS) if terms is None else tuple(terms)
    for t in terms:
        if t not in TERMS:
            raise ValueError(f"unknown realism term {t!r}; expected one of {', '.join(TERMS)}")
    base = [n for n in SENSITIVITY_BASELINES if n in models]
    sensitivity = []
    for t in terms:
        folder = split_folder(data, f"{realism}-{t}")
        if not (folder / "manifest.json").is_file():
            collect(paper_jobs(0) if jobs is None else jobs, folder, sim_config(f"{realism}-{t}"), workers=workers,
                    progress=progress, only_split="test")
        res = _cached_evaluate({n: models[n] for n in base}, digests, folder, cache)
        sensitivity.append({"term": t, "data": str(folder),
                            "ate_p": {n: res[n]["ate_p"] for n in base},
                            "ratio": {n: res[n]["ate_p"] / res["tio_former"]["ate_p"] for n in base}})
    report = {"date": time.strftime("%Y-%m-%d %H:%M"), "machine": f"{platform.machine()}, {os.cpu_count()} CPUs",
              "command": f"tio-gym calibrate-realism --checkpoints {ckpt} --data {data} --realism {realism}"
                         + ("" if set(terms) == set(TERMS) else " --terms" + "".join(f" {t}" for t in terms)),
              "checkpoints": str(ckpt), "data": str(data), "realism": realism, "mean_segment_m": segment_m, "rows": rows,
              "sensitivity": sensitivity, "wall_s": time.time() - t0}
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "calibration.json").write_text(json.dumps(report, indent=1))
    (out / "realism.md").write_text(markdown(report))
    return report


def _mean_segment_length(data: str | os.PathLike) -> float:
    """Mean true path length [m] of the 4-7 m evaluation segments of the test split of `data`."""
    from estimator.data import segment_sequences
    from estimator.metrics import path_length
    from tio_gym.training import load_split

    segs = segment_sequences(load_split(data, "test"))
    return float(sum(path_length(s.pos) for s in segs) / len(segs))


def _fmt(v: float | None, spec: str = ".3f") -> str:
    return "-" if v is None else format(v, spec)


def markdown(report: dict[str, Any]) -> str:
    """The report as a markdown page: the values and their sources, the ratios, the sensitivity table."""
    from envs.realism import FLIGHT_AIR, FLIGHT_IMU, FLIGHT_QUAD, FLIGHT_TOF, TERMS

    lines = [f"# Realism calibration: `{report['realism']}`", "",
             f"Generated {report['date']} on {report['machine']} by `{report['command']}`.", "",
             "Procedure: `tio_gym/calibration.py`. Values and their sources: `envs/realism.py` "
             "(each value's comment names its datasheet, paper or firmware source, or says it is an "
             "engineering estimate).", "", "## The flight preset's values", ""]
    for title, values in (("ToF", FLIGHT_TOF), ("IMU", FLIGHT_IMU), ("vehicle", FLIGHT_QUAD), ("air", FLIGHT_AIR)):
        lines.append(f"- {title}: " + ", ".join(f"`{k}={v:g}`" if isinstance(v, float) else f"`{k}={v}`"
                                                 for k, v in values.items()))
    lines += ["", "## Open-loop accuracy on the held-out test split", "",
              "| variant | ATE_p (m) | EDR (%) | x TIO-Former | ATE_p aligned (m) | x TIO-Former (aligned) | "
              "paper ATE_p (m) | paper x TIO-Former | target |",
              "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in report["rows"]:
        target = "-" if r["target"] is None else f"{r['target'][0]:g}-{r['target'][1]:g}x"
        lines.append(f"| {r['variant']} | {r['ate_p']:.3f} | {r['edr_pct']:.2f} | {r['ratio']:.2f} | "
                     f"{r['ate_p_aligned']:.3f} | {r['ratio_aligned']:.2f} | "
                     f"{_fmt(r['paper_ate_p'])} | {_fmt(r['paper_ratio'], '.2f')} | {target} |")
    rows = {r["variant"]: r for r in report["rows"]}
    if "tio_former" in rows and "imu_only" in rows:
        tio_ate, tio_edr = PAPER["tio_former"]
        ours = rows["imu_only"]
        lines += ["", "## The IMU side against the real IMU's information", "",
                  "EDR needs no alignment, so it compares with the paper's figures directly. The paper's "
                  "IMU-only ablation is one learner on the real IMU; its inertial baselines (Table I) are others, "
                  "on the same flights. The one built for drones, AirIO, drifts less than the ablation: the real "
                  "IMU carries at least AirIO's share of the motion.", "",
                  "| IMU-only learner | ATE_p (m) | EDR (%) | x TIO-Former (ATE_p) | x TIO-Former (EDR) |",
                  "| --- | --- | --- | --- | --- |",
                  f"| imu_only, here | {ours['ate_p']:.3f} ({ours['ate_p_aligned']:.3f} aligned) | "
                  f"{ours['edr_pct']:.2f} | {ours['ratio']:.2f} ({ours['ratio_aligned']:.2f} aligned) | "
                  f"{ours['edr_pct'] / rows['tio_former']['edr_pct']:.2f} |",
                  f"| IMU-only ablation, paper | {PAPER['imu_only'][0]:.3f} | {PAPER['imu_only'][1]:.2f} | "
                  f"{PAPER['imu_only'][0] / tio_ate:.2f} | {PAPER['imu_only'][1] / tio_edr:.2f} |"]
        for name, (ate, edr) in PAPER_IMU_LEARNERS.items():
            lines.append(f"| {name}, paper | {ate:.3f} | {edr:.2f} | {ate / tio_ate:.2f} | {edr / tio_edr:.2f} |")
    lines += ["", "## Which ATE the paper reports", "",
              f"Each ATE as a share of the endpoint error (EDR x the mean segment length, "
              f"{report['mean_segment_m']:.2f} m here; the paper's 4-7 m protocol gives about the same). An "
              "open-loop drift from the true initial pose, scored without alignment, gives about 0.75 (the RMSE "
              "of an error growing from zero); after evo's rigid alignment about 0.4. The paper's Table I and III "
              "figures give 0.26-0.40 for every method, the proportion of an aligned ATE.", "",
              "| variant | unaligned | aligned | paper |", "| --- | --- | --- | --- |"]
    for r in report["rows"]:
        lines.append(f"| {r['variant']} | {r['endpoint_share']:.2f} | {r['endpoint_share_aligned']:.2f} | "
                     f"{_fmt(r['paper_endpoint_share'], '.2f')} |")
    if report["sensitivity"]:
        base = list(report["sensitivity"][0]["ratio"])
        lines += ["", "## Sensitivity: each imperfection off at inference", "",
                  "| term off | " + " | ".join(f"{n} ATE_p (m)" for n in base) + " | "
                  + " | ".join(f"{n} x TIO-Former" for n in base if n != "tio_former") + " |",
                  "| --- |" + " --- |" * (2 * len(base) - 1)]
        lines.append("| (none) | " + " | ".join(f"{rows[n]['ate_p']:.3f}" for n in base) + " | "
                     + " | ".join(f"{rows[n]['ratio']:.2f}" for n in base if n != "tio_former") + " |")
        for s in report["sensitivity"]:
            lines.append(f"| {s['term']} | " + " | ".join(f"{s['ate_p'][n]:.3f}" for n in base) + " | "
                         + " | ".join(f"{s['ratio'][n]:.2f}" for n in base if n != "tio_former") + " |")
        spreads = []
        for n in base:
            untouched = [s["ate_p"][n] for s in report["sensitivity"] if s["term"] in TERMS
                         and not set(TERMS[s["term"]]) & BASELINE_INPUTS.get(n, set(TERMS[s["term"]]))]
            if untouched:
                vals = [rows[n]["ate_p"], *untouched]
                spreads.append(f"{n} {min(vals):.3f}-{max(vals):.3f} m over {len(untouched)} such terms")
        if spreads:
            lines += ["", "A baseline's ATE over the terms that leave its inputs as they are (the ToF terms for "
                      "imu_only, the IMU terms for tof_only) moves only with the random draws of its test sets "
                      "(envs.simulation.sensor_streams keeps a ToF term's draws apart from the IMU's); that spread is "
                      "the table's resolution: " + "; ".join(spreads) + "."]
    return "\n".join(lines) + "\n"
