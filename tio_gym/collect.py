"""The data-collection harness: fly trajectories on ground truth (as a motion-capture lab would), or let a policy
fly them in closed loop on ground truth (``explore``: the reactive explorer; ``policy:PATH``: a stable-baselines3
policy .zip with its flight settings), and record each flight into the HDF5 format of docs/design.md section 6,
in parallel and resumably."""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np
from tqdm import tqdm

from envs.scenes import SCENE_NAMES
from envs.simulation import SimConfig, Simulation
from envs.controller import ControllerConfig, SetpointTracker
from policies.trajectories import TRAJECTORY_KINDS, make_trajectory
from tio_gym import __version__
from tio_gym.backend import check_backend, run_items
from tio_gym.dataset import (
    MANIFEST, SPLITS, DatasetError, FlightRecord, assign_splits, file_sha256, manifest_entry, read_attrs,
    read_manifest, write_manifest, write_sequence,
)

MAX_ATTEMPTS = 4  # new trajectory draws per flight before a crash is reported as a failure
# Flights flown in closed loop by a policy instead of along a generated path: "explore", the reactive explorer
# (policies.explore.ReactiveExplorer) in tio_gym/Explore-v0 on ground truth; and "policy:<name>", a
# stable-baselines3 policy (policies.rl.load_policy) on ground truth in the env of the task it was trained for
# (policy_env_id), its path in the job's trajectory_params["policy_path"] (plan_jobs takes "policy:PATH").
CLOSED_LOOP_KINDS = ("explore",)
POLICY_PREFIX = "policy:"


def is_policy_trajectory(trajectory: str) -> bool:
    """Whether a trajectory names a policy's flights (``policy:<name>``)."""
    return trajectory.startswith(POLICY_PREFIX) and len(trajectory) > len(POLICY_PREFIX)


def policy_env_id(policy: str | os.PathLike) -> str:
    """The tio-gym env id a policy .zip flies: the ``env_id`` of the policy.json that train-policy writes beside
    its policy.zip, else the task its name gives as train-policy --ship names it (<algo>_<task>_<state source>.zip,
    e.g. ppo_waypoints_ground_truth.zip); ValueError naming both conventions otherwise."""
    from envs.registration import ENV_IDS
    from policies.rl import ALGOS, META_FILE, task_of

    path = Path(policy)
    meta = path.with_name(META_FILE)
    if path.name == "policy.zip" and meta.is_file():
        try:
            env_id = json.loads(meta.read_text()).get("env_id")
        except (ValueError, AttributeError) as e:
            raise ValueError(f"{meta}: not train-policy's policy.json ({e})") from None
        task_of(env_id)  # ValueError naming the ids for an unknown one
        return env_id
    by_task = {task_of(env_id): env_id for env_id in ENV_IDS}
    parts = path.stem.split("_")
    if len(parts) >= 3 and parts[0] in ALGOS and parts[1] in by_task:
        return by_task[parts[1]]
    raise ValueError(f"cannot tell which env policy {path} flies: name it <algo>_<task>_<state source>.zip with the "
                     f"task one of {', '.join(by_task)}, or keep train-policy's {META_FILE} beside its policy.zip")


def policy_trajectory(spec: str) -> tuple[str, dict[str, Any]]:
    """The trajectory name (``policy:<name>``, the .zip's stem) and trajectory_params of a ``policy:PATH``
    trajectory (the policy's path and SHA-256, which a resumed collection holds its files to); FileNotFoundError or
    ValueError for a missing file, one that is not a .zip, a sidecar that does not
    read (policies.rl.read_policy_flight) or a policy whose env cannot be told (policy_env_id)."""
    from policies.rl import read_policy_flight

    if not is_policy_trajectory(spec):
        raise ValueError(f"trajectory {spec!r}: expected {POLICY_PREFIX}PATH, PATH a policy .zip")
    path = Path(spec[len(POLICY_PREFIX):])
    if path.suffix != ".zip":
        raise ValueError(f"trajectory {spec!r}: {path} is not a stable-baselines3 policy .zip")
    if not path.is_file():
        raise FileNotFoundError(f"trajectory {spec!r}: policy file {path} does not exist")
    read_policy_flight(path)
    policy_env_id(path)
    return POLICY_PREFIX + path.stem, {"policy_path": str(path), "policy_sha256": file_sha256(path)}


