"""Gymnasium envs of a Crazyflie with six 8x8 ToF arrays flying on its estimated state (docs/design.md section 8).

`TioEnv` holds what the three tasks share (a FlightBatch of one); `HoverEnv`, `WaypointsEnv` and
`ExploreEnv` are the registered ids `tio_gym/Hover-v0`, `tio_gym/Waypoints-v0`, `tio_gym/Explore-v0`.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from envs.flights import FlightBatch, FlightConfig
from envs.registration import MAX_EPISODE_STEPS
from envs.render import ChaseCamera
from envs.simulation import SimConfig

ENV_KWARGS = ("scene", "state_source", "degradation", "render_mode", "action_mode", "tof_obs",
              "max_episode_steps", "model", "scene_seed", "scene_params", "task_params", "flight_config",
              "sim_config", "realism")

_ARGUMENTS = """
    ## Arguments

    - `scene`: `empty_room` (default), `corridor`, `office`, `pantry`, `meeting_room`, `random`. The vector
      envs also take a list of names, flown round-robin (env i flies scene[i % len(scene)]; the
      observation bounds are then the union of the scenes').
    - `state_source`: `estimator` (default: the streaming TIO-Former on the drone's ToF and IMU; its
      translation on the at-rest calibrated gyro's attitude unless `flight_config.estimator_rotation` is
      `"model"`, the paper's integration; its model step in ONNX Runtime where the `onnx` extra is installed,
      the graph exported on the first make of a model and loaded from a disk cache after that, unless
      `flight_config.estimator_runtime` names `"torch"` or `"torchscript"`), `ground_truth` (the true state at the frame time, the ceiling)
      or `imu_only` (strapdown dead reckoning, the floor).
    - `degradation`: a docs/design.md section 8 string, e.g. `"view_loss=2:random,pixel_loss=0.3:patch"`
      (envs.degradation); `""` (default) degrades nothing.
    - `render_mode`: `None` or `"rgb_array"` (chase view with the true path in green and the estimated
      one in red, 320x240).
    - `action_mode`: `velocity` (default) or `position` (see Action Space).
    - `tof_obs`: append the six degraded ToF grids to the observation (default False).
    - `max_episode_steps`: frames per episode before truncation (default per task, below); `math.inf` never
      truncates, leaving the episode length to a wrapper. `gymnasium.make(id, max_episode_steps=N)` builds
      the env so, under a TimeLimit of N frames (the task's default when N is not given).
    - `model`: a TIOFormer to use instead of the shipped checkpoint (`estimator` only).
    - `scene_seed` (0), `scene_params`: the scene's layout seed and builder parameters.
    - `task_params`: the task's config fields (envs.tasks), `flight_config`: envs.flights.FlightConfig,
      `sim_config`: envs.simulation.SimConfig.
    - `realism`: the sensing realism, `"flight"` (default, the drone as it flies) or `"datasheet"`, optionally
      with an error scale (`"flight:0.5"`; envs.realism); not with `sim_config`, a whole configuration already.

    Seed with `reset(seed=...)`: it seeds the start pose, the task, the sensor noise and the degradations.
"""

_COMMON_SPACES = """
    ## Action Space

    `Box(-1, 1, (4,), float32)`. In `velocity` mode: (vx, vy, vz, yaw rate) in the heading frame of the
    estimated pose (x forward, y left, z up, level), scaled by 1.0, 1.0, 0.5 m/s and 1.0 rad/s. In
    `position` mode: a setpoint offset (dx, dy, dz) from the estimated position in that frame, scaled by
    1.0 m, and a heading offset scaled by pi/4 rad. The onboard inner loop (Mahony attitude filter on
    the IMU, cascaded PID) tracks it at 200 Hz from the IMU and the state source only. NaN or
    out-of-range actions raise ValueError.

    ## Observation Space

    `Box(float32)` of 13 numbers, or 13 + 384 with `tof_obs`, each clipped to its bound:

    | index | observation | unit | bounds |
    | --- | --- | --- | --- |
    | 0-2 | estimated position in the world | m | room interior +- 1 m |
    | 3-5 | estimated velocity in the world | m/s | +-5 |
    | 6-9 | estimated attitude quaternion (x, y, z, w), w >= 0 | - | +-1 |
    | 10-12 | target minus estimated position, in the estimated heading frame | m | +-(room diagonal + 1 m) |
    | 13-396 | ToF depth / 4 m per view, row, column (0: no valid return) | - | 0..1 |

    `info` carries `gt_pos`, `gt_quat`, `gt_vel`, `est_pos`, `est_quat`, `est_vel`, `est_error_m`,
    `crashed` and, after a step, `out_of_bounds`, `diverged` and the task's figures.
"""

_EPISODE_END = """
    ## Episode End

    Terminated on a crash (any contact with the scene), when the true position leaves the room, when
    the estimate is more than 1 m from the truth (`diverged`){extra}; truncated after
    `max_episode_steps` frames (default {steps}, {seconds:.0f} s), by the env itself when built directly and by
    Gymnasium's TimeLimit when built with `gymnasium.make`.
"""


def _episode_end(env_id: str, extra: str = "") -> str:
    steps = MAX_EPISODE_STEPS[env_id]
    return _EPISODE_END.format(extra=extra, steps=steps, seconds=steps / SimConfig.tof_hz)

_STARTING_STATE = """
    ## Starting State

    At rest, at a uniformly drawn free point at least 0.5 m from every surface, heading uniform in
    [-pi, pi); the state source starts from that known pose.{extra}
"""


class TioEnv(gym.Env):
    """Base of the tio-gym envs (see the subclasses). One step is one ToF frame, 1/15 s (40 physics steps)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 15}
    task = ""
    default_max_episode_steps: int  # frames, each task's MAX_EPISODE_STEPS (envs.registration)

    def __init__(self, scene: str = "empty_room", state_source: str = "estimator", degradation: str = "",
                 render_mode: str | None = None, action_mode: str = "velocity", tof_obs: bool = False,
                 max_episode_steps: int | float | None = None, model: Any = None, scene_seed: int = 0,
                 scene_params: dict | None = None, task_params: dict | None = None,
                 flight_config: FlightConfig | None = None, sim_config: Any = None, realism: str | None = None,
                 **unknown: Any) -> None:
        if unknown:
            raise ValueError(f"{type(self).__name__}: unknown keyword argument(s) {sorted(unknown)}; "
                             f"allowed: {', '.join(ENV_KWARGS)}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode={render_mode!r}: expected None or one of {self.metadata['render_modes']}")
        self.render_mode = render_mode
        steps = self.default_max_episode_steps if max_episode_steps is None else max_episode_steps
        self.flights = FlightBatch(1, self.task, scene=scene, state_source=state_source, degradation=degradation,
                                   action_mode=action_mode, tof_obs=tof_obs, max_episode_steps=steps, model=model,
                                   scene_seed=scene_seed, scene_params=scene_params, task_params=task_params,
                                   flight_config=flight_config, sim_config=sim_config, realism=realism)
        self.observation_space = self.flights.observation_space
        self.action_space = self.flights.action_space
        self._camera = ChaseCamera() if render_mode == "rgb_array" else None
        self._needs_reset = True

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        out = self.flights.advance(None, np.ones(1, dtype=bool), [self.np_random])
        self._needs_reset = False
        return out.obs[0], out.infos[0]

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        if self._needs_reset:
            raise RuntimeError(f"{type(self).__name__}.step called before reset() or after the episode ended")
        out = self.flights.advance(np.asarray(action)[None], np.zeros(1, dtype=bool), [self.np_random])
        terminated, truncated = bool(out.terminated[0]), bool(out.truncated[0])
        self._needs_reset = terminated or truncated
        return out.obs[0], float(out.reward[0]), terminated, truncated, out.infos[0]

    def render(self) -> np.ndarray | None:
        if self._camera is None:
            return None
        f = self.flights
        frame = f.frames[0]
        if frame is None:
            raise RuntimeError(f"{type(self).__name__}.render called before reset()")
        sim = f.sims[0]
        return self._camera.render(sim.client, sim.scene, frame.truth.pos, frame.truth.quat,
                                   np.array(f.true_path[0]), np.array(f.est_path[0]))

    def close(self) -> None:
        self.flights.close()
        super().close()


class HoverEnv(TioEnv):
    __doc__ = """Hold a setpoint: `tio_gym/Hover-v0`.

    ## Description

    A Crazyflie 2.1 with six 8x8 ToF arrays and an IMU must fly to and hold a target point within
    1 m of its start, seeing only its estimated state (the TIO-Former estimate by default).
""" + _COMMON_SPACES + """
    ## Rewards

    Per step max(0, 1 - |p_true - target| / 1 m); minus 10 on a crash, leaving the room or a diverged
    estimate. `info["target_error_m"]` is the true error, `info["is_success"]` whether it is under 0.25 m.
""" + _STARTING_STATE.format(extra=" The target is a free point (0.4 m clearance) within 1 m, reachable "
                             "in a straight line.") + _episode_end("tio_gym/Hover-v0") + _ARGUMENTS
    task = "hover"
    default_max_episode_steps = MAX_EPISODE_STEPS["tio_gym/Hover-v0"]


class WaypointsEnv(TioEnv):
    __doc__ = """Fly a sequence of waypoints through the scene: `tio_gym/Waypoints-v0`.

    ## Description

    The drone must pass four free-space waypoints in order, each 1.0-2.5 m from the previous one and
    joined to it by a straight free leg (0.4 m clearance). A waypoint is reached when the TRUE
    position is within 0.25 m of it; the observation gives the current waypoint relative to the
    ESTIMATED pose, so estimate drift costs reaches.
""" + _COMMON_SPACES + """
    ## Rewards

    Per step the true distance gained towards the current waypoint [m], +10 for each waypoint reached;
    minus 10 on a crash, leaving the room or a diverged estimate. `info["waypoint_index"]` counts the
    waypoints reached, `info["is_success"]` is True once all are.
""" + _STARTING_STATE.format(extra="") + _episode_end(
        "tio_gym/Waypoints-v0", ", or when the last waypoint is reached (success)") + _ARGUMENTS
    task = "waypoints"
    default_max_episode_steps = MAX_EPISODE_STEPS["tio_gym/Waypoints-v0"]


class ExploreEnv(TioEnv):
    __doc__ = """Cover as much free space as possible without crashing: `tio_gym/Explore-v0`.

    ## Description

    The room's free space is cut into 0.5 m voxels (those whose centre is 0.15 m clear of every
    surface). The drone is rewarded for each voxel its TRUE position enters for the first time. The
    observation's target is the nearest voxel not yet visited according to the drone's own map (the
    voxels its ESTIMATED position has entered). Use `tof_obs=True` to see the obstacles.
""" + _COMMON_SPACES + """
    ## Rewards

    +1 per newly visited voxel (true position); minus 10 on a crash, leaving the room or a diverged
    estimate. `info["coverage"]` is the visited fraction of the free voxels, `info["plan_coverage"]` that of
    the floor plan (the 0.5 m cells with a free voxel above them, visited at any height).
""" + _STARTING_STATE.format(extra="") + _episode_end("tio_gym/Explore-v0") + _ARGUMENTS
    task = "explore"
    default_max_episode_steps = MAX_EPISODE_STEPS["tio_gym/Explore-v0"]
