"""`tio-gym fly --minari DATASET_ID`: the flown episodes as a Minari dataset, for offline RL on logged flights.

An :class:`EpisodeLog` wraps the env that `tio_gym.fly.fly` flies (``fly(config, wrap_env=log.wrap)``) and keeps each
episode's observations (the reset's and every step's, steps + 1 rows), actions, rewards, terminations and
truncations, and of every info the entries that the reset and each step both carry (INFO_KEYS: the true pose and
velocity, the estimate, its error and the crash flag; envs/tio_env.py's spec). :func:`write_minari` writes them
with Minari's own ``minari.create_dataset_from_buffers`` (format hdf5) under Minari's path convention: the folder
of ``$MINARI_DATASETS_PATH``, else ``~/.minari/datasets``, then the dataset id (``[NAMESPACE/]NAME-vVERSION``), so
``minari.load_dataset(DATASET_ID)`` loads it. The dataset's metadata carries the run's settings under ``tio_gym``
(its tio_gym.fly.FlyConfig with the onboard settings resolved, JSON), and its env spec builds the env the episodes
were flown in from them (entry point :func:`recorded_env`), so ``dataset.recover_environment()`` gives that env:
the same scene, state source, degradation, realism, episode limit and flight settings.

Minari is the optional extra ``tio-gym[minari]``, imported only here. :func:`check_dataset_id` refuses a
malformed id or one that already exists before anything is flown; the dataset is written into a hidden folder
beside the others and renamed into place when complete, so an interrupted or failed write leaves no dataset and
an existing one is never overwritten.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import tempfile
import warnings
from pathlib import Path
from typing import Any, Iterator

import gymnasium as gym
import numpy as np

from tio_gym import __version__

# The info entries kept per step: those the reset's info and every step's share (envs/tio_env.py).
INFO_KEYS = ("gt_pos", "gt_quat", "gt_vel", "est_pos", "est_quat", "est_vel", "est_error_m", "crashed")
DATASET_ID_FORM = "[NAMESPACE/]NAME-vVERSION, e.g. tio-gym/waypoints-ppo-v0"


def _minari() -> Any:
    try:
        import minari
    except ImportError:
        raise ValueError("--minari needs the minari package: pip install 'tio-gym[minari]'") from None
    return minari


def check_dataset_id(dataset_id: str) -> Path:
    """The folder a new Minari dataset of this id goes to (Minari's path convention, module docstring); ValueError
    for a malformed id, one without a version, or one that already exists there."""
    minari = _minari()
    from minari.dataset.minari_dataset import parse_dataset_id

    if not isinstance(dataset_id, str) or not re.search(r"-v\d+$", dataset_id):
        raise ValueError(f"Minari dataset id {dataset_id!r}: expected {DATASET_ID_FORM}")
    try:
        parse_dataset_id(dataset_id)
    except (ValueError, TypeError):
        raise ValueError(f"Minari dataset id {dataset_id!r}: expected {DATASET_ID_FORM}") from None
    path = Path(minari.storage.get_dataset_path(dataset_id))
    if path.exists():
        raise ValueError(f"a Minari dataset {dataset_id!r} already exists at {path}; give another name or version")
    return path


class EpisodeLog:
    """The episodes flown through the envs it wraps (module docstring): ``episodes``, one dict per episode with
    ``seed``, ``observations`` (steps + 1, ...), ``actions`` (steps, ...), ``rewards``, ``terminations``,
    ``truncations`` (steps,) and ``infos`` (INFO_KEYS, each steps + 1 rows)."""

    def __init__(self) -> None:
        self.episodes: list[dict[str, Any]] = []
        self.observation_space: gym.Space | None = None
        self.action_space: gym.Space | None = None

    def wrap(self, env: gym.Env) -> gym.Env:
        """`env` wrapped so that every episode flown through it is logged here."""
        self.observation_space, self.action_space = env.observation_space, env.action_space
        return _Recording(env, self)

    def start(self, seed: int | None, obs: Any, info: dict[str, Any]) -> None:
        """Open an episode at a reset (seed the reset's, obs and info what it returned)."""
        self.episodes.append({"seed": seed, "observations": [np.array(obs)], "actions": [], "rewards": [],
                              "terminations": [], "truncations": [],
                              "infos": {k: [np.array(info[k])] for k in INFO_KEYS}})

    def add(self, action: Any, obs: Any, reward: float, terminated: bool, truncated: bool,
            info: dict[str, Any]) -> None:
        """Append one step to the open episode."""
        if not self.episodes:
            raise ValueError("EpisodeLog.add before any reset")
        ep = self.episodes[-1]
        ep["actions"].append(np.array(action))
        ep["observations"].append(np.array(obs))
        ep["rewards"].append(float(reward))
        ep["terminations"].append(bool(terminated))
        ep["truncations"].append(bool(truncated))
        for k in INFO_KEYS:
            ep["infos"][k].append(np.array(info[k]))


class _Recording(gym.Wrapper):
    """Passes every reset and step through to the env and logs it in an EpisodeLog."""

    def __init__(self, env: gym.Env, log: EpisodeLog) -> None:
        super().__init__(env)
        self._log = log

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        self._log.start(seed, obs, info)
        return obs, info

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._log.add(action, obs, reward, terminated, truncated, info)
        return obs, reward, terminated, truncated, info


@contextlib.contextmanager
def _datasets_root(path: Path) -> Iterator[None]:
    """Minari's datasets folder set to `path` for the calls inside (Minari reads MINARI_DATASETS_PATH on each)."""
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(path)
    try:
        yield
    finally:
        if old is None:
            del os.environ["MINARI_DATASETS_PATH"]
        else:
            os.environ["MINARI_DATASETS_PATH"] = old


def write_minari(dataset_id: str, log: EpisodeLog, settings: dict[str, Any] | None = None,
                 algorithm_name: str | None = None, description: str | None = None,
                 env_spec: gym.envs.registration.EnvSpec | None = None) -> Path:
    """Write the logged episodes as the Minari dataset `dataset_id` (module docstring) and return its folder.

    settings: JSON-able flight settings recorded in the dataset's metadata under ``tio_gym``; algorithm_name and
    description: Minari's metadata fields; env_spec: the spec ``recover_environment`` makes (JSON-able kwargs; the
    env is not built here). ValueError for a bad or existing id (check_dataset_id) or an empty log."""
    minari = _minari()
    from minari.data_collector.episode_buffer import EpisodeBuffer
    from minari.dataset.minari_dataset import parse_dataset_id

    final = check_dataset_id(dataset_id)
    if not log.episodes or log.observation_space is None:
        raise ValueError("no episodes to write to a Minari dataset")
    buffers = [EpisodeBuffer(id=k, seed=ep["seed"], observations=np.stack(ep["observations"]),
                             actions=np.stack(ep["actions"]), rewards=np.array(ep["rewards"], dtype=np.float64),
                             terminations=np.array(ep["terminations"], dtype=bool),
                             truncations=np.array(ep["truncations"], dtype=bool),
                             infos={k: np.stack(v) for k, v in ep["infos"].items()})
               for k, ep in enumerate(log.episodes)]
    root = Path(minari.storage.get_dataset_path())
    staging = Path(tempfile.mkdtemp(prefix=".tio-gym-", dir=root))  # hidden: Minari's listings skip it
    try:
        with _datasets_root(staging), warnings.catch_warnings():
            # Minari warns of every metadata field left unset; these have no value to give here.
            warnings.filterwarnings("ignore", message=r"`(author|author_email|code_permalink|eval_env)` is set to None")
            warnings.filterwarnings("ignore", message=r"env_spec is None")
            dataset = minari.create_dataset_from_buffers(
                dataset_id, buffers, observation_space=log.observation_space, action_space=log.action_space,
                algorithm_name=algorithm_name, description=description, data_format="hdf5")
            extra: dict[str, Any] = {"tio_gym": {"producer": f"tio-gym {__version__}", **(settings or {})}}
            if env_spec is not None:  # set after creation: given to create_dataset_from_buffers, it builds the env
                extra["env_spec"] = env_spec.to_json()
            dataset.storage.update_metadata(extra)
        built = staging / Path(*dataset_id.split("/"))
        namespace = parse_dataset_id(dataset_id)[0]
        if namespace is not None:
            from minari.namespace import create_namespace, list_local_namespaces

            if namespace not in list_local_namespaces():
                create_namespace(namespace)
        final.parent.mkdir(parents=True, exist_ok=True)
        if final.exists():
            raise ValueError(f"a Minari dataset {dataset_id!r} appeared at {final} while this one was written; "
                             "give another name or version")
        os.rename(built, final)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return final


def fly_config_json(config: Any) -> dict[str, Any]:
    """The JSON form of a tio_gym.fly.FlyConfig with its onboard settings resolved (FlyConfig.resolved)."""
    import dataclasses

    c = dataclasses.asdict(config.resolved())
    return {k: (os.fspath(v) if isinstance(v, os.PathLike) else v) for k, v in c.items()}


def recorded_env(fly_config: dict[str, Any], tof_obs: bool = False) -> gym.Env:
    """The env a `tio-gym fly` run flew, from fly_config_json's form of its FlyConfig (the entry point of the Minari
    dataset's env spec): tio_gym.fly.make_env of the config's env id and keyword arguments."""
    from envs.onboard import VelocityFilterConfig
    from tio_gym.fly import FlyConfig, make_env

    fields = dict(fly_config)
    if isinstance(fields.get("velocity_filter"), dict):
        fields["velocity_filter"] = VelocityFilterConfig(**fields["velocity_filter"])
    config = FlyConfig(**fields)
    return make_env(config.env_id, **config.env_kwargs(tof_obs=tof_obs))


def write_fly_dataset(dataset_id: str, log: EpisodeLog, config: Any) -> dict[str, Any]:
    """Write the episodes of a `tio_gym.fly.fly` run of `config` (a FlyConfig; the episodes logged by `log`) as the
    Minari dataset `dataset_id` (write_minari) with its settings and env spec (module docstring); returns
    dataset_id, path, episodes and steps."""
    from gymnasium.envs.registration import EnvSpec

    from tio_gym.fly import TOF_OBS_DIM

    settings = fly_config_json(config)
    tof_obs = log.observation_space is not None and log.observation_space.shape == (TOF_OBS_DIM,)
    spec = EnvSpec(id=config.env_id, entry_point=f"{__name__}:recorded_env",
                   kwargs={"fly_config": settings, "tof_obs": tof_obs})
    description = (f"tio-gym fly: {config.policy} on {config.env_id} in {config.scene}, state source "
                   f"{config.state_source}; infos hold the truth (gt_*) and the estimate (est_*) (envs/tio_env.py)")
    path = write_minari(dataset_id, log, settings, algorithm_name=str(config.policy), description=description,
                        env_spec=spec)
    return {"dataset_id": dataset_id, "path": str(path), "episodes": len(log.episodes),
            "steps": sum(len(ep["actions"]) for ep in log.episodes)}
