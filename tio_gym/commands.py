"""The sub-commands of `tio-gym`: argument parsing and printing; the work lives in their modules."""

from __future__ import annotations

import argparse
import json
from typing import Any

from tio_gym.cli import command


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def _collect_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", choices=["paper"], help="paper: the paper-sized dataset (10,260 s, 5 scenes)")
    p.add_argument("--scene", help="scene name (empty_room, corridor, office, pantry, meeting_room, random)")
    p.add_argument("--trajectory", help="circle, figure_eight, square, line or random")
    p.add_argument("--sequences", type=_positive_int, default=1, help="number of flights (default 1)")
    p.add_argument("--seed", type=int, default=0, help="seed of the first flight (default 0)")
    p.add_argument("--duration", type=float, default=60.0, help="seconds per flight (default 60)")
    p.add_argument("--workers", type=_positive_int, default=1, help="worker processes (default 1)")
    p.add_argument("--no-noise", action="store_true", help="turn every sensor noise source off")


@command("collect", "record flights flown on ground truth into a dataset folder (HDF5 + manifest.json)",
         _collect_args)
def collect_cmd(args: argparse.Namespace) -> dict[str, Any]:
    from envs.simulation import SimConfig
    from tio_gym.collect import collect, paper_jobs, plan_jobs

    if args.preset == "paper":
        if args.scene or args.trajectory:
            raise ValueError("--preset paper fixes the scenes and trajectories; drop --scene/--trajectory")
        jobs = paper_jobs(args.seed)
        out = args.out if args.out != "runs/collect" else "data/paper"
    else:
        if not args.scene or not args.trajectory:
            raise ValueError("collect needs --scene and --trajectory (or --preset paper)")
        jobs = plan_jobs(args.scene, args.trajectory, args.sequences, args.seed, args.duration)
        out = args.out
    config = SimConfig()
    if args.no_noise:
        config = config.without_noise()
    summary = collect(jobs, out, config, workers=args.workers)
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


def _bench_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--only", nargs="+", default=None, help="run only these benchmarks (sim, collect, ...)")


@command("bench", "speed and memory figures, each beside its target", _bench_args)
def bench_cmd(args: argparse.Namespace) -> dict[str, Any]:
    from tio_gym import bench

    figures = bench.run(args.only)
    print(bench.table(figures))
    return {"figures": bench.as_json(figures)}
