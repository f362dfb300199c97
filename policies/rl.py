"""stable-baselines3 glue: train PPO or SAC on a tio-gym id with the batched SB3 VecEnv, load it back.

`train_policy` flies `n_envs` simulations in one envs.sb3_vec_env.TioSB3VecEnv (one batched estimator step
per frame for all of them; with `workers` >= 2, spread over that many processes, each with its own batched
estimator step: the same episodes, on more cores), logs to TensorBoard (OUT/tb), writes periodic checkpoints
(OUT/checkpoints/<algo>_<steps>_steps.zip) and saves the final policy atomically as OUT/policy.zip with
OUT/policy.json (what it was trained on). `load_policy` reads a saved policy and checks its spaces
against an env's.

A shipped policy carries the flight settings it was trained with in a sidecar beside its .zip,
<name>.flight.json (`PolicyFlight`: the velocity action's scale, the reference shaper, the estimator's attitude
source): a policy flown with another action scale or without the shaper commands motion it never learnt.
`read_policy_flight` reads it (the envs' defaults where there is none), `load_policy` attaches it to the model as
``model.flight``, and `tio-gym fly` applies it wherever no flag names the setting.

The observation bounds of the tio-gym envs follow the scene's room (envs.flights): by default
`load_policy` compares the observation space's shape and dtype and the action space exactly, so a
policy can fly another scene; `strict_bounds=True` also compares the observation bounds.
"""

from __future__ import annotations

import importlib
import json
import math
import os
import shutil
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from gymnasium import spaces

from envs.onboard import ActionConfig, parse_velocity_filter
from envs.registration import ENV_IDS
from envs.state_source import DEFAULT_ESTIMATOR_ROTATION, ESTIMATOR_ROTATIONS

ALGOS = ("ppo", "sac")
POLICY_FILE = "policy.zip"
META_FILE = "policy.json"
FLIGHT_SUFFIX = ".flight.json"  # the sidecar of <name>.zip is <name>.flight.json


@dataclass(frozen=True)
class TrainPolicyConfig:
    """Training run settings (units per field); algorithm hyper-parameters are SB3's defaults unless named."""

    algo: str = "ppo"
    steps: int = 200_000  # env steps in total (over all envs)
    n_envs: int = 8  # simulations stepped together
    seed: int = 0
    checkpoint_every: int = 20_000  # env steps between checkpoints
    learning_rate: float = 3e-4
    gamma: float = 0.99  # discount per frame (1/15 s): a horizon of ~100 frames, 6.7 s
    ppo_rollout_per_env: int = 256  # PPO n_steps: frames per env per rollout (shortened when steps is small)
    batch_size: int = 256  # minibatch (PPO) / replay batch (SAC)
    sac_buffer_size: int = 300_000  # SAC replay capacity in transitions (capped at steps)
    sac_learning_starts: int = 2_000  # SAC random-action steps before learning (capped at steps / 4)
    # PyTorch threads of the training process. SB3's MLPs on 8 observations gain nothing from more, and idle intra-op
    # threads that spin for work take the cores from the env workers: PPO on 8 Hover envs with the estimator, on
    # both cores of this machine, flew 585 / 361 env steps/s in 1 / 2 worker processes with 2 threads and
    # 660 / 624 with 1 (runs of 6144 steps in one session, nothing else running).
    torch_threads: int = 1

    def __post_init__(self) -> None:
        if self.algo not in ALGOS:
            raise ValueError(f"unknown algo {self.algo!r}; expected one of {', '.join(ALGOS)}")
        for name in ("steps", "n_envs", "checkpoint_every", "ppo_rollout_per_env", "batch_size", "sac_buffer_size",
                     "sac_learning_starts", "torch_threads"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"TrainPolicyConfig.{name}={v!r}: expected an integer >= 1")
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise ValueError(f"TrainPolicyConfig.seed={self.seed!r}: expected an integer >= 0")
        if not (math.isfinite(self.learning_rate) and self.learning_rate > 0.0):
            raise ValueError(f"TrainPolicyConfig.learning_rate={self.learning_rate!r}: expected a finite value > 0")
        if not (math.isfinite(self.gamma) and 0.0 < self.gamma <= 1.0):
            raise ValueError(f"TrainPolicyConfig.gamma={self.gamma!r}: expected a value in (0, 1]")


