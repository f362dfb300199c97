"""`tio-gym fly`: closed-loop episodes of a policy in a tio-gym env, scored from the truth.

Policies: `waypoint` (policies.waypoint.WaypointFollower), `explore` (policies.explore.ReactiveExplorer,
the env gets `tof_obs=True`) or the path of a stable-baselines3 `.zip` (policies.rl.load_policy; the env
observes the ToF grids when the policy was trained on them). Episode k is `reset(seed=seed + k)`, as
env k of a vector env reset with `seed`.

Success per task: Waypoints, every waypoint reached (true error under 0.25 m, envs.tasks.REACH_RADIUS_M);
Hover, true final error under 0.25 m and no failure (crash, out of the room, diverged estimate);
Explore, the episode flown to its time limit: no crash, never out of the room, the estimate never diverged
(an episode the estimate cut short has explored nothing). Every episode also reports the true final error to the
current target, the ATE of the estimate against the truth over the episode (RMSE, no alignment,
estimator.metrics.ate_p) and, for Explore, the coverage (of the free voxels and of the floor plan). Writes
OUT/results.json (with the onboard settings it flew: reference shaping, tilt limit, velocity filter, the
follower's speed cap), OUT/table.md and top-view plots of the true and estimated paths for the first few episodes;
with save_trajectories, each episode's true and estimated poses as TUM files under OUT/trajectories (tio_gym.tum).

What to fly is a FlyConfig (validated on construction); the CLI builds one from its flags:

    from tio_gym.fly import FlyConfig, fly
    report = fly(FlyConfig("tio_gym/Waypoints-v0", "waypoint", scene="office", episodes=5, out_dir="runs/fly"))
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from envs.controller import ControllerConfig
from envs.flights import SOURCE_VELOCITY_FILTERS, FlightConfig
from envs.onboard import ActionConfig, VelocityFilterConfig, parse_velocity_filter
from envs.registration import ENV_IDS
from envs.rotations import quat_to_tilt
from envs.scenes import SCENE_NAMES
from envs.state_source import (DEFAULT_ESTIMATOR_ROTATION, DEFAULT_ESTIMATOR_RUNTIME, ESTIMATOR_ROTATIONS,
                               ESTIMATOR_RUNTIMES, STATE_SOURCES)
from envs.tasks import REACH_RADIUS_M
from estimator.constants import FRAME_DT_S
from estimator.metrics import ate_p, path_length
from policies.explore import VELOCITY_FILTER as EXPLORER_VELOCITY_FILTER
from policies.rl import PolicyFlight, load_policy, read_policy_flight, task_of

BUILTIN_POLICIES = ("waypoint", "explore")
TOF_OBS_DIM = 13 + 6 * 8 * 8  # observation size with the ToF grids (envs.flights)


def policy_kind(policy: str | os.PathLike) -> str:
    """'waypoint' | 'explore' | 'sb3' (the path of a stable-baselines3 .zip); ValueError for anything else."""
    if policy in BUILTIN_POLICIES:
        return str(policy)
    if str(policy).endswith(".zip"):
        return "sb3"
    raise ValueError(f"unknown policy {policy!r}; expected {' or '.join(BUILTIN_POLICIES)} or the path of a "
                     f"stable-baselines3 .zip")


def make_env(env_id: str, **kwargs: Any) -> Any:
    """The env of a tio-gym id built from its entry point, unwrapped: `max_episode_steps` goes to the env
    (gymnasium.make would take it for a TimeLimit wrapper instead)."""
    import importlib

    if env_id not in ENV_IDS:
        raise ValueError(f"unknown env id {env_id!r}; expected one of {', '.join(ENV_IDS)}")
    module, cls = ENV_IDS[env_id][0].split(":")
    return getattr(importlib.import_module(module), cls)(**kwargs)


def fly_episode(env: Any, actor: Any, seed: int, task: str) -> dict[str, Any]:
    """Fly one episode from reset(seed=seed): its record (module docstring), true and estimated positions
    (gt, est: (steps + 1, 3)) and attitudes (gt_quat, est_quat: (steps + 1, 4), x y z w) and the targets
    (marks)."""
    obs, info = env.reset(seed=seed)
    if hasattr(actor, "reset"):
        actor.reset()
    flights = env.unwrapped.flights
    t = flights.tasks[0]
    marks = t.waypoints.copy() if task == "waypoints" else (t.goal[None].copy() if task == "hover" else None)
    gt, est, total, steps = [info["gt_pos"]], [info["est_pos"]], 0.0, 0
    vel, quat, est_quat = [info["gt_vel"]], [info["gt_quat"]], [info["est_quat"]]
    terminated = truncated = False
    while not (terminated or truncated):
        action, _ = actor.predict(obs, deterministic=True)
        obs, reward, terminated, truncated, info = env.step(np.asarray(action, dtype=np.float32).reshape(4))
        gt.append(info["gt_pos"])
        est.append(info["est_pos"])
        vel.append(info["gt_vel"])
        quat.append(info["gt_quat"])
        est_quat.append(info["est_quat"])
        total += float(reward)
        steps += 1
    gt, est = np.array(gt), np.array(est)
    crashed, out, diverged = bool(info["crashed"]), bool(info["out_of_bounds"]), bool(info["diverged"])
    failed = crashed or out or diverged
    final_error = None if task == "explore" else float(info["target_error_m"])
    if task == "waypoints":
        success = bool(info["is_success"])
    elif task == "hover":
        success = not failed and final_error < REACH_RADIUS_M
    else:
        success = not failed
    rec: dict[str, Any] = {
        "seed": seed, "steps": steps, "duration_s": steps * FRAME_DT_S, "success": success, "crashed": crashed,
        "out_of_bounds": out, "diverged": diverged, "truncated": bool(truncated and not terminated),
        "final_error_m": final_error, "ate_m": ate_p(est, gt), "final_est_error_m": float(info["est_error_m"]),
        "path_length_m": path_length(gt), "return": total,
        "max_speed_mps": float(np.linalg.norm(np.array(vel), axis=1).max()),
        "max_tilt_deg": float(np.degrees(quat_to_tilt(np.array(quat))).max())}
    if task == "waypoints":
        rec["waypoints_reached"] = int(info["waypoint_index"])
        rec["waypoints"] = int(len(marks))
    if task == "explore":
        rec["coverage"] = float(info["coverage"])
        rec["plan_coverage"] = float(info["plan_coverage"])
    return {"record": rec, "gt": gt, "est": est, "gt_quat": np.array(quat), "est_quat": np.array(est_quat),
            "marks": marks}


def episode_name(k: int, seed: int) -> str:
    """The name of episode k (flown from reset(seed=seed)) in saved trajectory files."""
    return f"ep{k:03d}_seed{seed}"


def _mean(values: list[float]) -> float | None:
    return float(np.mean(values)) if values else None


def _summary(records: list[dict[str, Any]], task: str, wall_s: float) -> dict[str, Any]:
    n = len(records)
    steps = sum(r["steps"] for r in records)
    errors = [r["final_error_m"] for r in records if r["final_error_m"] is not None]
    s: dict[str, Any] = {
        "episodes": n, "success_rate": sum(r["success"] for r in records) / n,
        "crash_rate": sum(r["crashed"] for r in records) / n,
        "out_of_bounds_rate": sum(r["out_of_bounds"] for r in records) / n,
        "diverged_rate": sum(r["diverged"] for r in records) / n,
        "final_error_m_mean": _mean(errors), "final_error_m_median": float(np.median(errors)) if errors else None,
        "ate_m_mean": _mean([r["ate_m"] for r in records]), "ate_m_max": max(r["ate_m"] for r in records),
        "max_speed_mps_mean": _mean([r["max_speed_mps"] for r in records]),
        "max_tilt_deg_mean": _mean([r["max_tilt_deg"] for r in records]),
        "env_steps": steps, "wall_s": wall_s, "episodes_per_s": n / wall_s, "env_steps_per_s": steps / wall_s,
        "realtime_factor": steps * FRAME_DT_S / wall_s}
    if task == "waypoints":
        s["waypoints_reached_mean"] = _mean([r["waypoints_reached"] for r in records])
    if task == "explore":
        s["coverage_mean"] = _mean([r["coverage"] for r in records])
        s["plan_coverage_mean"] = _mean([r["plan_coverage"] for r in records])
    return s


def _fmt(v: Any, digits: int = 3) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


def markdown_table(report: dict[str, Any]) -> str:
    """Per-episode rows and the aggregate of a fly report."""
    task = report["task"]
    extra = {"waypoints": ["waypoints"], "explore": ["coverage", "floor-plan coverage"], "hover": []}[task]
    head = ["episode", "seed", "steps", "success", "crash", "final err (m)", "ATE (m)", "max speed (m/s)",
            "max tilt (deg)"] + extra
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for k, r in enumerate(report["episodes"]):
        cells = [str(k), str(r["seed"]), str(r["steps"]), _fmt(r["success"]), _fmt(r["crashed"]),
                 _fmt(r["final_error_m"]), _fmt(r["ate_m"]), _fmt(r["max_speed_mps"], 2), _fmt(r["max_tilt_deg"], 1)]
        if task == "waypoints":
            cells.append(f"{r['waypoints_reached']}/{r['waypoints']}")
        elif task == "explore":
            cells += [_fmt(r["coverage"]), _fmt(r["plan_coverage"])]
        lines.append("| " + " | ".join(cells) + " |")
    s = report["summary"]
    lines.append("")
    lines.append(f"{report['policy']} on {report['env_id']} ({report['scene']}, state source {report['state_source']}"
                 f"{', degradation ' + report['degradation'] if report['degradation'] else ''}): "
                 f"success {100 * s['success_rate']:.0f} %, crash {100 * s['crash_rate']:.0f} %, "
                 f"final error {_fmt(s['final_error_m_mean'])} m mean, ATE {_fmt(s['ate_m_mean'])} m mean, "
                 f"true speed up to {_fmt(s['max_speed_mps_mean'], 2)} m/s and tilt up to "
                 f"{_fmt(s['max_tilt_deg_mean'], 1)} deg (episode maxima, mean)"
                 + (f", coverage {_fmt(s['coverage_mean'])} mean (floor plan {_fmt(s['plan_coverage_mean'])})"
                    if task == "explore" else "")
                 + f" over {s['episodes']} episodes; {s['env_steps_per_s']:.0f} env steps/s "
                   f"({s['realtime_factor']:.1f}x real time).")
    return "\n".join(lines)


def draw_top_view(ax: Any, scene: Any, gt: np.ndarray, est: np.ndarray, marks: np.ndarray | None, crashed: bool,
                  title: str) -> None:
    """Top view of one episode on a matplotlib axis: the room and its obstacles, the true (green) and
    estimated (red) paths, the start, a crash mark and the targets (numbered when several)."""
    from matplotlib.patches import Rectangle

    lo, hi = scene.bounds_lo, scene.bounds_hi
    ax.add_patch(Rectangle(lo[:2], *(hi - lo)[:2], fill=False, ec="k", lw=1.5))
    for b in scene.boxes:  # furniture and inner walls; floor and ceiling (centres outside the room's z) skipped
        if lo[2] <= b.center[2] <= hi[2]:
            ax.add_patch(Rectangle(b.center[:2] - b.half_extents[:2], *(2 * b.half_extents[:2]), color="0.8", lw=0))
    ax.plot(gt[:, 0], gt[:, 1], "g-", lw=2, label="true")
    ax.plot(est[:, 0], est[:, 1], "r--", lw=1, label="estimated")
    ax.plot(*gt[0, :2], "ko", label="start")
    if crashed:
        ax.plot(*gt[-1, :2], "kx", ms=10, mew=2, label="crash")
    if marks is not None:
        ax.plot(marks[:, 0], marks[:, 1], "b^", label="target" if len(marks) == 1 else "waypoints")
        for i, w in enumerate(marks):
            if len(marks) > 1:
                ax.annotate(str(i + 1), w[:2], textcoords="offset points", xytext=(4, 4), fontsize=8)
    ax.set(title=title, xlabel="x (m)", ylabel="y (m)", aspect="equal", xlim=(lo[0] - 0.2, hi[0] + 0.2),
           ylim=(lo[1] - 0.2, hi[1] + 0.2))


def _plot(ep: dict[str, Any], scene: Any, title: str, path: Path) -> Path:
    """Top view of one episode (draw_top_view) written to path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 5))
    draw_top_view(ax, scene, ep["gt"], ep["est"], ep["marks"], ep["record"]["crashed"], title)
    ax.legend(fontsize=7, loc="best")
    fig.savefig(path, dpi=90, bbox_inches="tight")
    plt.close(fig)
    return path