@dataclass(frozen=True)
class FlightJob:
    """One flight to record: where, what path, which seed, how long."""

    scene: str
    trajectory: str
    seed: int
    duration_s: float  # s of recorded flight (random flights); canonical paths may end earlier
    scene_params: dict[str, Any] = field(default_factory=dict)
    trajectory_params: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.scene not in SCENE_NAMES:
            raise ValueError(f"unknown scene {self.scene!r}; expected one of {', '.join(SCENE_NAMES)}")
        if is_policy_trajectory(self.trajectory):
            if not isinstance(self.trajectory_params.get("policy_path"), str):
                raise ValueError(f"trajectory {self.trajectory!r} needs the policy's path in "
                                 "trajectory_params['policy_path'] (plan_jobs takes policy:PATH)")
        elif self.trajectory not in TRAJECTORY_KINDS + CLOSED_LOOP_KINDS:
            raise ValueError(f"unknown trajectory {self.trajectory!r}; expected one of "
                             f"{', '.join(TRAJECTORY_KINDS + CLOSED_LOOP_KINDS)} or {POLICY_PREFIX}PATH")
        if not (self.duration_s > 0 and math.isfinite(self.duration_s)):
            raise ValueError(f"duration_s must be positive, got {self.duration_s}")
        if self.seed < 0:
            raise ValueError(f"seed must be >= 0, got {self.seed}")

    @property
    def file(self) -> str:
        """The sequence file's name (a policy's ``policy:<name>`` as ``policy-<name>``: no colon in file names)."""
        return f"{self.scene}_{self.trajectory.replace(':', '-')}_{self.seed:06d}.h5"


class FlightCrashed(RuntimeError):
    """Every attempt of a flight touched the scene."""


def fly(job: FlightJob, config: SimConfig) -> FlightRecord:
    """Fly one job on ground truth and return its record (raises FlightCrashed if all attempts crash)."""
    if job.trajectory in CLOSED_LOOP_KINDS:
        return fly_explore(job, config)
    if is_policy_trajectory(job.trajectory):
        return fly_policy(job, config)
    last_error = ""
    for attempt in range(MAX_ATTEMPTS):
        with Simulation(job.scene, job.seed, config, job.scene_params) as sim:
            rng = np.random.default_rng([job.seed, attempt])
            params = {"duration_s": job.duration_s, **job.trajectory_params}
            try:
                traj = make_trajectory(job.trajectory, sim.scene, rng, **params)
            except ValueError as e:  # name the flight: the error alone does not say which of many failed
                raise ValueError(f"{job.file}: {e}") from None
            rec = record_flight(sim, traj, job, config, attempt, min(job.duration_s, traj.duration_s))
            if rec is not None:
                return rec
            last_error = f"crashed into body {sim.crash_body} (attempt {attempt})"
    raise FlightCrashed(f"{job.file}: every one of {MAX_ATTEMPTS} trajectories crashed; last: {last_error}")


