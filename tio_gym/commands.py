"""The sub-commands of `tio-gym`: argument parsing and printing; the work lives in their modules."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

from envs.onboard import ACTION_MODES
from envs.registration import ENV_IDS
from envs.scenes import SCENE_NAMES
from envs.state_source import (DEFAULT_ESTIMATOR_ROTATION, DEFAULT_ESTIMATOR_RUNTIME, ESTIMATOR_ROTATIONS,
                                ESTIMATOR_RUNTIMES, STATE_SOURCES)
from policies.rl import ALGOS
from policies.trajectories import TRAJECTORY_KINDS
from tio_gym.bench import BENCHES
from tio_gym.command_registry import command
from tio_gym.collect import CLOSED_LOOP_KINDS, POLICY_PREFIX


class _Names(Sequence[str]):
    """A `choices=` list read on first use (parsing the option, or its command's --help), so that building the
    parser does not import torch for the names. Give its option a metavar (argparse lists the choices of an option
    without one as it is added) and name the choices in the help with %(choices)s."""

    def __init__(self, load: Callable[[], Iterable[str]]) -> None:
        self._load = load
        self._names: tuple[str, ...] | None = None

    def _get(self) -> tuple[str, ...]:
        if self._names is None:
            self._names = tuple(self._load())
        return self._names

    def __getitem__(self, i: Any) -> Any:
        return self._get()[i]

    def __len__(self) -> int:
        return len(self._get())


def _variant_names() -> list[str]:
    from tio_gym.training import VARIANTS

    return list(VARIANTS)


def _geometries() -> tuple[str, ...]:
    from estimator.model import GEOMETRIES

    return GEOMETRIES


def _imu_calibrations() -> tuple[str, ...]:
    from estimator.model import IMU_CALIBRATIONS

    return IMU_CALIBRATIONS


VARIANT_NAMES = _Names(_variant_names)


def _recipe_names() -> tuple[str, ...]:
    from tio_gym.recipes import RECIPES

    return tuple(RECIPES)


def _memory_name(text: str) -> str:
    from estimator.memory import MemorySpec

    try:
        MemorySpec.parse(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None
    return text


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def _nonnegative_int(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def _finite_float(text: str, zero_ok: bool) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
    if not ((value >= 0.0 if zero_ok else value > 0.0) and value < float("inf")):
        raise argparse.ArgumentTypeError(f"must be a finite number {'>=' if zero_ok else '>'} 0, got {text}")
    return value


def _velocity_filter(text: str):
    from envs.onboard import parse_velocity_filter

    try:
        return parse_velocity_filter(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _positive_float(text: str) -> float:
    return _finite_float(text, zero_ok=False)


def _nonnegative_float(text: str) -> float:
    return _finite_float(text, zero_ok=True)


def _collect_trajectory(text: str) -> str:
    if text in TRAJECTORY_KINDS + CLOSED_LOOP_KINDS or text.startswith(POLICY_PREFIX):
        return text
    raise argparse.ArgumentTypeError(f"invalid choice: {text!r} (expected one of "
                                     f"{', '.join(TRAJECTORY_KINDS + CLOSED_LOOP_KINDS)} or {POLICY_PREFIX}PATH)")


def _collect_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", choices=["paper", "agile", "curved"],
                   help="paper: the paper-sized dataset (10,260 s, 5 scenes); agile: 8,200 s of random flights at "
                        "the closed-loop policies' pace (0.55 m/s mean, up to 1.2 m/s; tio_gym.collect.AGILE_TRAJECTORY); "
                        "curved: 8,200 s of random flights with helical arc legs (tio_gym.collect.CURVED_TRAJECTORY)")
    p.add_argument("--scene", choices=SCENE_NAMES, help="scene name")
    p.add_argument("--trajectory", type=_collect_trajectory, metavar="KIND|policy:PATH",
                   help=f"flight path ({', '.join(TRAJECTORY_KINDS)}), or flights flown in closed loop on ground "
                        "truth: explore, the reactive explorer (policies.explore); policy:PATH, the stable-baselines3 "
                        "policy .zip at PATH with its .flight.json settings, in the env of the task its name or its "
                        "policy.json gives (tio_gym.collect.policy_env_id); a Waypoints policy's flight ends when "
                        "it has reached every waypoint")
    p.add_argument("--sequences", type=_positive_int, default=1, help="number of flights (default 1)")
    p.add_argument("--seed", type=int, default=0, help="seed of the first flight (default 0)")
    p.add_argument("--duration", type=float, default=60.0, help="seconds per flight (default 60)")
    p.add_argument("--workers", type=_positive_int, default=1, help="worker processes (default 1)")
    p.add_argument("--no-noise", action="store_true", help="turn every sensor noise source off")
    p.add_argument("--split", choices=["train", "val", "test"], default=None,
                   help="record only the flights of this split (as a full collection splits them), e.g. test "
                        "sets of other sensor models for the same paths")
    _realism_arg(p)
    _backend_args(p)


def _realism(text: str) -> str:
    from envs.realism import parse_realism

    try:
        parse_realism(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None
    return text


def _realism_arg(p: argparse.ArgumentParser) -> None:
    from envs.realism import DEFAULT_REALISM, REALISM_PRESETS

    p.add_argument("--realism", type=_realism, default=DEFAULT_REALISM,
                   help=f"sensing realism preset, NAME or NAME:ERROR_SCALE with NAME in {', '.join(REALISM_PRESETS)} "
                        f"(default {DEFAULT_REALISM}; envs.realism)")


def _backend_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--backend", choices=["local", "ray"], default="local",
                   help="local: a process pool of --workers (default); ray: Ray tasks, on --address or a "
                        "local Ray instance of --workers CPUs")
    p.add_argument("--address", default=None, help="Ray cluster address (HOST:PORT, ray://HOST:PORT or auto)")


@command("collect", "record flights flown on ground truth into a dataset folder (HDF5 + manifest.json)",
         _collect_args)
def collect_cmd(args: argparse.Namespace) -> dict[str, Any]:
    from envs.realism import DEFAULT_REALISM, sim_config
    from tio_gym.collect import PRESETS, collect, plan_jobs

    if args.preset:
        if args.scene or args.trajectory:
            raise ValueError(f"--preset {args.preset} fixes the scenes and trajectories; drop --scene/--trajectory")
        jobs = PRESETS[args.preset](args.seed)
        suffix = ("" if args.realism == DEFAULT_REALISM else "-" + args.realism.replace(":", "x")) \
            + ("-nonoise" if args.no_noise else "") + (f"-{args.split}" if args.split else "")
        out = args.out if args.out != "runs/collect" else f"data/{args.preset}{suffix}"
    else:
        if not args.scene or not args.trajectory:
            raise ValueError("collect needs --scene and --trajectory (or --preset paper|agile|curved)")
        jobs = plan_jobs(args.scene, args.trajectory, args.sequences, args.seed, args.duration)
        out = args.out
    config = sim_config(args.realism)
    if args.no_noise:
        config = config.without_noise()
    summary = collect(jobs, out, config, workers=args.workers, backend=args.backend, address=args.address,
                      only_split=args.split)
    print(f"{summary['files']} files in {summary['out']} ({summary['written']} written, "
          f"{summary['skipped']} already complete): {summary['flight_s']:.0f} s, {summary['length_m']:.0f} m")
    for err in summary["failed"]:
        print(f"failed: {err}")
    if summary["failed"]:
        raise RuntimeError(f"{len(summary['failed'])} flights failed; the others were written")
    return summary


def _inspect_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("path", help="a sequence file (.h5) or a dataset folder")
    p.add_argument("--frame", type=int, default=None, help="frame whose ToF grids to plot (default: middle)")


@command("inspect", "summarise a sequence file or dataset and plot it", _inspect_args)
def inspect_cmd(args: argparse.Namespace) -> dict[str, Any]:
    from tio_gym.inspect import inspect_path

    summary = inspect_path(args.path, args.out, args.frame)
    print(json.dumps(summary, indent=1))
    return summary


def _import_bag_args(p: argparse.ArgumentParser) -> None:
    from tio_gym.bags import BagImportConfig

    d = BagImportConfig()
    p.add_argument("bags", nargs="+", metavar="BAG", help="ROS 1 .bag files or ROS 2 bag folders")
    p.add_argument("--tof-topic", default=d.tof_topic, help=f"nlink_parser/TofsenseMCascade topic (default {d.tof_topic})")
    p.add_argument("--imu-topic", default=d.imu_topic, help=f"sensor_msgs/Imu topic (default {d.imu_topic})")
    p.add_argument("--pose-topic", default=None,
                   help="ground truth, nav_msgs/Odometry or geometry_msgs/PoseStamped (default: none; the files are "
                        "marked as having no truth)")
    p.add_argument("--views", default=None,
                   help="the cascade's node id of each view, front,right,back,down,left,up (default: the ids of "
                        f"--extrinsics, else {','.join(map(str, d.views))})")
    p.add_argument("--extrinsics", default=None, metavar="FILE",
                   help="YAML of each view's node id and sensor mounting in the body frame: views: {front: {id: 0, "
                        "position_m: [0.02, 0, 0], boresight: [1, 0, 0], up: [0, 0, 1]}, right: ...}, every view "
                        "named, keys left out taking docs/design.md section 4's mounting (tio_gym.bags.read_views_file); "
                        "recorded in each file's config (default: the design's mounting)")
    p.add_argument("--status-map", default=",".join(f"{c}:{m}" for c, m in d.status_table),
                   help="sensor status code -> the project's, CODE:CODE comma-separated; other codes read as no "
                        "target, 255 with range 0 (default 0:0,4:4,10:10)")
    p.add_argument("--stamps", choices=["header", "record"], default=d.stamps,
                   help="IMU and pose times from the messages' header stamps (default) or the bag's record times; "
                        "ToF frames always take the record time")
    p.add_argument("--split", choices=["train", "val", "test"], default=d.split,
                   help=f"the manifest split of the imported flights (default {d.split})")
    p.add_argument("--scene", default=d.scene, help=f"scene name in the files and manifest (default {d.scene})")


def _int_list(text: str, what: str) -> list[int]:
    try:
        return [int(v) for v in text.split(",")]
    except ValueError:
        raise ValueError(f"{what} {text!r}: expected comma-separated integers") from None


@command("import-bag", "ROS 1 / ROS 2 bags of real flights (TOFSense-M cascade, IMU, optional poses) into a "
         "dataset folder (HDF5 + manifest.json), one file per bag", _import_bag_args)
def import_bag_cmd(args: argparse.Namespace) -> dict[str, Any]:
    from tio_gym.bags import BagImportConfig, import_bags, resolve_views

    table = []
    for pair in args.status_map.split(","):
        code, _, mapped = pair.partition(":")
        table.append(tuple(_int_list(f"{code},{mapped}", f"--status-map entry {pair!r}")))
    views = None if args.views is None else _int_list(args.views, "--views")
    config = BagImportConfig(tof_topic=args.tof_topic, imu_topic=args.imu_topic, pose_topic=args.pose_topic,
                             status_table=tuple(table), stamps=args.stamps, split=args.split, scene=args.scene,
                             **resolve_views(views, args.extrinsics))
    summary = import_bags(args.bags, args.out, config)
    for f in summary["files"]:
        dropped = sum(f["dropped_cascades"].values())
        print(f"{f['file']}: {f['frames']} frames, {f['duration_s']:.1f} s, {f['imu_samples']} IMU samples "
              f"({f['rest_s']:.1f} s at rest before frame 0), truth {f['ground_truth']}"
              + (f", {f['length_m']:.1f} m" if f["ground_truth"] != "none" else "")
              + (f"; {dropped} malformed cascades dropped" if dropped else ""))
    dev = summary["extrinsics_deviation"]
    if dev["max_angle_deg"] > 0 or dev["max_position_m"] > 0:
        print(f"extrinsics of {summary['extrinsics_file']}: up to {dev['max_angle_deg']:.2f} deg and "
              f"{1e3 * dev['max_position_m']:.1f} mm from docs/design.md section 4's mounting, which the shipped "
              "estimator assumes (recorded in each file's config)")
    print(f"{len(summary['files'])} files and manifest.json in {summary['out']}")
    return summary


def _bench_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--only", nargs="+", choices=list(BENCHES), default=None,
                   help="run only these benchmarks (default: all)")
    p.add_argument("--realism", type=_realism, default=None,
                   help="sensing realism of the simulator and env benchmarks (default: the envs' default, "
                        "envs.realism.DEFAULT_REALISM)")


@command("bench", "speed and memory figures, each beside its target", _bench_args)
def bench_cmd(args: argparse.Namespace) -> dict[str, Any]:
    from tio_gym import bench

    figures = bench.run(args.only, args.realism)
    print(bench.table(figures))
    return {"figures": bench.as_json(figures)}


def _train_est_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, nargs="+",
                   help="dataset folder(s) with manifest.json; several pool their train and val splits")
    p.add_argument("--variant", choices=VARIANT_NAMES, default="tio_former", metavar="VARIANT",
                   help="model variant: %(choices)s (default %(default)s)")
    p.add_argument("--epochs", type=_positive_int, default=30, help="training epochs (default 30)")
    p.add_argument("--max-steps-per-epoch", type=_positive_int, default=None, help="cap optimiser steps per epoch")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=_positive_int, default=2, help="torch CPU threads (default 2)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/<variant>/last.pt")
    p.add_argument("--aux-start", type=float, default=0.35,
                   help="fraction of training before the auxiliary loss terms start (default 0.35; 1 = L_step only)")
    p.add_argument("--aux-full", type=float, default=0.65,
                   help="fraction of training at which they reach the paper's weights (default 0.65)")
    p.add_argument("--init", default=None,
                   help="start from this checkpoint's weights (same architecture): fine-tuning")
    p.add_argument("--warm-start", default=None,
                   help="start from the tensors of this checkpoint (any variant) that match in name and shape, "
                        "e.g. the fused model's ToF branch for tof_only")
    p.add_argument("--lr", type=_positive_float, default=None,
                   help="peak AdamW learning rate (default: the variant's recipe, tio_gym.training.Variant.lr)")
    p.add_argument("--window", type=_positive_int, default=64,
                   help="increments per training and validation window [frames] (default 64)")
    p.add_argument("--horizons-p", type=_positive_int, nargs="+", default=None, metavar="H",
                   help="horizons of the multi-horizon position loss L_mh^p [frames] (default: the paper's 4 8 16 32)")
    p.add_argument("--w-mh-p", type=float, default=None, metavar="W",
                   help="weight of L_mh^p in the objective (default: the paper's 0.02)")
    p.add_argument("--imu-calibration", choices=_Names(_imu_calibrations), default=None, metavar="CALIBRATION",
                   help="IMU windows as measured (none) or less the offsets read at rest at the flight's start "
                        "(at_rest); default: the variant's own")
    p.add_argument("--geometry", choices=_Names(_geometries), default=None, metavar="GEOMETRY",
                   help="geometric evidence beside the learned view encoder, of %(choices)s "
                        "(estimator.range_flow); default: the variant's own")
    p.add_argument("--recipe", choices=_Names(_recipe_names), default=None, metavar="RECIPE",
                   help="train by a named recipe of %(choices)s (tio_gym.recipes: every stage's epochs, windows, "
                        "learning rate and loss, from scratch; stages in OUT/stage<k>/); excludes the options "
                        "that set those")
    p.add_argument("--memory", type=_memory_name, default=None, metavar="MEMORY",
                   help="temporal memory (estimator.memory: kv{C}_fifo{S}, kv{W}, gru, none; the paper's kv8_fifo4 "
                        "spans 24 frames); default: the variant's own")
    p.add_argument("--cnn-channels", type=_positive_int, nargs=3, default=None, metavar="C",
                   help="the three convolution widths of the view encoder f_D (default: the variant's own, "
                        "32 64 128); with --recipe, for every stage")
    p.add_argument("--ship", action="store_true",
                   help="copy the best checkpoint to estimator/checkpoints/<variant>.pt of the source checkout "
                        "tio-gym runs from (an installed tio-gym needs --ship-to)")
    p.add_argument("--ship-to", default=None, metavar="DIR",
                   help="ship the best checkpoint as DIR/<variant>.pt instead (implies --ship)")


# train-estimator's options that a recipe sets.
_RECIPE_SETS = ("epochs", "aux_start", "aux_full", "init", "warm_start", "lr", "window", "imu_calibration",
                "geometry", "horizons_p", "w_mh_p", "memory")


def _recipe_conflicts(args: argparse.Namespace) -> list[str]:
    """The options of _RECIPE_SETS given away from their defaults, as flags."""
    defaults = argparse.ArgumentParser()
    _train_est_args(defaults)
    return [f"--{k.replace('_', '-')}" for k in _RECIPE_SETS if getattr(args, k) != defaults.get_default(k)]


@command("train-estimator", "train TIO-Former or a baseline variant on a dataset", _train_est_args)
def train_estimator_cmd(args: argparse.Namespace) -> dict[str, Any]:
    from tio_gym.training import train_variant

    out = args.out if args.out != "runs/train-estimator" else "runs/train"
    if args.recipe is not None:
        from tio_gym.recipes import train_recipe

        if given := _recipe_conflicts(args):
            raise ValueError(f"--recipe {args.recipe} sets the stages' training; drop {', '.join(given)}")
        s = train_recipe(args.recipe, args.variant, args.data, out, seed=args.seed, resume=args.resume,
                         ship=args.ship, ship_to=args.ship_to, max_steps_per_epoch=args.max_steps_per_epoch,
                         threads=args.threads, cnn_channels=args.cnn_channels)
    else:
        s = train_variant(args.variant, args.data, out, args.epochs, seed=args.seed, resume=args.resume,
                          ship=args.ship, ship_to=args.ship_to, max_steps_per_epoch=args.max_steps_per_epoch, threads=args.threads,
                          aux_start=args.aux_start, aux_full=args.aux_full, init=args.init, lr=args.lr,
                          imu_calibration=args.imu_calibration, warm_start=args.warm_start, window=args.window,
                          geometry=args.geometry, horizons_p=args.horizons_p, w_mh_p=args.w_mh_p,
                          memory=args.memory, cnn_channels=args.cnn_channels)
    best = s.get("best_val", {})
    print(f"{args.variant}: best epoch {s.get('best_epoch')} val loss {best.get('loss', float('nan')):.4f} "
          f"val ATE {best.get('ate_p', float('nan')):.3f} m; {s.get('train_frames_per_s', 0):.0f} frames/s; "
          f"best checkpoint {s['best_path']}")
    return s


def _eval_est_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, help="dataset folder with a test split")
    p.add_argument("--variants", nargs="+", choices=VARIANT_NAMES, default=None, metavar="VARIANT",
                   help="checkpoints to evaluate, of %(choices)s (default: every one in estimator/checkpoints)")
    p.add_argument("--checkpoints", default=None, help="folder of <variant>.pt files (default: the shipped ones)")
    p.add_argument("--model-card", action="store_true",
                   help="rewrite MODEL_CARD.md from this evaluation: in --checkpoints if given, else in the source "
                        "checkout's estimator/checkpoints (an installed tio-gym needs --ship-to)")
    p.add_argument("--ship-to", default=None, metavar="DIR", help="write --model-card's MODEL_CARD.md into DIR")
    p.add_argument("--seed-checkpoints", action="append", default=None, metavar="VARIANT=PATH",
                   help="a checkpoint of VARIANT's architecture trained with another seed (repeat for several): the "
                        "variant's figures per seed with their mean and spread, in the table and the model card")
    p.add_argument("--save-trajectories", action="store_true",
                   help="also write each test segment's truth and each method's estimate as TUM files (t x y z qx qy "
                        "qz qw), OUT/trajectories/<flight>_seg<k>_<method>_true.tum and ..._estimate.tum")


@command("eval-estimator", "open-loop metrics on a dataset's test split, against the baselines", _eval_est_args)
def eval_estimator_cmd(args: argparse.Namespace) -> dict[str, Any]:
    from estimator.checkpoint import CHECKPOINT_DIR
    from tio_gym.evaluation import evaluate_all

    card_dir = None
    if args.model_card:  # checked before the evaluation, which takes minutes
        from tio_gym.ship import ESTIMATOR_SHIP_DIR, ship_dir

        card_dir = ship_dir(ESTIMATOR_SHIP_DIR, args.ship_to or args.checkpoints)
    elif args.ship_to is not None:
        raise ValueError("--ship-to names where --model-card writes; give --model-card too")
    seeds: dict[str, list[str]] = {}
    for item in args.seed_checkpoints or []:
        variant, sep, path = item.partition("=")
        if not sep or variant not in VARIANT_NAMES or not path:
            raise ValueError(f"--seed-checkpoints {item!r}: expected VARIANT=PATH with VARIANT one of "
                             f"{', '.join(VARIANT_NAMES)}")
        seeds.setdefault(variant, []).append(path)
    report = evaluate_all(args.data, args.out, args.variants, args.checkpoints or CHECKPOINT_DIR,
                          save_trajectories=args.save_trajectories, seed_checkpoints=seeds)
    if card_dir is not None:
        from tio_gym.model_card import write_model_card

        print(f"model card: {write_model_card(report, checkpoint_dir=args.checkpoints or CHECKPOINT_DIR, out_dir=card_dir)}")
    print((Path(args.out) / "table.md").read_text(), end="")
    for variant, spread in report["seeds"].items():
        m, sd = spread["mean"], spread["std"]
        print(f"{variant} over {spread['n']} seeds: ATE_p {m['ate_p']:.3f} +- {sd['ate_p']:.3f} m, aligned "
              f"{m['ate_p_aligned']:.3f} +- {sd['ate_p_aligned']:.3f} m, EDR {m['edr_pct']:.2f} +- {sd['edr_pct']:.2f} %")
    print(f"test flights: {report['test_flights']}; table, results.json and plots in {args.out}"
          + (f"; {2 * len(report['trajectories'])} TUM files in {Path(args.out) / 'trajectories'}"
             if args.save_trajectories else ""))
    return report


def _export_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--variant", choices=VARIANT_NAMES, default="tio_former", metavar="VARIANT",
                   help="shipped checkpoint to export: %(choices)s (default %(default)s)")
    p.add_argument("--data", required=True, help="dataset whose random test flights (~20 m each, the "
                   "paper's delta_max protocol) supply the parity check")
    p.add_argument("--flights", type=_positive_int, default=5, help="test flights to compare over (default 5)")


@command("export-onnx", "export the streaming estimator step to ONNX and check parity", _export_args)
def export_onnx_cmd(args: argparse.Namespace) -> dict[str, Any]:
    from tio_gym.evaluation import export_and_check

    res = export_and_check(args.variant, args.out, args.data, args.flights)
    print(f"ONNX graph {res['path']}: max position discrepancy {res['max_pos_discrepancy_m'] * 1e3:.4f} mm "
          f"over {res['flights']} flights of up to {res['flight_m_max']:.1f} m ({res['steps']} steps); ORT step {res['ort_step_ms_mean']:.3f} ms mean, "
          f"{res['ort_step_ms_p95']:.3f} ms P95")
    return res


@command("demo", "the main job on the shipped defaults: a flight in the office with the estimators alongside, "
         "a report with metrics and plots", lambda p: None)
def demo_cmd(args: argparse.Namespace) -> dict[str, Any]:
    from tio_gym.demo import run_demo

    figures = run_demo(args.out)
    print(figures["table"])
    print(f"report: {figures['report']}")
    return figures


def _task_params(text: str | None) -> dict[str, Any] | None:
    """--task-params as a JSON object (the task's config fields, envs.tasks)."""
    if text is None:
        return None
    try:
        value = json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"--task-params {text!r} is not JSON ({e.msg}); expected an object like "
                         f"'{{\"count\": 2}}'") from None
    if not isinstance(value, dict):
        raise ValueError(f"--task-params {text!r}: expected a JSON object of the task's config fields")
    return value


def _estimator_rotation_arg(p: argparse.ArgumentParser, policy_default: bool = False) -> None:
    p.add_argument("--estimator-rotation", choices=list(ESTIMATOR_ROTATIONS),
                   default=None if policy_default else DEFAULT_ESTIMATOR_ROTATION,
                   help="where the estimator's attitude increment comes from: gyro (default"
                        + (", or a policy's own from its .flight.json" if policy_default else "")
                        + ": the at-rest calibrated gyro window, with the model's translation) or model (the "
                          "paper's: the model's delta_phi)")


def _fly_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--env", required=True, choices=list(ENV_IDS), help="env id")
    p.add_argument("--policy", required=True, help="waypoint, explore or the path of a stable-baselines3 .zip")
    p.add_argument("--state-source", choices=STATE_SOURCES, default="estimator",
                   help="what the policy flies on (default estimator)")
    p.add_argument("--episodes", type=_positive_int, default=10, help="episodes to fly (default 10)")
    p.add_argument("--workers", type=_positive_int, default=1,
                   help="processes flying the episodes, each a share in an env of its own (default 1: this one); "
                        "the episodes are the same for any count")
    _realism_arg(p)
    p.add_argument("--scene", choices=SCENE_NAMES, default="empty_room", help="scene name (default empty_room)")
    p.add_argument("--seed", type=int, default=0, help="seed of the first episode; episode k uses seed + k")
    p.add_argument("--degradation", default="", help="docs/design.md section 8 string, e.g. view_loss=2:random")
    p.add_argument("--max-steps", type=_positive_int, default=None, help="frames per episode (default: the env's)")
    p.add_argument("--task-params", default=None, help="the task's config fields as JSON, e.g. '{\"count\": 2}'")
    p.add_argument("--estimator-checkpoint", default=None,
                   help="TIO-Former checkpoint for --state-source estimator (default: the shipped one)")
    p.add_argument("--plots", type=_nonnegative_int, default=4, help="episodes to plot (default 4)")
    p.add_argument("--estimator-runtime", choices=list(ESTIMATOR_RUNTIMES), default=DEFAULT_ESTIMATOR_RUNTIME,
                   help="where the estimator's model step runs (default %(default)s: the fastest that computes the "
                        "model, numba's compiled kernel, else onnx with the onnx extra, else torch, eager PyTorch)")
    _estimator_rotation_arg(p, policy_default=True)
    p.add_argument("--max-tilt-deg", type=_positive_float, default=None,
                   help="the onboard loop's limit on the commanded tilt in degrees (default 35; the attitude "
                        "overshoots it by a few): lower keeps the flight nearer the estimator's training envelope "
                        "(its model card)")
    p.add_argument("--max-speed", type=_positive_float, default=None,
                   help="the waypoint follower's horizontal speed cap in m/s (default 0.5)")
    p.add_argument("--action-max-speed", type=_positive_float, default=None,
                   help="velocity mode: the horizontal speed in m/s per axis an action of 1 commands (default 1.0, "
                        "or a PPO/SAC policy's own from its .flight.json)")
    p.add_argument("--velocity-tau-s", type=_nonnegative_float, default=0.0,
                   help="time constant in s of a low-pass on the estimator's frame-difference velocity "
                        "(default 0: none)")
    p.add_argument("--reference-shaping", action=argparse.BooleanOptionalAction, default=None,
                   help="pass velocity commands through the onboard loop's bounded reference shaper "
                        "(1.5 m/s^2, 3 m/s^3): flights within the estimator's training envelope (default: on for "
                        "the waypoint follower, a PPO/SAC policy's own from its .flight.json, else off)")
    p.add_argument("--velocity-filter", type=_velocity_filter, default=None, metavar="source|hold|S,D",
                   help="the onboard loop's velocity: 'source' (default: a PPO/SAC policy's own from its "
                        ".flight.json, else the state source's own: IMU-propagated and corrected towards the "
                        "estimate and the rotor-drag reading for the estimators, held for ground truth), 'hold' "
                        "(the source's velocity held over each frame) or the propagated filter with gains S,D "
                        "(fractions per frame towards the source and the drag reading, default 0.15,0.2)")
    p.add_argument("--save-trajectories", action="store_true",
                   help="also write each episode's true and estimated poses as TUM files (t x y z qx qy qz qw), "
                        "OUT/trajectories/<episode>_true.tum and <episode>_estimate.tum")
    p.add_argument("--minari", default=None, metavar="DATASET_ID",
                   help="also write the episodes (observations, actions, rewards, terminations, truncations, the "
                        "truth and the estimate in the infos) as the Minari dataset DATASET_ID, "
                        "[NAMESPACE/]NAME-vVERSION, under $MINARI_DATASETS_PATH (default ~/.minari/datasets): "
                        "minari.load_dataset(DATASET_ID) loads it; never overwrites one (the minari extra)")


def fly_config(args: argparse.Namespace) -> Any:
    """The tio_gym.fly.FlyConfig of fly's flags (ValueError naming the bad one)."""
    from tio_gym.fly import FlyConfig

    return FlyConfig(env_id=args.env, policy=args.policy, state_source=args.state_source, episodes=args.episodes,
                     scene=args.scene, seed=args.seed, degradation=args.degradation, out_dir=args.out,
                     max_episode_steps=args.max_steps, task_params=_task_params(args.task_params),
                     estimator_checkpoint=args.estimator_checkpoint, plots=args.plots,
                     estimator_runtime=args.estimator_runtime, estimator_rotation=args.estimator_rotation,
                     max_tilt_deg=args.max_tilt_deg, max_speed_mps=args.max_speed,
                     action_max_speed_mps=args.action_max_speed, velocity_tau_s=args.velocity_tau_s,
                     reference_shaping=args.reference_shaping, velocity_filter=args.velocity_filter,
                     save_trajectories=args.save_trajectories, realism=args.realism, workers=args.workers)


@command("fly", "closed-loop episodes of a policy in an env: success, crashes, true error, ATE, coverage",
         _fly_args)
def fly_cmd(args: argparse.Namespace) -> dict[str, Any]:
    from tio_gym.fly import fly

    log = None
    if args.minari is not None:
        from tio_gym.minari_export import EpisodeLog, check_dataset_id

        check_dataset_id(args.minari)  # before flying: a bad or existing id costs no flight
        log = EpisodeLog()
    config = fly_config(args)
    report = fly(config, wrap_env=None if log is None else log.wrap)
    print(report.pop("table"))
    print(f"results.json, table.md and {len(report['plots'])} plots in {args.out}"
          + (f"; {2 * len(report['trajectories'])} TUM files in {Path(args.out) / 'trajectories'}"
             if args.save_trajectories else ""))
    if log is not None:
        from tio_gym.minari_export import write_fly_dataset

        report["minari"] = m = write_fly_dataset(args.minari, log, config)
        print(f"Minari dataset {m['dataset_id']}: {m['episodes']} episodes, {m['steps']} steps in {m['path']}")
    return report


def _train_policy_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--env", required=True, choices=list(ENV_IDS), help="env id")
    p.add_argument("--algo", choices=ALGOS, default="ppo", help="stable-baselines3 algorithm (default ppo)")
    p.add_argument("--steps", type=_positive_int, default=200_000, help="env steps in total (default 200000)")
    p.add_argument("--n-envs", type=_positive_int, default=8, help="simulations in the batch (default 8)")
    p.add_argument("--workers", type=_positive_int, default=1,
                   help="processes flying the batch's simulations, each a slice with its own batched estimator "
                        "step (default 1: this one; at most --n-envs); the same episodes, on more cores")
    p.add_argument("--state-source", choices=STATE_SOURCES, default="estimator",
                   help="what the policy flies on (default estimator)")
    p.add_argument("--scene", default="empty_room",
                   help="scene name, or several comma-separated, flown round-robin over the envs (default empty_room)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--degradation", default="", help="docs/design.md section 8 string")
    p.add_argument("--tof-obs", action="store_true", help="observe the six ToF grids too")
    p.add_argument("--action-mode", choices=ACTION_MODES, default="velocity",
                   help="what an action sets (default velocity; envs.tio_env)")
    p.add_argument("--max-steps", type=_positive_int, default=None, help="frames per episode (default: the env's)")
    p.add_argument("--task-params", default=None, help="the task's config fields as JSON")
    p.add_argument("--checkpoint-every", type=_positive_int, default=None,
                   help="env steps between checkpoints (default 20000)")
    p.add_argument("--estimator-checkpoint", default=None,
                   help="TIO-Former checkpoint for --state-source estimator (default: the shipped one)")
    p.add_argument("--estimator-runtime", choices=list(ESTIMATOR_RUNTIMES), default=DEFAULT_ESTIMATOR_RUNTIME,
                   help="where the estimator's model step runs (default %(default)s: the fastest that computes the "
                        "model, numba's compiled kernel, else onnx with the onnx extra, else torch, eager PyTorch)")
    _estimator_rotation_arg(p)
    p.add_argument("--reference-shaping", action="store_true",
                   help="velocity actions through the onboard loop's bounded reference shaper (as fly's option): "
                        "fly the policy with it too")
    p.add_argument("--action-max-speed", type=_positive_float, default=None,
                   help="velocity mode: the horizontal speed in m/s per axis an action of 1 commands (default 1.0); "
                        "fly the policy with the same value")
    _realism_arg(p)
    p.add_argument("--ship", action="store_true",
                   help="copy the trained policy to policies/pretrained/<algo>_<task>_<state source>.zip of the "
                        "source checkout tio-gym runs from (an installed tio-gym needs --ship-to)")
    p.add_argument("--ship-to", default=None, metavar="DIR",
                   help="ship the trained policy into DIR instead (implies --ship)")


@command("train-policy", "train a policy with stable-baselines3 (PPO or SAC) on batched envs", _train_policy_args)
def train_policy_cmd(args: argparse.Namespace) -> dict[str, Any]:
    from policies.rl import PolicyFlight, ship_policy, task_of, train_policy
    from tio_gym.ship import POLICY_SHIP_DIR, ship_dir

    ship_to = ship_dir(POLICY_SHIP_DIR, args.ship_to) if args.ship or args.ship_to is not None else None
    scenes = [name.strip() for name in args.scene.split(",")]
    env_kwargs: dict[str, Any] = {"state_source": args.state_source, "scene": scenes[0] if len(scenes) == 1 else scenes,
                                  "degradation": args.degradation, "tof_obs": args.tof_obs,
                                  "action_mode": args.action_mode, "max_episode_steps": args.max_steps,
                                  "realism": args.realism}
    if args.estimator_runtime != DEFAULT_ESTIMATOR_RUNTIME or args.estimator_rotation != DEFAULT_ESTIMATOR_ROTATION \
            or args.reference_shaping or args.action_max_speed is not None:
        from envs.flights import FlightConfig
        from tio_gym.fly import action_config

        env_kwargs["flight_config"] = FlightConfig(estimator_runtime=args.estimator_runtime,
                                                   estimator_rotation=args.estimator_rotation,
                                                   action=action_config(args.reference_shaping, args.action_max_speed))
    task_params = _task_params(args.task_params)
    if task_params is not None:
        env_kwargs["task_params"] = task_params
    if args.estimator_checkpoint is not None:
        if args.state_source != "estimator":
            raise ValueError(f"--estimator-checkpoint is used only with --state-source estimator, "
                             f"not {args.state_source!r}")
        from estimator import load_checkpoint

        env_kwargs["model"] = load_checkpoint(args.estimator_checkpoint)[0]
    import shlex

    command_line = "tio-gym train-policy " + " ".join(
        f"--{k.replace('_', '-')}" + ("" if isinstance(v, bool) else f" {shlex.quote(str(v))}")
        for k, v in vars(args).items() if k not in ("command", "json", "ship", "ship_to") and v is not None and v is not False and v != "")
    s = train_policy(args.env, args.algo, args.steps, args.n_envs, args.seed, args.out, env_kwargs,
                     checkpoint_every=args.checkpoint_every, progress=True, workers=args.workers,
                     metadata={"command": command_line, "estimator_checkpoint": args.estimator_checkpoint,
                               "reference_shaping": args.reference_shaping,
                               "action_max_speed_mps": args.action_max_speed})
    print(f"{args.algo} on {args.env} ({args.state_source}, {args.scene}, {args.workers} worker(s)): "
          f"{s['num_timesteps']} steps in {s['wall_s']:.1f} s ({s['steps_per_s']:.0f} env steps/s); "
          f"policy {s['policy']}, "
          f"{len(s['checkpoints'])} checkpoints, TensorBoard logs in {s['tensorboard']}")
    if ship_to is not None:
        scale = {} if args.action_max_speed is None else {"action_max_speed": args.action_max_speed}
        from envs.flights import SOURCE_VELOCITY_FILTERS
        from envs.onboard import velocity_filter_text

        flight = PolicyFlight(reference_shaping=args.reference_shaping, estimator_rotation=args.estimator_rotation,
                              velocity_filter=velocity_filter_text(SOURCE_VELOCITY_FILTERS[args.state_source]),
                              **scale)
        s["shipped"] = str(ship_policy(s["policy"], ship_to / f"{args.algo}_{task_of(args.env)}_{args.state_source}.zip",
                                       flight))
        print(f"shipped {s['shipped']}")
    return s


def _stress_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", choices=["paper", "quick", "closed_loop", "open_loop"], default="paper",
                   help="paper: the full sweep (default); quick: one seed, fewer levels, a few minutes; "
                        "closed_loop: the waypoint follower, 2 seeds x 10 episodes per scene, on the estimator, ground "
                        "truth and IMU dead reckoning; open_loop: the paper sweep's open-loop experiments on 20 test "
                        "segments")
    p.add_argument("--config", default=None, help="YAML sweep file of StressConfig fields, over the preset")
    p.add_argument("--data", default=None, help="dataset folder with a test split (default: the preset's)")
    p.add_argument("--checkpoints", default=None, help="folder of <variant>.pt files (default: the shipped ones)")
    p.add_argument("--seeds", type=int, nargs="+", default=None, help="seeds (default: the preset's)")
    p.add_argument("--scenes", nargs="+", choices=SCENE_NAMES, default=None,
                   help="closed-loop scenes (default: the preset's)")
    p.add_argument("--degradation", action="append", default=None,
                   help="closed-loop degradation string (repeat for several; '' for the clean run)")
    p.add_argument("--max-segments", type=_positive_int, default=None, help="open-loop test segments at most")
    p.add_argument("--sensor-data", nargs="+", default=None,
                   help="dataset folders holding the test paths under other sensor models (the sensors experiment; "
                        "default: the preset's, stress_config.SENSOR_COLLECTIONS; 'none' turns it off)")
    p.add_argument("--realism", type=_realism, default=None,
                   help="the closed-loop envs' sensing realism (default: the preset's, flight)")
    p.add_argument("--episodes", type=_positive_int, default=None,
                   help="closed-loop episodes per scene, degradation and seed")
    p.add_argument("--workers", type=_positive_int, default=1, help="worker processes (default 1)")
    _backend_args(p)