def action_config(reference_shaping: bool, max_speed_xy_mps: float | None) -> ActionConfig:
    """The onboard loop's action scaling: the defaults, with the shaper and the horizontal scale as given."""
    if max_speed_xy_mps is None:
        return ActionConfig(reference_shaping=reference_shaping)
    return ActionConfig(reference_shaping=reference_shaping, max_speed_xy_mps=max_speed_xy_mps)


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _check_positive(name: str, v: Any, zero_ok: bool = False) -> None:
    """ValueError naming FlyConfig.<name> unless v is None or a finite number > 0 (>= 0 with zero_ok)."""
    if v is None:
        return
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0.0 or (
            v == 0.0 and not zero_ok):
        raise ValueError(f"FlyConfig.{name}={v!r}: expected a finite number {'>=' if zero_ok else '>'} 0")


@dataclass(frozen=True)
class FlyConfig:
    """What fly() flies and where it writes (module docstring). Validated on construction: ValueError naming the
    field. The four onboard settings left None (reference_shaping, action_max_speed_mps, estimator_rotation,
    velocity_filter) take a PPO/SAC policy's sidecar (policies.rl.read_policy_flight), so it flies as it was
    trained, else the defaults of the project's figures: the waypoint follower shaped, the explorer unshaped, the
    envs' action scale, attitude source and velocity filter (the explorer's own on an estimate,
    policies.explore.VELOCITY_FILTER); `resolved()` fills them in."""

    env_id: str  # a tio-gym env id (envs.registration.ENV_IDS)
    policy: str  # waypoint, explore or the path of a stable-baselines3 .zip (policies.rl.load_policy)
    state_source: str = "estimator"  # what the policy flies on (envs.state_source.STATE_SOURCES)
    episodes: int = 10  # episodes to fly; episode k is reset(seed=seed + k)
    scene: str = "empty_room"  # scene name (envs.scenes.SCENE_NAMES)
    seed: int = 0  # seed of the first episode
    degradation: str = ""  # docs/design.md section 8 string, e.g. "view_loss=2:random" ("" = none)
    out_dir: str | os.PathLike = "runs/fly"  # folder of results.json, table.md, the plots and trajectories
    max_episode_steps: int | None = None  # frames per episode (None: the env's limit)
    task_params: Mapping[str, Any] | None = None  # the task's config fields (envs.tasks; None: its defaults)
    # TIO-Former checkpoint for the estimator state source (None: the model given to fly(), else the shipped one)
    estimator_checkpoint: str | os.PathLike | None = None
    plots: int = 4  # episodes drawn as top-view plots, the first ones
    # onnx | torchscript | torch: where the estimator's model step runs (envs.flights.FlightConfig.estimator_runtime)
    estimator_runtime: str = DEFAULT_ESTIMATOR_RUNTIME
    # gyro | model: the estimator's attitude increment (envs.flights.FlightConfig.estimator_rotation; None above)
    estimator_rotation: str | None = None
    max_tilt_deg: float | None = None  # deg, the onboard loop's bank limit (envs.controller; None: its 35)
    # m/s, the waypoint follower's horizontal speed cap (policies.waypoint.WaypointFollowerConfig; None: its 0.5);
    # only for policy "waypoint"
    max_speed_mps: float | None = None
    # m/s per horizontal axis an action of 1 commands (envs.onboard.ActionConfig.max_speed_xy_mps; None above)
    action_max_speed_mps: float | None = None
    velocity_tau_s: float = 0.0  # s, low-pass on the estimator's frame-difference velocity (0 = none)
    reference_shaping: bool | None = None  # velocity commands through the onboard loop's shaper (None above)
    # the onboard loop's velocity filter (envs.flights.FlightConfig.velocity_filter; None: the state source's own)
    velocity_filter: VelocityFilterConfig | None = None
    # also write each episode's true and estimated poses at the frame times as TUM files,
    # OUT/trajectories/<episode>_true.tum and <episode>_estimate.tum (episode_name; time 0 at the reset)
    save_trajectories: bool = False
    realism: str | None = None  # sensing realism, NAME or NAME:ERROR_SCALE (envs.realism; None: the envs' default)
    # processes flying the episodes, each a contiguous share of them in an env of its own (tio_gym.backend's spawned
    # pool); 1 flies them here. Every episode is reset(seed=seed + k) in any case, so the records do not depend on it
    workers: int = 1

    def __post_init__(self) -> None:
        if self.env_id not in ENV_IDS:
            raise ValueError(f"unknown env id {self.env_id!r}; expected one of {', '.join(ENV_IDS)}")
        if not isinstance(self.policy, (str, os.PathLike)):
            raise ValueError(f"FlyConfig.policy={self.policy!r}: expected {' or '.join(BUILTIN_POLICIES)} or the "
                             "path of a stable-baselines3 .zip")
        object.__setattr__(self, "policy", os.fspath(self.policy))
        kind = policy_kind(self.policy)
        if self.state_source not in STATE_SOURCES:
            raise ValueError(f"unknown state_source {self.state_source!r}; expected one of {', '.join(STATE_SOURCES)}")
        if not _is_int(self.episodes) or self.episodes < 1:
            raise ValueError(f"episodes={self.episodes!r}: expected an integer >= 1")
        if self.scene not in SCENE_NAMES:
            raise ValueError(f"unknown scene {self.scene!r}; expected one of {', '.join(SCENE_NAMES)}")
        if not _is_int(self.seed):
            raise ValueError(f"FlyConfig.seed={self.seed!r}: expected an integer")
        if not isinstance(self.degradation, str):
            raise ValueError(f"FlyConfig.degradation={self.degradation!r}: expected a docs/design.md section 8 "
                             "string")
        from envs.degradation import parse_degradation

        parse_degradation(self.degradation)
        if not isinstance(self.out_dir, (str, os.PathLike)):
            raise ValueError(f"FlyConfig.out_dir={self.out_dir!r}: expected a folder path")
        if self.max_episode_steps is not None and (not _is_int(self.max_episode_steps) or self.max_episode_steps < 1):
            raise ValueError(f"FlyConfig.max_episode_steps={self.max_episode_steps!r}: expected an integer >= 1 or None")
        if self.task_params is not None:
            if not isinstance(self.task_params, Mapping):
                raise ValueError(f"FlyConfig.task_params={self.task_params!r}: expected a mapping of the task's "
                                 "config fields or None")
            object.__setattr__(self, "task_params", dict(self.task_params))
        if self.estimator_checkpoint is not None and self.state_source != "estimator":
            raise ValueError(f"an estimator checkpoint is used only with state_source 'estimator', "
                             f"not {self.state_source!r}")
        if not _is_int(self.workers) or self.workers < 1:
            raise ValueError(f"FlyConfig.workers={self.workers!r}: expected an integer >= 1")
        if not _is_int(self.plots) or self.plots < 0:
            raise ValueError(f"FlyConfig.plots={self.plots!r}: expected an integer >= 0")
        if self.estimator_runtime not in ESTIMATOR_RUNTIMES:
            raise ValueError(f"FlyConfig.estimator_runtime={self.estimator_runtime!r}: expected one of "
                             f"{', '.join(ESTIMATOR_RUNTIMES)}")
        if self.estimator_rotation is not None and self.estimator_rotation not in ESTIMATOR_ROTATIONS:
            raise ValueError(f"FlyConfig.estimator_rotation={self.estimator_rotation!r}: expected one of "
                             f"{', '.join(ESTIMATOR_ROTATIONS)} or None")
        if self.max_tilt_deg is not None:
            _check_positive("max_tilt_deg", self.max_tilt_deg)
            self.controller_config()  # ControllerConfig's bound: under 90 deg
        if self.max_speed_mps is not None and kind != "waypoint":
            raise ValueError(f"max_speed_mps={self.max_speed_mps!r} is the waypoint follower's speed cap; policy "
                             f"{self.policy!r} has none")
        _check_positive("max_speed_mps", self.max_speed_mps)
        _check_positive("action_max_speed_mps", self.action_max_speed_mps)
        _check_positive("velocity_tau_s", self.velocity_tau_s, zero_ok=True)
        if self.reference_shaping is not None and not isinstance(self.reference_shaping, bool):
            raise ValueError(f"FlyConfig.reference_shaping={self.reference_shaping!r}: expected True, False or None")
        if self.velocity_filter is not None and not isinstance(self.velocity_filter, VelocityFilterConfig):
            raise ValueError(f"FlyConfig.velocity_filter={self.velocity_filter!r}: expected an "
                             "envs.onboard.VelocityFilterConfig or None")
        if not isinstance(self.save_trajectories, bool):
            raise ValueError(f"FlyConfig.save_trajectories={self.save_trajectories!r}: expected True or False")
        if self.realism is not None:
            from envs.realism import parse_realism

            if not isinstance(self.realism, str):
                raise ValueError(f"FlyConfig.realism={self.realism!r}: expected NAME or NAME:ERROR_SCALE or None")
            parse_realism(self.realism)

    @property
    def policy_kind(self) -> str:
        """'waypoint', 'explore' or 'sb3' (a stable-baselines3 .zip)."""
        return policy_kind(self.policy)

    @property
    def task(self) -> str:
        """The env's task: waypoints, hover or explore."""
        return task_of(self.env_id)

    def policy_flight(self) -> PolicyFlight | None:
        """The flight settings in a PPO/SAC policy's sidecar (policies.rl.read_policy_flight); None for the
        built-in policies."""
        return read_policy_flight(self.policy) if self.policy_kind == "sb3" else None

    def resolved(self) -> FlyConfig:
        """This config with the onboard settings left None filled in (class docstring)."""
        unset = None in (self.reference_shaping, self.action_max_speed_mps, self.estimator_rotation,
                         self.velocity_filter)
        trained = self.policy_flight() if unset else None
        shaping = self.reference_shaping
        if shaping is None:
            shaping = trained.reference_shaping if trained is not None else self.policy_kind == "waypoint"
        scale = self.action_max_speed_mps
        if scale is None:
            scale = float(trained.action_max_speed) if trained is not None else ActionConfig.max_speed_xy_mps
        rotation = self.estimator_rotation
        if rotation is None:
            rotation = trained.estimator_rotation if trained is not None else DEFAULT_ESTIMATOR_ROTATION
        velocity = self.velocity_filter
        if velocity is None and trained is not None:
            velocity = parse_velocity_filter(trained.velocity_filter)
        if velocity is None and self.policy_kind == "explore" and SOURCE_VELOCITY_FILTERS[self.state_source].imu_propagation:
            velocity = EXPLORER_VELOCITY_FILTER
        return dataclasses.replace(self, reference_shaping=shaping, action_max_speed_mps=scale,
                                   estimator_rotation=rotation, velocity_filter=velocity)

    def controller_config(self) -> ControllerConfig:
        """The onboard cascade: its defaults, with max_tilt_deg where given."""
        return ControllerConfig() if self.max_tilt_deg is None else ControllerConfig(max_tilt_deg=self.max_tilt_deg)

    def follower_config(self) -> Any:
        """The waypoint follower's config (policies.waypoint.WaypointFollowerConfig): its defaults, with
        max_speed_mps where given; None when max_speed_mps is None (WaypointFollower.from_env's own)."""
        from policies.waypoint import WaypointFollowerConfig

        return None if self.max_speed_mps is None else WaypointFollowerConfig(max_speed_xy_mps=self.max_speed_mps)

    def flight_config(self) -> FlightConfig:
        """The envs' FlightConfig of the onboard settings (of the resolved config)."""
        c = self.resolved()
        return FlightConfig(estimator_runtime=c.estimator_runtime, estimator_rotation=c.estimator_rotation,
                            controller=c.controller_config(), velocity_tau_s=c.velocity_tau_s,
                            velocity_filter=c.velocity_filter,
                            action=action_config(c.reference_shaping, c.action_max_speed_mps))

    def env_kwargs(self, model: Any = None, tof_obs: bool = False) -> dict[str, Any]:
        """The keyword arguments of the env this config flies (make_env(env_id, **kwargs)): `model` the TIO-Former
        for the estimator state source (estimator_checkpoint's where that is set; None: the shipped one)."""
        if self.estimator_checkpoint is not None:
            if model is not None:
                raise ValueError("give the estimator as a model or as FlyConfig.estimator_checkpoint, not both")
            from estimator import load_checkpoint

            model = load_checkpoint(self.estimator_checkpoint)[0]
        return dict(scene=self.scene, state_source=self.state_source, degradation=self.degradation, tof_obs=tof_obs,
                    max_episode_steps=self.max_episode_steps, task_params=self.task_params, realism=self.realism,
                    model=model, flight_config=self.flight_config())