def record_flight(sim: Simulation, traj: Any, job: FlightJob, config: SimConfig, attempt: int,
                  duration_s: float) -> FlightRecord | None:
    """Fly `traj` for `duration_s` [s] on ground truth (motion-capture lab: position, velocity and attitude
    from the truth, body rates from the gyro) and return the record, or None if the drone crashed."""
    rate = config.imu.rate_hz
    # The setpoints at every control time, sampled in one vectorised call (per-call sampling cost a third
    # of the simulation's time, measured). Motion-capture lab: position, velocity and attitude from the truth,
    # body rates from the gyro (SetpointTracker, which the flight core flies compiled).
    sp = traj.sample(np.arange(int(np.ceil(duration_s * rate)) + 2) * (1.0 / rate))
    table = np.column_stack([sp.pos, sp.vel, sp.acc, sp.yaw, sp.yaw_rate])
    controller = SetpointTracker(config.quad, table, rate, ControllerConfig())

    start = traj.sample(0.0)
    n_frames = int(round(duration_s * config.tof_hz)) + 1
    frames = [sim.reset(start.pos, float(start.yaw), controller, seed=int(rng_seed(job, attempt)), record=True)]
    for _ in range(n_frames - 1):
        frames.append(sim.step_frame(controller))
        if sim.crashed:
            return None
    return flight_record(sim, frames, job, config, attempt, job.trajectory_params)


def fly_explore(job: FlightJob, config: SimConfig) -> FlightRecord:
    """Fly one job with the reactive explorer in tio_gym/Explore-v0 on ground truth for `job.duration_s` [s]
    from a free start pose the env draws, and return its record (raises FlightCrashed if every attempt ends
    early: a crash, out of the room). The explorer's settings and the episode's coverage are in the
    trajectory_params attribute."""
    import dataclasses

    from envs.tio_env import ExploreEnv
    from policies.explore import ReactiveExplorer

    def make(steps: int) -> tuple[Any, Any]:
        env = ExploreEnv(scene=job.scene, state_source="ground_truth", tof_obs=True, max_episode_steps=steps,
                         scene_seed=job.seed, scene_params=job.scene_params or None, sim_config=config)
        return env, ReactiveExplorer.from_env(env)

    def params(actor: Any, info: dict[str, Any], total: float) -> dict[str, Any]:
        return {"policy": "explore", "state_source": "ground_truth",
                "explorer": _jsonable(dataclasses.asdict(actor.config)),
                "coverage": float(info["coverage"]), "plan_coverage": float(info["plan_coverage"])}

    return fly_closed_loop(job, config, make, params)


def fly_policy(job: FlightJob, config: SimConfig) -> FlightRecord:
    """Fly one job with the stable-baselines3 policy at ``job.trajectory_params["policy_path"]`` on ground truth, in
    the env of its task (policy_env_id) with the flight settings of its sidecar (policies.rl.read_policy_flight),
    for `job.duration_s` [s] or until the task is done (a Waypoints policy that reaches every waypoint), and return
    its record (raises FlightCrashed if every attempt fails: a crash, out of the room). The trajectory_params
    attribute holds the policy's path, name, SHA-256 and flight settings, its env, the episode's return and the
    task's final figures."""
    import dataclasses

    from policies.rl import check_spaces, load_policy
    from tio_gym.fly import TOF_OBS_DIM, make_env

    path = Path(job.trajectory_params["policy_path"])
    env_id = policy_env_id(path)
    model = load_policy(path)
    tof_obs = model.observation_space.shape == (TOF_OBS_DIM,)
    digest = file_sha256(path)
    planned = job.trajectory_params.get("policy_sha256", digest)
    if digest != planned:
        raise ValueError(f"{job.file}: policy {path} changed since the collection was planned (SHA-256 {digest[:12]}, "
                         f"planned {planned[:12]})")

    def make(steps: int) -> tuple[Any, Any]:
        env = make_env(env_id, scene=job.scene, state_source="ground_truth", tof_obs=tof_obs, max_episode_steps=steps,
                       scene_seed=job.seed, scene_params=job.scene_params or None, sim_config=config,
                       flight_config=model.flight.flight_config())
        check_spaces(model, env, name=f"policy {path}")
        return env, model

    def params(actor: Any, info: dict[str, Any], total: float) -> dict[str, Any]:
        final = {k: (v.item() if isinstance(v, np.generic) else v) for k, v in info.items()
                 if isinstance(v, (bool, int, float, np.generic))}
        return {"policy": path.stem, "policy_path": str(path), "policy_sha256": digest, "env_id": env_id,
                "state_source": "ground_truth", "flight": dataclasses.asdict(model.flight), "tof_obs": tof_obs,
                "return": total, "final": final}

    return fly_closed_loop(job, config, make, params)


