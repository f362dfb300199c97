"""Registration of the tio-gym envs with Gymnasium (called on `import tio_gym`).

Only gymnasium is imported here; the envs themselves (pybullet, torch) load on the first make.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym

# id -> (single env, batched vector env) entry points
ENV_IDS = {
    "tio_gym/Hover-v0": ("envs.tio_env:HoverEnv", "envs.vector:HoverVectorEnv"),
    "tio_gym/Waypoints-v0": ("envs.tio_env:WaypointsEnv", "envs.vector:WaypointsVectorEnv"),
    "tio_gym/Explore-v0": ("envs.tio_env:ExploreEnv", "envs.vector:ExploreVectorEnv"),
}


def register_envs() -> None:
    """Register every id of ENV_IDS (idempotent). Episode length is the env's own `max_episode_steps`
    kwarg (no extra TimeLimit); `gymnasium.make_vec(id, num_envs=N)` gives the batched envs.vector env."""
    for env_id, (entry, vector_entry) in ENV_IDS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=entry, vector_entry_point=vector_entry)


def make(env_id: str, **kwargs: Any) -> gym.Env:
    """gymnasium.make for the tio-gym ids only, with ValueError naming the known ids for any other."""
    if env_id not in ENV_IDS:
        raise ValueError(f"unknown env id {env_id!r}; expected one of {', '.join(ENV_IDS)}")
    register_envs()
    return gym.make(env_id, **kwargs)
