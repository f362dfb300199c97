"""Batched envs: N simulations stepped together with ONE estimator step for all N per frame.

- `TioVectorEnv` (and `HoverVectorEnv`, `WaypointsVectorEnv`, `ExploreVectorEnv`, the ids'
  `gymnasium.make_vec` entry points): a Gymnasium VectorEnv with next-step autoreset (Gymnasium's
  default): the step after an env's episode ends resets that env, returns its first observation with
  reward 0 and ignores its action; the other envs step in the same batched estimator call.
  `reset(seed=s)` seeds env i with s + i, so env i flies exactly what
  `gymnasium.make(id).reset(seed=s + i)` flies with the same actions.
- `envs.sb3_vec_env.TioSB3VecEnv`: the same batch as a stable-baselines3 VecEnv (in its own module, so that
  this one imports without stable-baselines3).

Both take `workers=W`: 1 (default) flies the batch in this process; W >= 2 spreads its slots over W worker
processes (envs.workers.WorkerFlightBatch), each flying a contiguous slice with its own batched estimator call per
frame, for the same episodes as one process flies. Close the env (or use it in a `with` block) to stop them.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from envs.flights import FlightBatch
from envs.render import ChaseCamera
from envs.tio_env import ENV_KWARGS, ExploreEnv, HoverEnv, TioEnv, WaypointsEnv
from envs.workers import WorkerFlightBatch

_ENV_CLASSES: dict[str, type[TioEnv]] = {"hover": HoverEnv, "waypoints": WaypointsEnv, "explore": ExploreEnv}


def flight_batch(task: str, num_envs: int, kwargs: dict[str, Any], workers: int = 1
                 ) -> FlightBatch | WorkerFlightBatch:
    """The FlightBatch of num_envs flights of `task` from a vector env's keyword arguments (the single env's,
    envs.tio_env; render_mode is the vector env's own), or with workers >= 2 its WorkerFlightBatch over that many
    processes; ValueError naming an unknown task or argument or a bad number of workers."""
    if task not in _ENV_CLASSES:
        raise ValueError(f"unknown task {task!r}; expected one of {', '.join(_ENV_CLASSES)}")
    if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
        raise ValueError(f"num_envs={num_envs!r}: expected an integer >= 1")
    unknown = sorted(set(kwargs) - set(ENV_KWARGS) - {"render_mode"})
    if unknown:
        raise ValueError(f"unknown keyword argument(s) {unknown}; allowed: {', '.join(ENV_KWARGS)}")
    kw = dict(kwargs)
    kw.pop("render_mode", None)
    if kw.get("max_episode_steps") is None:
        kw["max_episode_steps"] = _ENV_CLASSES[task].default_max_episode_steps
    if isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or not 1 <= workers <= num_envs:
        raise ValueError(f"workers={workers!r} for {num_envs} env(s): expected an integer from 1 to num_envs")
    if workers > 1:
        return WorkerFlightBatch(task, int(num_envs), kw, int(workers))
    return FlightBatch(int(num_envs), task, **kw)


def batch_infos(infos: list[dict[str, Any]]) -> dict[str, Any] | None:
    """Gymnasium's vector infos (VectorEnv._add_info over the envs in order) of flat infos, one array per key: each
    key in order of first appearance, then its mask `_key`; the array's dtype is that of the key's first value (a
    Python int, float or bool's, a numpy scalar's type, an ndarray's dtype with its shape after the env axis;
    None-filled object arrays for other values), unset envs zero. None where Gymnasium's element-by-element
    assignment could differ: a dict value, a `final_obs` key, or a key whose values differ in type, or as
    ndarrays in dtype or shape, an object ndarray or an ndarray subclass."""
    n = len(infos)
    columns: dict[str, tuple[list[int], Sequence[Any]]] = {}
    order = list(infos[0]) if n else []
    if all(list(info) == order for info in infos):  # the usual case: every env's keys, in one order
        every = list(range(n))
        columns = dict(zip(order, ((every, values) for values in zip(*(info.values() for info in infos)))))
    else:
        for i, info in enumerate(infos):
            for key, value in info.items():
                column = columns.get(key)
                if column is None:
                    columns[key] = column = ([], [])
                column[0].append(i)
                column[1].append(value)
    vector: dict[str, Any] = {}
    for key, (envs, values) in columns.items():
        first = values[0]
        kind = type(first)
        if key == "final_obs" or kind is dict or len(set(map(type, values))) > 1:
            return None
        if kind in (int, float, bool) or issubclass(kind, np.number):
            dtype, shape = np.dtype(kind), ()
        elif kind is np.ndarray and first.dtype != object:
            if any(v.dtype != first.dtype or v.shape != first.shape for v in values):
                return None
            dtype, shape = first.dtype, first.shape
        elif issubclass(kind, np.ndarray):
            return None
        else:
            dtype, shape = None, ()
        if dtype is None:
            array = np.full(n, fill_value=None, dtype=object)
            for i, v in zip(envs, values):
                array[i] = v
        elif len(envs) == n:  # every env has the key: its values in env order
            array = np.array(values, dtype=dtype)
        else:
            array = np.zeros((n, *shape), dtype=dtype)
            array[envs] = np.array(values, dtype=dtype)
        mask = np.zeros(n, dtype=np.bool_)
        mask[envs] = True
        vector[key], vector[f"_{key}"] = array, mask
    return vector


def check_render_mode(render_mode: str | None) -> None:
    """ValueError unless render_mode is None or 'rgb_array'."""
    if render_mode not in (None, "rgb_array"):
        raise ValueError(f"render_mode={render_mode!r}: expected None or 'rgb_array'")


def render_all(flights: FlightBatch | WorkerFlightBatch, camera: ChaseCamera) -> tuple[np.ndarray, ...]:
    """Each slot's chase view (240, 320, 3) uint8, with its true and estimated paths (a worker batch's rendered in
    its workers)."""
    if isinstance(flights, WorkerFlightBatch):
        return flights.render()
    images = []
    for i, sim in enumerate(flights.sims):
        f = flights.frames[i]
        if f is None:
            raise RuntimeError("render called before reset()")
        images.append(camera.render(sim.client, sim.scene, f.truth.pos, f.truth.quat,
                                    np.array(flights.true_path[i]), np.array(flights.est_path[i])))
    return tuple(images)


class TioVectorEnv(VectorEnv):
    """N flights of one task in one batch (module docstring); kwargs as the single env's (envs.tio_env);
    workers: processes flying the batch (1, default: this one)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 15, "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, task: str, num_envs: int = 1, render_mode: str | None = None, workers: int = 1,
                 **kwargs: Any) -> None:
        check_render_mode(render_mode)
        self.flights = flight_batch(task, num_envs, kwargs, workers)
        self.workers = int(workers)
        self.task = task
        self.num_envs = self.flights.num_envs
        self.render_mode = render_mode
        self.single_observation_space = self.flights.observation_space
        self.single_action_space = self.flights.action_space
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._rngs = [seeding.np_random(None)[0] for _ in range(self.num_envs)]
        self._autoreset = np.zeros(self.num_envs, dtype=bool)
        self._camera = ChaseCamera() if render_mode == "rgb_array" else None
        self._started = False

    def reset(self, *, seed: int | Sequence[int] | None = None, options: dict | None = None
              ) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset every env; seed int s gives env i the seed s + i, a sequence one seed per env."""
        if seed is not None:
            seeds = [seed + i for i in range(self.num_envs)] if isinstance(seed, (int, np.integer)) else list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"reset got {len(seeds)} seeds for {self.num_envs} envs")
            self._rngs = [seeding.np_random(int(s))[0] for s in seeds]
        out = self.flights.advance(None, np.ones(self.num_envs, dtype=bool), self._rngs)
        self._autoreset[:] = False
        self._started = True
        return out.obs, self._infos(out.infos)

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        if not self._started:
            raise RuntimeError("TioVectorEnv.step called before reset()")
        actions = np.asarray(actions)
        if actions.shape != self.action_space.shape:
            raise ValueError(f"actions must have shape {self.action_space.shape}, got {actions.shape}")
        out = self.flights.advance(actions, self._autoreset.copy(), self._rngs)
        self._autoreset = out.terminated | out.truncated
        return out.obs, out.reward, out.terminated, out.truncated, self._infos(out.infos)

    def _infos(self, infos: list[dict[str, Any]]) -> dict[str, Any]:
        vector = batch_infos(infos)
        if vector is None:  # a nested dict, a final_obs or a key whose values' types differ: Gymnasium's own
            vector = {}
            for i, info in enumerate(infos):
                vector = self._add_info(vector, info, i)
        return vector

    def render(self) -> tuple[np.ndarray, ...] | None:
        return None if self._camera is None else render_all(self.flights, self._camera)

    def close_extras(self, **kwargs: Any) -> None:
        self.flights.close()

    def __enter__(self) -> "TioVectorEnv":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


class HoverVectorEnv(TioVectorEnv):
    """`tio_gym/Hover-v0` batched (envs.tio_env.HoverEnv)."""

    def __init__(self, num_envs: int = 1, **kwargs: Any) -> None:
        super().__init__("hover", num_envs, **kwargs)


class WaypointsVectorEnv(TioVectorEnv):
    """`tio_gym/Waypoints-v0` batched (envs.tio_env.WaypointsEnv)."""

    def __init__(self, num_envs: int = 1, **kwargs: Any) -> None:
        super().__init__("waypoints", num_envs, **kwargs)


class ExploreVectorEnv(TioVectorEnv):
    """`tio_gym/Explore-v0` batched (envs.tio_env.ExploreEnv)."""

    def __init__(self, num_envs: int = 1, **kwargs: Any) -> None:
        super().__init__("explore", num_envs, **kwargs)