def fly_closed_loop(job: FlightJob, config: SimConfig, make: Any, params: Any) -> FlightRecord:
    """Fly one job in closed loop: ``make(steps)`` gives a tio-gym env of one flight limited to `steps` frames
    and its actor (``predict(obs, deterministic=True)``); the episode runs from ``reset(seed=rng_seed(job,
    attempt))`` to its truncation or the task's end, and ``params(actor, final info, return)`` gives what goes
    into trajectory_params beside the job's own. Raises FlightCrashed when every attempt fails (a crash, out of
    the room, a diverged estimate)."""
    steps = int(round(job.duration_s * config.tof_hz))
    last_error = ""
    for attempt in range(MAX_ATTEMPTS):
        env, actor = make(steps)
        try:
            flights = env.unwrapped.flights
            flights.record = True
            obs, info = env.reset(seed=rng_seed(job, attempt))
            if hasattr(actor, "reset"):
                actor.reset()
            frames = [flights.frames[0]]
            terminated = truncated = False
            total = 0.0
            while not (terminated or truncated):
                action, _ = actor.predict(obs, deterministic=True)
                obs, reward, terminated, truncated, info = env.step(np.asarray(action, dtype=np.float32).reshape(4))
                total += float(reward)
                frames.append(flights.frames[0])
            failed = {k: bool(info.get(k, False)) for k in ("crashed", "out_of_bounds", "diverged")}
            if not any(failed.values()):
                return flight_record(flights.sims[0], frames, job, config, attempt,
                                     {**params(actor, info, total), **job.trajectory_params})
            last_error = ("crashed" if failed["crashed"] else "left the room" if failed["out_of_bounds"] else
                          "diverged") + f" after {len(frames) - 1} frames (attempt {attempt})"
        finally:
            env.close()
    raise FlightCrashed(f"{job.file}: every one of {MAX_ATTEMPTS} {job.trajectory} flights ended early; "
                        f"last: {last_error}")


def flight_record(sim: Simulation, frames: list[Any], job: FlightJob, config: SimConfig, attempt: int,
                  trajectory_params: dict[str, Any]) -> FlightRecord:
    """The record of a flight just flown in `sim` (reset with record=True): its frames (envs.simulation.Frame)
    and the simulation's log of the raw IMU stream and the truth at the IMU times."""
    stream = sim.log.arrays()
    attrs = {
        "scene": job.scene, "scene_params": sim.scene.params, "trajectory": job.trajectory,
        "trajectory_params": _jsonable(trajectory_params), "seed": job.seed, "attempt": attempt,
        "config": config.to_dict(), "status_convention": "paper", "view_order": "front,right,back,down,left,up",
        "tof_hz": config.tof_hz, "imu_hz": config.imu.rate_hz, "producer": f"tio-gym {__version__}",
    }
    rec = FlightRecord(
        frame_t=np.array([f.t for f in frames]),
        range_mm=np.stack([f.range_mm for f in frames]),
        status=np.stack([f.status for f in frames]),
        frame_imu=np.stack([f.imu for f in frames]),
        frame_pos=np.stack([f.truth.pos for f in frames]),
        frame_quat=np.stack([f.truth.quat for f in frames]),
        frame_vel=np.stack([f.truth.vel for f in frames]),
        imu_t=stream["t"], imu_gyro=stream["gyro"].astype(np.float32), imu_acc=stream["acc"].astype(np.float32),
        gt_pos=stream["pos"], gt_quat=stream["quat"], gt_vel=stream["vel"], gt_omega=stream["omega"],
        attrs=attrs,
    )
    rec.attrs["duration_s"] = rec.duration_s
    rec.attrs["length_m"] = rec.length_m
    return rec


def rng_seed(job: FlightJob, attempt: int) -> int:
    """The simulation's noise seed for one attempt of a job (independent of the trajectory draw)."""
    return int(np.random.SeedSequence([job.seed, attempt, 7]).generate_state(1)[0])