@command("stress", "sweep degradations x scenes x seeds, open and closed loop: report, results and figures",
         _stress_args)
def stress_cmd(args: argparse.Namespace) -> dict[str, Any]:
    import dataclasses

    from tio_gym.stress import stress
    from tio_gym.stress_config import PRESETS, load_config

    config = PRESETS[args.preset]
    if args.config:
        config = load_config(args.config, config)
    overrides = {k: v for k, v in (("data", args.data), ("checkpoints", args.checkpoints), ("seeds", args.seeds),
                                   ("scenes", args.scenes), ("closed_degradations", args.degradation),
                                   ("max_segments", args.max_segments), ("closed_episodes", args.episodes),
                                   ("sensor_data", args.sensor_data), ("closed_realism", args.realism))
                 if v is not None}
    if overrides.get("sensor_data") == ["none"]:
        overrides["sensor_data"] = ()
    config = dataclasses.replace(config, **overrides)
    summary = stress(config, args.out, backend=args.backend, workers=args.workers, address=args.address)
    for v, h in summary.get("views_headline", {}).items():
        print(f"lost views, {v}: mean relative ATE increase {h['mean_rel_ate_pct']:.1f} %, "
              f"mean failure {h['mean_failure_pct']:.1f} %")
    for v, h in summary.get("pixels_headline", {}).items():
        print(f"missing pixels {h['ratio']:g}, {v}: ATE {h['ate_ratio']['mean']:.2f}x clean, "
              f"failure {h['failure_pct']['mean']:.0f} %")
    for r in summary.get("closed", []):
        print(f"closed loop {r['state_source']} {r['degradation'] or 'clean'}: success {r['success_pct']['mean']:.0f} %"
              f", crash {r['crash_pct']['mean']:.0f} % over {r['episodes']} episodes")
    for v, t in summary.get("sensors", {}).items():
        for r in t["rows"][1:]:
            print(f"sensor model {r['sensor']} ({Path(r['data']).name}), {v}: ATE {r['ate_p']:.3f} m, "
                  f"{r['ate_ratio']:.2f}x nominal")
    print(f"report: {summary['report']}")
    return summary


