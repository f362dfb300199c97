"""A waypoint follower that flies the env's observation: the target relative to the estimated pose.

The tio-gym observation (envs.tio_env) already gives the target minus the estimated position in the
estimated heading frame (indices 10-12), which is the frame the actions are expressed in, so the
follower needs no rotation: it commands a velocity towards the target, proportional to the distance
and capped in speed (velocity mode), or a setpoint offset of at most `max_step_m` towards it
(position mode). It reads nothing but the observation; the same object serves Hover, Waypoints and
(without obstacle avoidance) Explore.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from envs.observation_kernel import STATE_DIM
from envs.onboard import ACTION_DIM, ACTION_MODES, ActionConfig

# Observation layout (envs.flights.FlightBatch._observe)
OBS_VEL = slice(3, 6)  # estimated velocity, world [m/s]
OBS_QUAT = slice(6, 10)  # estimated attitude, xyzw
OBS_TARGET = slice(10, 13)  # target minus estimated position, estimated heading frame [m]


@dataclass(frozen=True)
class WaypointFollowerConfig:
    """Gains and limits of the follower (units per field)."""

    gain_per_s: float = 1.5  # 1/s, commanded velocity per metre of target offset (velocity mode)
    # m/s, horizontal speed cap, under the env's 1 m/s action limit: inside the estimator's training flights
    # (the model card's envelope: true speed 0.32 m/s median, 0.70 m/s 99th percentile).
    max_speed_xy_mps: float = 0.5
    max_speed_z_mps: float = 0.4  # m/s, vertical speed cap; under the env's 0.5 m/s action limit
    max_step_m: float = 0.5  # m, position mode: largest setpoint offset per frame (the inner loop's leash)
    face_target: bool = False  # turn the heading towards the target (yaw rate = yaw_gain * bearing)
    yaw_gain_per_s: float = 1.0  # 1/s, yaw rate per radian of target bearing when face_target
    face_min_dist_m: float = 0.3  # m, no turning within this horizontal distance (the bearing is ill-defined)

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "face_target":
                if not isinstance(v, bool):
                    raise ValueError(f"WaypointFollowerConfig.face_target={v!r}: expected True or False")
                continue
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0.0):
                raise ValueError(f"WaypointFollowerConfig.{f.name}={v!r}: expected a finite value > 0")


def as_batch(obs: Any, min_dim: int) -> tuple[np.ndarray, bool]:
    """(obs as float64 (N, D), whether it was a single (D,) observation); ValueError for a bad shape or NaN."""
    o = np.asarray(obs, dtype=np.float64)
    single = o.ndim == 1
    o = o[None] if single else o
    if o.ndim != 2 or o.shape[1] < min_dim:
        raise ValueError(f"observation must have shape (D,) or (N, D) with D >= {min_dim}, got {np.shape(obs)}")
    if not np.all(np.isfinite(o)):
        raise ValueError("observation has non-finite values")
    return o, single


def flights_of(env: Any) -> Any:
    """The envs.flights.FlightBatch behind a tio-gym env, vector env or SB3 VecEnv (through wrappers)."""
    for candidate in (env, getattr(env, "unwrapped", None)):
        flights = getattr(candidate, "flights", None)
        if flights is not None:
            return flights
    raise ValueError(f"{type(env).__name__} is not a tio-gym env (no FlightBatch); expected one made from "
                     f"tio_gym/Hover-v0, Waypoints-v0 or Explore-v0")


class WaypointFollower:
    """Proportional flight to the observed target, in the env's velocity or position action mode.

    Args:
        config: gains and limits (WaypointFollowerConfig()).
        action_mode: the env's `action_mode`, 'velocity' (default) or 'position'.
        action_config: the env's action scaling (envs.onboard.ActionConfig()); `from_env` reads both.
    """

    def __init__(self, config: WaypointFollowerConfig | None = None, action_mode: str = "velocity",
                 action_config: ActionConfig | None = None) -> None:
        if action_mode not in ACTION_MODES:
            raise ValueError(f"unknown action_mode {action_mode!r}; expected one of {', '.join(ACTION_MODES)}")
        self.config = config if config is not None else WaypointFollowerConfig()
        self.action_mode = action_mode
        self.action_config = action_config if action_config is not None else ActionConfig()

    @classmethod
    def from_env(cls, env: Any, config: WaypointFollowerConfig | None = None) -> "WaypointFollower":
        """A follower matched to a tio-gym env's action mode and action scaling."""
        flights = flights_of(env)
        return cls(config, flights.loops[0].action_mode, flights.config.action)

    def reset(self) -> None:
        """No internal state: present for the policies' common interface."""

    def predict(self, obs: Any, state: Any = None, episode_start: Any = None,
                deterministic: bool = True) -> tuple[np.ndarray, None]:
        """Actions (N, 4) float32 in [-1, 1] for observations (N, D) (or (4,) for one (D,)), as SB3's predict."""
        o, single = as_batch(obs, STATE_DIM)
        a = self._act(o[:, OBS_TARGET])
        a = np.clip(a, -1.0, 1.0).astype(np.float32)
        return (a[0] if single else a), None

    def _act(self, rel: np.ndarray) -> np.ndarray:
        c, ac = self.config, self.action_config
        out = np.zeros((len(rel), ACTION_DIM))
        dist_xy = np.linalg.norm(rel[:, :2], axis=1)
        if self.action_mode == "velocity":
            v_xy = c.gain_per_s * rel[:, :2]
            speed = c.gain_per_s * dist_xy
            cap = min(c.max_speed_xy_mps, ac.max_speed_xy_mps)
            v_xy *= np.where(speed > cap, cap / np.maximum(speed, 1e-12), 1.0)[:, None]
            v_z = np.clip(c.gain_per_s * rel[:, 2], -c.max_speed_z_mps, c.max_speed_z_mps)
            out[:, :2] = v_xy / ac.max_speed_xy_mps
            out[:, 2] = v_z / ac.max_speed_z_mps
        else:
            step = min(c.max_step_m, ac.pos_step_m)
            norm = np.linalg.norm(rel, axis=1)
            offset = rel * np.where(norm > step, step / np.maximum(norm, 1e-12), 1.0)[:, None]
            out[:, :3] = offset / ac.pos_step_m
        if c.face_target:
            bearing = np.where(dist_xy > c.face_min_dist_m, np.arctan2(rel[:, 1], rel[:, 0]), 0.0)  # rad, left +
            if self.action_mode == "velocity":
                out[:, 3] = c.yaw_gain_per_s * bearing / ac.max_yaw_rate_rad_s
            else:
                out[:, 3] = bearing / ac.yaw_step_rad
        return out