def _jsonable(d: dict[str, Any]) -> dict[str, Any]:
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in d.items()}


def plan_jobs(scene: str, trajectory: str, sequences: int, seed: int, duration_s: float,
              scene_params: dict[str, Any] | None = None) -> list[FlightJob]:
    """`sequences` flights with seeds seed, seed+1, ...; trajectory a kind or ``policy:PATH`` (policy_trajectory)."""
    if sequences < 1:
        raise ValueError(f"--sequences must be >= 1, got {sequences}")
    params: dict[str, Any] = {}
    if trajectory.startswith(POLICY_PREFIX):
        trajectory, params = policy_trajectory(trajectory)
    return [FlightJob(scene, trajectory, seed + i, duration_s, dict(scene_params or {}), dict(params))
            for i in range(sequences)]


# The paper-sized preset: >= 10,000 s over the four named scenes plus procedural rooms, 20 % canonical
# paths and 80 % random flights (the paper's benchmark: 9,492 s, 2,195 m, 20 % canonical).
PAPER_SCENES = ("corridor", "office", "pantry", "meeting_room", "random")
PAPER_RANDOM_PER_SCENE = 20  # flights; 70:15:15 -> 14 / 3 / 3
PAPER_RANDOM_S = 82.0  # s per random flight
PAPER_CANONICAL_PER_KIND = 2  # flights per scene and canonical kind
PAPER_CANONICAL_S = 51.5  # s per canonical flight


def paper_jobs(seed: int = 0) -> list[FlightJob]:
    """The jobs of `collect --preset paper` (5 x 20 x 82 s random + 5 x 4 x 2 x 51.5 s canonical = 10,260 s)."""
    jobs = []
    for si, scene in enumerate(PAPER_SCENES):
        base = seed + 1000 * si
        jobs += [FlightJob(scene, "random", base + i, PAPER_RANDOM_S) for i in range(PAPER_RANDOM_PER_SCENE)]
        for ki, kind in enumerate(("circle", "figure_eight", "square", "line")):
            jobs += [FlightJob(scene, kind, base + 100 + 10 * ki + i, PAPER_CANONICAL_S)
                     for i in range(PAPER_CANONICAL_PER_KIND)]
    return jobs


# The agile preset: random flights only, at the closed-loop policies' pace instead of the paper's. Measured
# on the estimate-free (ground-truth) closed loop, `tio-gym fly` per-episode maxima: the reactive explorer
# cruises at 0.8 m/s and turns at 1 rad/s, reaching 0.92-1.06 m/s and 14-18 deg of tilt; the paper preset's
# training flights stay under 0.70 m/s and 7.9 deg (99th percentiles, estimator/checkpoints/MODEL_CARD.md).
# These parameters (policies.random_flights.RandomFlightConfig; units there) give a mean speed of 0.51-0.55 m/s,
# 99th percentiles of 0.9-1.15 m/s and 1.2-1.7 m/s^2 of horizontal acceleration, and yaw rates up to 1 rad/s
# over the five scenes (one 82 s draw per scene, seed 7). Not part of the paper's benchmark: its test split
# adds to, and never replaces, the paper preset's.
AGILE_TRAJECTORY = {"v_max": 1.2, "a_max": 2.5, "mean_speed": 0.55, "yaw_rate_max": 1.0, "yaw_acc_max": 2.0,
                    "stop_prob": 0.1, "cruise_frac_min": 0.4, "knot_dt_s": 0.35}
AGILE_PER_SCENE = 20  # random flights per scene (70:15:15 -> 14 / 3 / 3), as the paper preset's
AGILE_S = PAPER_RANDOM_S  # s per flight


