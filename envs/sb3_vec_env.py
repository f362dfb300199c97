"""`TioSB3VecEnv`: the batched flights of envs.vector as a stable-baselines3 VecEnv.

Same-step autoreset with `info["terminal_observation"]` (SB3's convention): a reset after a done takes one
more batched estimator step in which only the reset envs advance. This module imports stable-baselines3 (the
`rl` extra); envs.vector and the Gymnasium envs do not.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np
from gymnasium.utils import seeding
from stable_baselines3.common.vec_env.base_vec_env import VecEnv

from envs.render import ChaseCamera
from envs.vector import check_render_mode, flight_batch, render_all


class TioSB3VecEnv(VecEnv):
    """stable-baselines3 VecEnv of N flights of `task` ('hover', 'waypoints', 'explore'), one batched estimator
    step per frame; kwargs as the single env's. Seeds: `seed(s)` before `reset()` gives env i the seed s + i.
    workers: processes flying the batch (1, default: this one; W >= 2: envs.workers.WorkerFlightBatch, each worker
    with its own batched estimator call). Close it to stop them."""

    def __init__(self, task: str, num_envs: int = 1, render_mode: str | None = None, workers: int = 1,
                 **kwargs: Any) -> None:
        check_render_mode(render_mode)
        self.flights = flight_batch(task, num_envs, kwargs, workers)
        self.workers = int(workers)
        self.task = task
        self._render_mode = render_mode
        self._camera = ChaseCamera() if render_mode == "rgb_array" else None
        self._rngs = [seeding.np_random(None)[0] for _ in range(self.flights.num_envs)]
        self._actions: np.ndarray | None = None
        super().__init__(self.flights.num_envs, self.flights.observation_space, self.flights.action_space)

    def reset(self) -> np.ndarray:
        for i, s in enumerate(self._seeds):
            if s is not None:
                self._rngs[i] = seeding.np_random(int(s))[0]
        self._reset_seeds()
        out = self.flights.advance(None, np.ones(self.num_envs, dtype=bool), self._rngs)
        self.reset_infos = out.infos
        return out.obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)

    def step_wait(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict[str, Any]]]:
        if self._actions is None:
            raise RuntimeError("TioSB3VecEnv.step_wait called without step_async")
        actions = self._actions.reshape(self.num_envs, -1)
        self._actions = None
        out = self.flights.advance(actions, np.zeros(self.num_envs, dtype=bool), self._rngs)
        dones = out.terminated | out.truncated
        obs, infos = out.obs, out.infos
        if dones.any():
            for i in np.flatnonzero(dones):
                infos[i]["terminal_observation"] = obs[i].copy()
                infos[i]["TimeLimit.truncated"] = bool(out.truncated[i] and not out.terminated[i])
            again = self.flights.advance(None, dones, self._rngs, active=dones)
            obs = np.where(dones[:, None], again.obs, obs)
            for i in np.flatnonzero(dones):
                self.reset_infos[i] = again.infos[i]
        return obs, out.reward.astype(np.float32), dones, infos

    def close(self) -> None:
        self.flights.close()

    def __enter__(self) -> "TioSB3VecEnv":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def get_images(self) -> Sequence[np.ndarray | None]:
        if self._camera is None:
            return [None] * self.num_envs
        return list(render_all(self.flights, self._camera))

    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        value = self._render_mode if attr_name == "render_mode" else getattr(self.flights, attr_name)
        return [value for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        raise AttributeError(f"TioSB3VecEnv: attributes of the batched flights cannot be set ({attr_name!r})")

    def env_method(self, method_name: str, *method_args: Any, indices: Any = None, **method_kwargs: Any) -> list[Any]:
        raise AttributeError(f"TioSB3VecEnv has no per-env methods ({method_name!r}); the envs share one batch")

    def env_is_wrapped(self, wrapper_class: type, indices: Any = None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]