def _open(c: FlyConfig, model: Any, wrap_env: Callable[[Any], Any] | None = None) -> tuple[Any, Any]:
    """(env, actor) of a resolved config: the env (wrapped by wrap_env where given) and the policy that flies it."""
    from policies.explore import ReactiveExplorer
    from policies.rl import check_spaces
    from policies.waypoint import WaypointFollower

    kind = c.policy_kind
    sb3 = load_policy(c.policy) if kind == "sb3" else None
    tof_obs = kind == "explore" or (kind == "sb3" and sb3.observation_space.shape == (TOF_OBS_DIM,))
    env = make_env(c.env_id, **c.env_kwargs(model=model, tof_obs=tof_obs))
    if wrap_env is not None:
        env = wrap_env(env)
    try:
        if kind == "waypoint":
            actor = WaypointFollower.from_env(env, c.follower_config())
        elif kind == "explore":
            actor = ReactiveExplorer.from_env(env)
        else:
            check_spaces(sb3, env, name=f"policy {c.policy}")
            actor = sb3
    except BaseException:
        env.close()
        raise
    return env, actor


def _fly_share(item: tuple[FlyConfig, Any, int, int]) -> dict[str, Any]:
    """Episodes first .. first + count - 1 of a resolved config in one env: the flown episodes (fly_episode's), the
    scene, the env's velocity filter, the waypoint follower's speed cap (None for the other policies) and the wall
    clock [s, time.time()] when the flying started and ended."""
    c, model, first, count = item
    env, actor = _open(c, model)
    try:
        start = time.time()
        flown = [fly_episode(env, actor, c.seed + k, c.task) for k in range(first, first + count)]
        flights = env.unwrapped.flights
        return {"first": first, "flown": flown, "scene": flights.scene, "velocity_filter": flights.velocity_filter,
                "start": start, "end": time.time(),
                "follower_max_speed_mps": actor.config.max_speed_xy_mps if c.policy_kind == "waypoint" else None}
    finally:
        env.close()