def _calibrate_args(p: argparse.ArgumentParser) -> None:
    from envs.realism import TERMS

    p.add_argument("--checkpoints", required=True,
                   help="folder of <variant>.pt trained on the preset's flights (tio_former.pt at least)")
    p.add_argument("--data", required=True, help="the preset's dataset folder (its test split is evaluated)")
    p.add_argument("--realism", type=_realism, default="flight", help="the preset the data was recorded with")
    p.add_argument("--terms", nargs="*", default=None, choices=list(TERMS),
                   help="imperfections of the sensitivity table (default all; none given: skip it)")
    p.add_argument("--workers", type=_positive_int, default=2, help="processes collecting missing test sets")


@command("calibrate-realism", "the realism calibration report: variant ATE ratios beside the paper's, and the "
         "sensitivity of each ratio to each imperfection", _calibrate_args)
def calibrate_cmd(args: argparse.Namespace) -> dict[str, Any]:
    from tio_gym.calibration import calibrate

    report = calibrate(args.checkpoints, args.data, args.realism, None if args.terms is None else tuple(args.terms),
                       args.workers, args.out)
    for r in report["rows"]:
        print(f"{r['variant']}: ATE_p {r['ate_p']:.3f} m, {r['ratio']:.2f}x TIO-Former"
              + ("" if r["paper_ratio"] is None else f" (paper {r['paper_ratio']:.2f}x)"))
    print(f"report: {Path(args.out) / 'realism.md'}")
    return report


def _report_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("runs", nargs="+", metavar="RUN",
                   help="run folders of bench, eval-estimator, fly or stress (their --out, run with --json) or their "
                        "JSON files")
    p.add_argument("--markdown", default="docs/RESULTS.md", help="the page to write (default docs/RESULTS.md)")


@command("report", "docs/RESULTS.md from the --json outputs of bench, eval-estimator, fly and stress: each figure "
         "with the command, date and machine that measured it", _report_args)
def report_cmd(args: argparse.Namespace) -> dict[str, Any]:
    import shlex

    from tio_gym.report import write_results

    line = shlex.join(["tio-gym", "report", *args.runs]
                      + ([] if args.markdown == "docs/RESULTS.md" else ["--markdown", args.markdown]))
    summary = write_results(args.runs, args.markdown, command=line)
    for r in summary["runs"]:
        print(f"{r['kind']}: {r['file']} ({r['date']}; {r['command']})")
    print(f"results: {summary['markdown']}")
    return summary