def agile_jobs(seed: int = 0) -> list[FlightJob]:
    """The jobs of `collect --preset agile` (5 scenes x 20 random flights x 82 s = 8,200 s, AGILE_TRAJECTORY)."""
    jobs = []
    for si, scene in enumerate(PAPER_SCENES):
        base = seed + 1000 * si
        jobs += [FlightJob(scene, "random", base + i, AGILE_S, trajectory_params=dict(AGILE_TRAJECTORY))
                 for i in range(AGILE_PER_SCENE)]
    return jobs


# The curved preset: random flights whose legs are often helical arcs (sustained turning at one speed, up to
# more than a lap), a little above the paper's pace. The paper preset's random flights fly straight legs
# between waypoints, so no training flight turns for long; the canonical circles and figure-eights of the
# test split do (circles of 0.56-1.0 m radius at 0.5 m/s). These flights hold turns of 0.5-2 m radius for
# 90-450 deg, cruising at 0.3-1 m/s; they are random flights (new arcs, radii, speeds, climbs and yaw each
# draw), not the canonical paths. Measured (`collect --preset curved`, seed 0): 8,200 s, 2,909 m. Not part
# of the paper's benchmark: its test split adds to, and never replaces, the paper preset's. Units and
# limits in policies.random_flights.RandomFlightConfig.
CURVED_TRAJECTORY = {"arc_prob": 0.5, "mean_speed": 0.35, "cruise_frac_min": 0.3}
CURVED_PER_SCENE = 20  # random flights per scene (70:15:15 -> 14 / 3 / 3), as the paper preset's
CURVED_S = PAPER_RANDOM_S  # s per flight


def curved_jobs(seed: int = 0) -> list[FlightJob]:
    """The jobs of `collect --preset curved` (5 scenes x 20 random flights x 82 s = 8,200 s, CURVED_TRAJECTORY)."""
    return [FlightJob(scene, "random", seed + 1000 * si + i, CURVED_S, trajectory_params=dict(CURVED_TRAJECTORY))
            for si, scene in enumerate(PAPER_SCENES) for i in range(CURVED_PER_SCENE)]


PRESETS = {"paper": paper_jobs, "agile": agile_jobs, "curved": curved_jobs}  # collect --preset NAME


def _is_done(path: Path, job: FlightJob, config_json: Any) -> dict[str, Any] | None:
    """The manifest entry of an already complete file for this job, or None. Raises ValueError when the
    file was recorded with another simulator configuration (config_json: the JSON form of this run's)."""
    if not path.is_file():
        return None
    try:
        attrs = read_attrs(path)
    except DatasetError:
        return None
    if (attrs["scene"], attrs["trajectory"], int(attrs["seed"])) != (job.scene, job.trajectory, job.seed):
        return None
    recorded = json.loads(attrs["config"]) if isinstance(attrs.get("config"), str) else attrs.get("config")
    if recorded != config_json:
        realism = recorded.get("realism", "datasheet") if isinstance(recorded, dict) else "unknown"
        raise ValueError(f"{path} was recorded with another simulator configuration (realism {realism!r}, "
                         f"this run: {config_json['realism']!r}); collect into another --out folder")
    if is_policy_trajectory(job.trajectory):
        params = attrs.get("trajectory_params")
        params = json.loads(params) if isinstance(params, str) else params or {}
        if params.get("policy_sha256") != job.trajectory_params.get("policy_sha256"):
            raise ValueError(f"{path} was flown by another policy file than {job.trajectory_params['policy_path']} "
                             "(its SHA-256 differs); collect into another --out folder")
    if "duration_s" not in attrs or "length_m" not in attrs:
        return None
    return manifest_entry(path.name, attrs, attrs["duration_s"], attrs["length_m"])