def task_of(env_id: str) -> str:
    """The envs.tasks name of a registered tio-gym id; ValueError naming the ids for any other."""
    if env_id not in ENV_IDS:
        raise ValueError(f"unknown env id {env_id!r}; expected one of {', '.join(ENV_IDS)}")
    module, cls = ENV_IDS[env_id][0].split(":")
    return getattr(importlib.import_module(module), cls).task


def _json_able(d: dict[str, Any]) -> dict[str, Any]:
    """The entries of d that JSON can hold (a model object is recorded by its type name)."""
    out = {}
    for k, v in d.items():
        try:
            json.dumps(v)
            out[k] = v
        except TypeError:
            out[k] = f"<{type(v).__name__}>"
    return out


def _algorithm(cfg: TrainPolicyConfig, env: Any, tb_dir: Path | None) -> Any:
    from stable_baselines3 import PPO, SAC

    common = dict(learning_rate=cfg.learning_rate, gamma=cfg.gamma, seed=int(cfg.seed), device="cpu", verbose=0,
                  tensorboard_log=None if tb_dir is None else str(tb_dir))
    if cfg.algo == "ppo":
        n_steps = int(min(cfg.ppo_rollout_per_env, max(8, cfg.steps // cfg.n_envs)))
        rollout = n_steps * cfg.n_envs
        batch = cfg.batch_size if rollout % cfg.batch_size == 0 else rollout  # SB3 wants rollout % batch == 0
        return PPO("MlpPolicy", env, n_steps=n_steps, batch_size=min(batch, rollout), **common)
    return SAC("MlpPolicy", env, buffer_size=int(min(cfg.sac_buffer_size, max(cfg.steps, cfg.batch_size))),
               learning_starts=int(min(cfg.sac_learning_starts, cfg.steps // 4)), batch_size=cfg.batch_size, **common)


def _progress_callback(total: int) -> Any:
    from stable_baselines3.common.callbacks import BaseCallback
    from tqdm import tqdm

    class Progress(BaseCallback):
        """A tqdm bar over env steps, on stderr."""

        def _on_training_start(self) -> None:
            self.bar = tqdm(total=total, unit="step", desc="train-policy", file=sys.stderr)

        def _on_step(self) -> bool:
            self.bar.update(min(self.num_timesteps, total) - self.bar.n)
            return True

        def _on_training_end(self) -> None:
            self.bar.close()

    return Progress()


def train_policy(env_id: str, algo: str = "ppo", steps: int = 200_000, n_envs: int = 8, seed: int = 0,
                 out_dir: str | os.PathLike = "runs/train-policy", env_kwargs: dict[str, Any] | None = None, *,
                 checkpoint_every: int | None = None, tensorboard: bool = True, progress: bool = False,
                 metadata: dict[str, Any] | None = None, workers: int = 1, **config: Any) -> dict[str, Any]:
    """Train `algo` ('ppo' or 'sac') on `env_id` for `steps` env steps over `n_envs` batched simulations.

    env_kwargs are the env's keyword arguments (envs.tio_env; e.g. state_source, scene, tof_obs, model);
    workers: processes flying the simulations (1: this one; 2 .. n_envs: envs.workers, recorded in policy.json);
    checkpoint_every (env steps) defaults to TrainPolicyConfig's, capped at steps; further TrainPolicyConfig
    fields go in **config; metadata is recorded in OUT/policy.json. Returns a summary with the saved paths
    and the training speed (env steps per second of wall time).
    """
    import torch
    from stable_baselines3.common.callbacks import CallbackList, CheckpointCallback
    from stable_baselines3.common.vec_env import VecMonitor

    from envs.sb3_vec_env import TioSB3VecEnv

    every = TrainPolicyConfig.checkpoint_every if checkpoint_every is None else checkpoint_every
    if isinstance(steps, (int, np.integer)) and not isinstance(steps, bool) and steps >= 1 \
            and isinstance(every, (int, np.integer)):
        every = min(every, steps)
    cfg = TrainPolicyConfig(algo=algo, steps=steps, n_envs=n_envs, seed=seed, checkpoint_every=every, **config)
    task = task_of(env_id)
    kwargs = dict(env_kwargs or {})
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    vec = VecMonitor(TioSB3VecEnv(task, cfg.n_envs, workers=workers, **kwargs))
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(cfg.torch_threads)
        model = _algorithm(cfg, vec, out / "tb" if tensorboard else None)
        callbacks = [CheckpointCallback(save_freq=max(cfg.checkpoint_every // cfg.n_envs, 1),
                                        save_path=str(out / "checkpoints"), name_prefix=cfg.algo)]
        if progress:
            callbacks.append(_progress_callback(cfg.steps))
        t0 = time.perf_counter()
        model.learn(total_timesteps=cfg.steps, callback=CallbackList(callbacks), tb_log_name=cfg.algo)
        wall = time.perf_counter() - t0
        final = out / POLICY_FILE
        tmp = out / f".{POLICY_FILE}.tmp.zip"  # a .zip suffix, so SB3 writes exactly this path
        model.save(tmp)
        os.replace(tmp, final)
        meta = {"env_id": env_id, "task": task, "config": asdict(cfg), "workers": int(workers),
                "env_kwargs": _json_able(kwargs),
                "num_timesteps": int(model.num_timesteps), "wall_s": wall,
                "steps_per_s": model.num_timesteps / wall if wall > 0 else float("nan"),
                "observation_space": describe_space(model.observation_space),
                "action_space": describe_space(model.action_space),
                **(metadata or {})}
        tmp_meta = out / f".{META_FILE}.tmp"
        tmp_meta.write_text(json.dumps(meta, indent=1))
        os.replace(tmp_meta, out / META_FILE)
    finally:
        vec.close()
        torch.set_num_threads(threads)
    checkpoints = sorted(str(p) for p in (out / "checkpoints").glob("*.zip"))
    return {**meta, "policy": str(final), "checkpoints": checkpoints,
            "tensorboard": str(out / "tb") if tensorboard else None}


@dataclass(frozen=True)
class PolicyFlight:
    """The flight settings a policy is flown with (its <name>.flight.json sidecar): the action scale, the shaper
    and the onboard velocity filter it was trained with, and the estimator's attitude source of its card's
    figures."""

    action_max_speed: float = ActionConfig.max_speed_xy_mps  # m/s per horizontal axis an action of 1 commands
    reference_shaping: bool = False  # velocity actions through the onboard loop's shaper (ActionConfig)
    estimator_rotation: str = DEFAULT_ESTIMATOR_ROTATION  # the estimator's attitude increment: gyro or model
    # the onboard loop's velocity filter as `--velocity-filter` writes it (envs.onboard.parse_velocity_filter:
    # "source", "hold" or "S,D"); "source": the state source's own (envs.flights.SOURCE_VELOCITY_FILTERS)
    velocity_filter: str = "source"

    def __post_init__(self) -> None:
        v = self.action_max_speed
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0.0):
            raise ValueError(f"PolicyFlight.action_max_speed={v!r}: expected a finite speed > 0 in m/s")
        if not isinstance(self.reference_shaping, bool):
            raise ValueError(f"PolicyFlight.reference_shaping={self.reference_shaping!r}: expected true or false")
        if self.estimator_rotation not in ESTIMATOR_ROTATIONS:
            raise ValueError(f"PolicyFlight.estimator_rotation={self.estimator_rotation!r}: expected one of "
                             f"{', '.join(ESTIMATOR_ROTATIONS)}")
        if not isinstance(self.velocity_filter, str):
            raise ValueError(f"PolicyFlight.velocity_filter={self.velocity_filter!r}: expected 'source', 'hold' or 'S,D'")
        parse_velocity_filter(self.velocity_filter)  # ValueError naming the text

    def flight_config(self, **fields: Any) -> Any:
        """An envs.flights.FlightConfig with these settings, and any other FlightConfig fields given."""
        from envs.flights import FlightConfig

        action = ActionConfig(reference_shaping=self.reference_shaping, max_speed_xy_mps=float(self.action_max_speed))
        return FlightConfig(estimator_rotation=self.estimator_rotation, action=action,
                            velocity_filter=parse_velocity_filter(self.velocity_filter), **fields)


def flight_sidecar(policy: str | os.PathLike) -> Path:
    """The sidecar path of a policy .zip: <name>.flight.json beside it."""
    return Path(policy).with_suffix(FLIGHT_SUFFIX)


def read_policy_flight(policy: str | os.PathLike) -> PolicyFlight:
    """The flight settings in the sidecar of the policy at `policy`, or PolicyFlight() (the envs' defaults) where
    there is none; ValueError naming the file for a sidecar that does not hold PolicyFlight's fields."""
    path = flight_sidecar(policy)
    if not path.is_file():
        return PolicyFlight()
    try:
        fields = json.loads(path.read_text())
        if not isinstance(fields, dict):
            raise TypeError(f"expected a JSON object, got {type(fields).__name__}")
        return PolicyFlight(**fields)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{path}: not a policy's flight settings ({e})") from None


def write_policy_flight(policy: str | os.PathLike, flight: PolicyFlight) -> Path:
    """Write the sidecar of the policy at `policy` (atomically); returns its path."""
    path = flight_sidecar(policy)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(asdict(flight), indent=1) + "\n")
    os.replace(tmp, path)
    return path


def ship_policy(policy: str | os.PathLike, dest: str | os.PathLike, flight: PolicyFlight | None = None) -> Path:
    """Copy a trained policy .zip to dest (a .zip path; its folder is made), atomically, with the sidecar of its
    flight settings beside it when given; returns dest."""
    dest = Path(dest)
    if dest.suffix != ".zip":
        raise ValueError(f"ship destination {dest} must be a .zip path")
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.with_name(f".{dest.name}.tmp")
    shutil.copyfile(policy, tmp)
    os.replace(tmp, dest)
    if flight is not None:
        write_policy_flight(dest, flight)
    return dest


def _algo_class(path: Path) -> type:
    """PPO or SAC, from the policy class stored in an SB3 zip."""
    from stable_baselines3 import PPO, SAC
    from stable_baselines3.common.save_util import load_from_zip_file
    from stable_baselines3.sac.policies import SACPolicy

    try:
        data, _, _ = load_from_zip_file(path, device="cpu", load_data=True)
    except Exception as e:  # SB3 raises several types for foreign or truncated zips
        raise ValueError(f"{path} is not a stable-baselines3 policy file ({type(e).__name__}: {e})") from e
    policy_class = (data or {}).get("policy_class")
    if not isinstance(policy_class, type):
        raise ValueError(f"{path} is not a stable-baselines3 policy file (no policy class stored)")
    return SAC if issubclass(policy_class, SACPolicy) else PPO


def _spaces_of(env: Any) -> tuple[spaces.Space, spaces.Space]:
    """(observation space, action space) of one env, whether env is a single, Gymnasium vector or SB3 env."""
    obs, act = getattr(env, "single_observation_space", None), getattr(env, "single_action_space", None)
    return (env.observation_space if obs is None else obs), (env.action_space if act is None else act)


def describe_space(space: spaces.Space) -> str:
    """A one-line description of a space: a Box by shape, dtype and bound ranges (its repr spans many lines)."""
    if isinstance(space, spaces.Box):
        lo, hi = space.low, space.high
        return (f"Box(shape={space.shape}, dtype={space.dtype.name}, low {lo.min():.4g}..{lo.max():.4g}, "
                f"high {hi.min():.4g}..{hi.max():.4g})")
    return repr(space)


def check_spaces(model: Any, env: Any, strict_bounds: bool = False, name: str = "policy") -> None:
    """ValueError naming both spaces unless the model's observation and action spaces fit env's (module docstring)."""
    obs, act = _spaces_of(env)
    saved_obs, saved_act = model.observation_space, model.action_space
    same_shape_and_dtype = (isinstance(obs, spaces.Box) and isinstance(saved_obs, spaces.Box)
                            and obs.shape == saved_obs.shape and obs.dtype == saved_obs.dtype)
    same_obs = same_shape_and_dtype and (obs == saved_obs or not strict_bounds)
    if not same_obs:
        raise ValueError(f"{name} was trained on observation space {describe_space(saved_obs)}, but the env's is "
                         f"{describe_space(obs)}" + (" (bounds differ)" if same_shape_and_dtype else ""))
    if act != saved_act:
        raise ValueError(f"{name} was trained on action space {describe_space(saved_act)}, but the env's is "
                         f"{describe_space(act)}")


def load_policy(path: str | os.PathLike, env: Any = None, strict_bounds: bool = False) -> Any:
    """The SB3 model (PPO or SAC, on the CPU) saved at path; with env, its spaces are checked (check_spaces).

    FileNotFoundError if path is missing, ValueError for a file that is not an SB3 policy or whose spaces
    do not fit env. Act with `model.predict(obs, deterministic=True)`. ``model.flight`` is the policy's
    PolicyFlight (`read_policy_flight`): make its env with ``flight_config=model.flight.flight_config()``.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"policy file {p} does not exist")
    flight = read_policy_flight(p)
    model = _algo_class(p).load(p, device="cpu")
    model.flight = flight
    if env is not None:
        check_spaces(model, env, strict_bounds, name=f"policy {p}")
    return model