def fly(config: FlyConfig, *, model: Any = None, progress: bool = True,
        wrap_env: Callable[[Any], Any] | None = None) -> dict[str, Any]:
    """Fly config.episodes episodes of config.policy in config.env_id and write the report (module docstring) to
    config.out_dir; returns it.

    model: a TIOFormer for the estimator state source (default: the shipped checkpoint, or the one at
    config.estimator_checkpoint); progress: a progress bar on stderr; wrap_env: applied to the env before the
    episodes, e.g. tio_gym.minari_export.EpisodeLog.wrap, which logs every step (in this process: workers=1 only)."""
    from tqdm import tqdm

    from tio_gym.backend import run_items

    if not isinstance(config, FlyConfig):
        raise ValueError(f"fly() takes a FlyConfig, got {type(config).__name__}")
    c = config.resolved()
    kind, task = c.policy_kind, c.task
    workers = min(c.workers, c.episodes)
    if wrap_env is not None and workers > 1:
        raise ValueError(f"a wrapped env is flown in this process; workers={c.workers} flies the episodes in "
                         "others (give workers=1)")
    out = Path(c.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    def progress_bar() -> Any:  # started once the env and the policy are open: a bad policy errors in one line
        return tqdm(total=c.episodes, desc="fly", unit="episode", file=sys.stderr, disable=not progress)

    if workers == 1:
        env, actor = _open(c, model, wrap_env)
        bar = progress_bar()
        t0 = time.perf_counter()  # the env built: the wall time of flying
        try:
            flown = []
            for k in range(c.episodes):
                flown.append(fly_episode(env, actor, c.seed + k, task))
                bar.update()
            flights = env.unwrapped.flights
            scene_obj, env_filter = flights.scene, flights.velocity_filter
            follower_max = actor.config.max_speed_xy_mps if kind == "waypoint" else None
            wall = time.perf_counter() - t0
        finally:
            env.close()
    else:
        bounds = np.linspace(0, c.episodes, workers + 1).round().astype(int)
        items = [(c, model, int(a), int(b - a)) for a, b in zip(bounds[:-1], bounds[1:])]
        shares = []
        bar = progress_bar()
        for share in run_items(_fly_share, items, "local", workers):
            shares.append(share)
            bar.update(len(share["flown"]))
        shares.sort(key=lambda s: s["first"])
        flown = [ep for s in shares for ep in s["flown"]]
        scene_obj, env_filter = shares[0]["scene"], shares[0]["velocity_filter"]
        follower_max = shares[0]["follower_max_speed_mps"]
        # the wall time of flying: from the first share's first step to the last share's last (the workers' starts
        # and envs left out, as the env of one process is built before its clock starts)
        wall = max(s["end"] for s in shares) - min(s["start"] for s in shares)
    bar.close()
    records = [e["record"] for e in flown]
    action = action_config(c.reference_shaping, c.action_max_speed_mps)
    report: dict[str, Any] = {
        "env_id": c.env_id, "task": task, "policy": c.policy, "state_source": c.state_source, "scene": c.scene,
        "degradation": c.degradation, "seed": c.seed, "max_episode_steps": c.max_episode_steps, "workers": workers,
        "task_params": c.task_params or {},
        "onboard": {"reference_shaping": c.reference_shaping, "max_tilt_deg": c.controller_config().max_tilt_deg,
                    "velocity_filter": dataclasses.asdict(env_filter), "velocity_tau_s": c.velocity_tau_s,
                    "estimator_runtime": c.estimator_runtime, "estimator_rotation": c.estimator_rotation,
                    "action_max_speed_xy_mps": action.max_speed_xy_mps,
                    "follower_max_speed_mps": follower_max},
        "summary": _summary(records, task, wall), "episodes": records}
    names = []
    for k, ep in enumerate(flown[:c.plots]):
        title = f"{task} ep {k} (seed {c.seed + k}), {c.state_source}: {'success' if ep['record']['success'] else 'fail'}"
        names.append(str(_plot(ep, scene_obj, title, out / f"paths_{k:03d}.png")))
    report["plots"] = names
    if c.save_trajectories:
        from tio_gym.tum import save_pair

        report["trajectories"] = []
        for k, ep in enumerate(flown):
            t = np.arange(len(ep["gt"])) * FRAME_DT_S
            pair = save_pair(out / "trajectories", episode_name(k, c.seed + k), t, ep["gt"], ep["gt_quat"], ep["est"],
                             ep["est_quat"])
            report["trajectories"].append([str(p) for p in pair])
    table = markdown_table(report)
    (out / "table.md").write_text(table + "\n")
    tmp = out / ".results.json.tmp"
    tmp.write_text(json.dumps(report, indent=1))
    os.replace(tmp, out / "results.json")
    report["table"] = table
    return report