def _fixed_split_entries(out: Path, planned: set[str], config_json: Any) -> list[dict[str, Any]]:
    """The manifest entries of `out` that an earlier `collect --split` run fixed to their split and that this
    run does not plan, each file still present; ValueError when one was recorded with another simulator
    configuration (one folder holds one configuration)."""
    if not (out / MANIFEST).is_file():
        return []
    kept = []
    for e in read_manifest(out):
        if not e.get("split_fixed") or e["file"] in planned or not (out / e["file"]).is_file():
            continue
        attrs = read_attrs(out / e["file"])
        recorded = json.loads(attrs["config"]) if isinstance(attrs.get("config"), str) else attrs.get("config")
        if recorded != config_json:
            realism = recorded.get("realism", "datasheet") if isinstance(recorded, dict) else "unknown"
            raise ValueError(f"{out / e['file']} was recorded with another simulator configuration (realism "
                             f"{realism!r}, this run: {config_json['realism']!r}); collect into another --out folder")
        kept.append(e)
    return kept


def _worker(args: tuple[FlightJob, SimConfig, str]) -> dict[str, Any]:
    job, config, out = args
    try:
        rec = fly(job, config)
    except FlightCrashed as e:
        return {"file": job.file, "error": str(e)}
    write_sequence(Path(out) / job.file, rec)
    return manifest_entry(job.file, rec)


def collect(jobs: Iterable[FlightJob], out_dir: str | os.PathLike, config: SimConfig | None = None,
            workers: int = 1, progress: bool = True, split_seed: int = 0, backend: str = "local",
            address: str | None = None, only_split: str | None = None) -> dict[str, Any]:
    """Record every job not already complete in `out_dir`, then write manifest.json.

    backend / address: where the flights run (tio_gym.backend.run_items); each file depends only on
    its job, so every backend writes the same files.
    only_split: record only the jobs that the whole job list puts in this split (train, val or test), each
    marked with it in the manifest: the same flights as that split of a full collection.
    Returns a summary: files written, skipped (already complete), failed, flight seconds and metres.
    """
    config = config or SimConfig()
    jobs = list(jobs)
    fixed: dict[str, str] = {}
    if only_split is not None:
        if only_split not in SPLITS:
            raise ValueError(f"only_split={only_split!r}: expected one of {', '.join(SPLITS)}")
        planned = assign_splits([{"file": j.file, "scene": j.scene, "trajectory": j.trajectory} for j in jobs],
                                split_seed)
        fixed = {e["file"]: e["split"] for e in planned if e["split"] == only_split}
        jobs = [j for j in jobs if j.file in fixed]

    def entry(e: dict[str, Any]) -> dict[str, Any]:
        return {**e, "split": fixed[e["file"]], "split_fixed": True} if fixed else e

    if workers < 1:
        raise ValueError(f"--workers must be >= 1, got {workers}")
    check_backend(backend, address)
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".write_test"
        probe.write_text("")
        probe.unlink()
    except OSError as e:
        raise OSError(f"output folder {out} is not writable ({e.strerror})") from None
    for stale in out.glob("*.h5.tmp"):
        stale.unlink()
    config_json = json.loads(json.dumps(config.to_dict()))
    # The other splits recorded into this folder by earlier `--split` runs stay in its manifest.
    kept = _fixed_split_entries(out, {j.file for j in jobs}, config_json)
    entries, todo = [], []
    for job in jobs:
        done = _is_done(out / job.file, job, config_json)
        (entries.append(entry(done)) if done else todo.append(job))
    skipped = len(entries)
    failures: list[str] = []
    bar = tqdm(total=len(jobs), initial=skipped, unit="flight", desc="collect", disable=not progress)
    results = run_items(_worker, [(j, config, str(out)) for j in todo], backend, workers, address)
    try:
        for res in results:
            if "error" in res:
                failures.append(res["error"])
            else:
                entries.append(entry(res))
                write_manifest(out, kept + entries, split_seed)
            bar.update(1)
            bar.set_postfix(flight_s=f"{sum(e['duration_s'] for e in entries):.0f}")
    finally:
        bar.close()
        results.close()
    write_manifest(out, kept + entries, split_seed)
    return {"files": len(entries), "written": len(entries) - skipped, "skipped": skipped,
            "failed": failures, "flight_s": sum(e["duration_s"] for e in entries),
            "length_m": sum(e["length_m"] for e in entries), "out": str(out)}
