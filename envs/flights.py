"""A batch of simulated flights stepped together: the shared core of the single and the vector envs.

Each of the B slots holds a Simulation (its own pybullet client), an onboard loop, a degradation
applier and a task; one state source serves all slots, so the estimator runs one batched step per
frame. A single env is a batch of one, so a vector env of N gives each slot exactly what N single
envs give (up to the batched model's float rounding).

Per `advance`: every slot flagged for reset starts a new flight (frame 0), every other active slot
applies its action and flies one ToF frame (40 physics steps); the frames are degraded; the state
source takes them all in one update; then each slot's observation, reward and termination are formed
(rewards and termination from the truth).

A batch may fly several scenes (`scene` a sequence of names: slot i flies scene[i % len(scene)], for training
one policy across rooms); its observation space is then the union of the scenes' bounds, while each slot's
observation is clipped to its own scene's bounds, so slot i still observes exactly what a single env of its
scene observes.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np
from gymnasium import spaces

from envs.attitude import AttitudeConfig
from envs.degradation import Degradation, DegradationApplier, parse_degradation
from envs.controller import ControllerConfig
from envs.onboard import ACTION_DIM, ActionConfig, OnboardLoop, VelocityFilterConfig, check_actions
from envs.scenes import SCENE_NAMES
from envs.realism import DEFAULT_REALISM
from envs.realism import sim_config as realism_config
from envs.simulation import Frame, SimConfig, Simulation
from envs.state_source import (DEFAULT_ESTIMATOR_ROTATION, DEFAULT_ESTIMATOR_RUNTIME, ESTIMATOR_ROTATIONS,
                                ESTIMATOR_RUNTIMES, FrameBatch, make_state_source, StateEstimate,
                                STATE_SOURCES)
from envs.tasks import FLIGHT_BAND_M, check_band, make_task
from envs.observation_kernel import observation_rows
from envs.tof import STATUS_NEW, STATUS_VALID

# The onboard velocity filter each state source flies with unless FlightConfig.velocity_filter names one.
# Ground truth (a motion-capture lab) gives the exact velocity: the loop holds it over the frame, as before
# the filter existed, so the ceiling's figures are unchanged. The estimators' velocities are noisy and short
# (envs.onboard module docstring): the IMU-propagated filter with its default gains.
SOURCE_VELOCITY_FILTERS = {
    "ground_truth": VelocityFilterConfig(imu_propagation=False),
    "imu_only": VelocityFilterConfig(),
    "estimator": VelocityFilterConfig(),
}

TOF_DIM = 6 * 8 * 8
# The status codes of a range the ToF observation keeps (a verified and a newly acquired return; others read 0).
_VALID_CODES = np.array([STATUS_VALID, STATUS_NEW], dtype=np.int64)


@dataclass(frozen=True)
class FlightConfig:
    """Episode settings shared by the tasks (units per field)."""

    start_margin_m: float = 0.5  # m, clearance of the start point from every surface
    start_z_range_m: tuple[float, float] = FLIGHT_BAND_M  # m, heights the start point is drawn in
    diverge_m: float = 1.0  # m, true estimate error |p_est - p_true| that ends an episode
    failure_penalty: float = 10.0  # reward subtracted on a crash, leaving the room or a diverged estimate
    max_obs_speed_mps: float = 5.0  # m/s, estimated velocities are clipped to this in the observation
    velocity_tau_s: float = 0.0  # s, low-pass on the estimator's frame-difference velocity (0 = none)
    # auto | numba | onnx | torchscript | torch: where the estimator's model step runs (estimator.streaming); auto
    # by default, the fastest that computes the model (envs.state_source.DEFAULT_ESTIMATOR_RUNTIME). torch: eager
    # PyTorch, for a float64 model or one on a GPU
    estimator_runtime: str = DEFAULT_ESTIMATOR_RUNTIME
    # model | gyro: where the estimator's attitude increment comes from (estimator.streaming; gyro by default,
    # envs.state_source)
    estimator_rotation: str = DEFAULT_ESTIMATOR_ROTATION
    action: ActionConfig = field(default_factory=ActionConfig)
    # The onboard cascade's gains and limits (envs.controller). Its max_tilt_deg bounds how hard the inner
    # loop banks: lower it to keep a closed loop inside the envelope the estimator was trained on (the
    # model card's flight envelope; `tio-gym fly` reports each episode's maximum tilt).
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    # The onboard loop's velocity filter (envs.onboard): None takes the state source's own (SOURCE_VELOCITY_FILTERS).
    velocity_filter: VelocityFilterConfig | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "start_z_range_m", check_band("FlightConfig.start_z_range_m", self.start_z_range_m))
        for name in ("start_margin_m", "diverge_m", "max_obs_speed_mps"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0.0):
                raise ValueError(f"FlightConfig.{name}={v!r}: expected a finite value > 0")
        for name in ("failure_penalty", "velocity_tau_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0.0):
                raise ValueError(f"FlightConfig.{name}={v!r}: expected a finite value >= 0")
        if not isinstance(self.action, ActionConfig) or not isinstance(self.controller, ControllerConfig):
            raise ValueError("FlightConfig.action and .controller must be ActionConfig and ControllerConfig instances")
        if self.velocity_filter is not None and not isinstance(self.velocity_filter, VelocityFilterConfig):
            raise ValueError("FlightConfig.velocity_filter must be a VelocityFilterConfig instance or None")
        if self.estimator_rotation not in ESTIMATOR_ROTATIONS:
            raise ValueError(f"FlightConfig.estimator_rotation={self.estimator_rotation!r}: expected one of "
                             f"{', '.join(ESTIMATOR_ROTATIONS)}")
        if self.estimator_runtime not in ESTIMATOR_RUNTIMES:
            raise ValueError(f"FlightConfig.estimator_runtime={self.estimator_runtime!r}: expected one of "
                             f"{', '.join(ESTIMATOR_RUNTIMES)}")


@dataclass
class StepBatch:
    """What one advance returns, per slot."""

    obs: np.ndarray  # (B, obs_dim) float32
    reward: np.ndarray  # (B,) float64
    terminated: np.ndarray  # (B,) bool
    truncated: np.ndarray  # (B,) bool
    infos: list[dict[str, Any]]


def scene_names(scene: str | Sequence[str]) -> tuple[str, ...]:
    """The scene names of a batch's `scene` argument (one name or a non-empty sequence of distinct names);
    ValueError naming an unknown one."""
    names = (scene,) if isinstance(scene, str) else tuple(scene) if isinstance(scene, (list, tuple)) else None
    if not names:
        raise ValueError(f"scene={scene!r}: expected a scene name or a non-empty list of them")
    for name in names:
        if name not in SCENE_NAMES:
            raise ValueError(f"unknown scene {name!r}; expected one of {', '.join(SCENE_NAMES)}")
    if len(set(names)) != len(names):
        raise ValueError(f"scene={list(names)}: a scene is named twice")
    return names


class FlightBatch:
    """B flights of one task (module docstring). Arguments as the envs' (envs.tio_env); `scene` may also be a
    sequence of scene names, at most num_envs of them, flown round-robin over the slots."""

    def __init__(self, num_envs: int, task: str, scene: str | Sequence[str] = "empty_room",
                 state_source: str = "estimator",
                 degradation: str | Degradation | None = "", action_mode: str = "velocity", tof_obs: bool = False,
                 max_episode_steps: int | float = 300, model: Any = None, scene_seed: int = 0,
                 scene_params: dict | None = None, task_params: dict | None = None,
                 flight_config: FlightConfig | None = None, sim_config: SimConfig | None = None,
                 realism: str | None = None) -> None:
        scenes = scene_names(scene)
        if len(scenes) > num_envs:
            raise ValueError(f"{len(scenes)} scenes {list(scenes)} for {num_envs} env(s): each scene needs a slot")
        if state_source not in STATE_SOURCES:
            raise ValueError(f"unknown state_source {state_source!r}; expected one of {', '.join(STATE_SOURCES)}")
        if not isinstance(tof_obs, bool):
            raise ValueError(f"tof_obs={tof_obs!r}: expected True or False")
        unlimited = isinstance(max_episode_steps, float) and max_episode_steps == math.inf
        if not unlimited and (isinstance(max_episode_steps, bool) or not isinstance(max_episode_steps, (int, np.integer))
                              or max_episode_steps < 1):
            raise ValueError(f"max_episode_steps={max_episode_steps!r}: expected an integer >= 1 or math.inf")
        if model is not None and state_source != "estimator":
            raise ValueError(f"model= is used only by state_source='estimator', not {state_source!r}")
        self.num_envs = num_envs
        self.state_source_name = state_source
        self.degradation = parse_degradation(degradation)
        self.config = flight_config if flight_config is not None else FlightConfig()
        self.velocity_filter = self.config.velocity_filter or SOURCE_VELOCITY_FILTERS[state_source]
        self.tof_obs = tof_obs
        # frames before truncation; math.inf never truncates (a wrapper owns the episode length)
        self.max_episode_steps = math.inf if unlimited else int(max_episode_steps)
        if realism is not None and sim_config is not None:
            raise ValueError(f"realism={realism!r} and sim_config= both given: a realism preset is a whole "
                             "SimConfig (envs.realism.sim_config(realism, base) combines them)")
        base = sim_config if sim_config is not None else realism_config(realism or DEFAULT_REALISM)
        self.sim_config = dataclasses.replace(base, imu=self.degradation.imu_config(base.imu))
        self.tasks = [make_task(task, task_params) for _ in range(num_envs)]
        self.sims: list[Simulation] = []
        try:
            for i in range(num_envs):
                sim = Simulation(scenes[i % len(scenes)], scene_seed, self.sim_config, scene_params)
                self.sims.append(sim)
                self.degradation.apply_to_scene(sim.scene)
            # The attitude filter calibrates over the simulation's still start-up period.
            attitude = AttitudeConfig(bias_calibration_s=self.sim_config.rest_s)
            self.loops = [OnboardLoop(self.sim_config.quad, action_mode, self.config.action, self.config.controller,
                                      attitude=attitude, imu_rate_hz=self.sim_config.imu.rate_hz,
                                      velocity_filter=self.velocity_filter) for _ in range(num_envs)]
            tof = self.sim_config.tof
            self.appliers = [DegradationApplier(self.degradation, tof.min_mm, tof.max_mm) for _ in range(num_envs)]
            self.source = make_state_source(state_source, num_envs, model=model,
                                            velocity_tau_s=self.config.velocity_tau_s,
                                            runtime=self.config.estimator_runtime,
                                            rotation=self.config.estimator_rotation)
        except Exception:
            self.close()
            raise
        self.scene = self.sims[0].scene  # slot 0's: the scene of a single-scene batch
        # When true, each flight started from here on records its raw IMU stream and the truth at the IMU
        # times into its simulation's log (Simulation.log): flights recorded as data (tio_gym.collect).
        self.record = False
        self.steps = np.zeros(num_envs, dtype=np.int64)
        self.frames: list[Frame | None] = [None] * num_envs
        self.true_path: list[list[np.ndarray]] = [[] for _ in range(num_envs)]
        self.est_path: list[list[np.ndarray]] = [[] for _ in range(num_envs)]
        self.observation_space = self._observation_space()
        self.action_space = spaces.Box(-1.0, 1.0, shape=(ACTION_DIM,), dtype=np.float32)

    # -- spaces ----------------------------------------------------------------------------------
    def _observation_space(self) -> spaces.Box:
        """The union of the slots' observation bounds; each slot's own bounds are kept in _lo, _hi (B, obs_dim)."""
        bounds = [self._scene_bounds(sim.scene) for sim in self.sims]
        self._lo = np.stack([b[0] for b in bounds])
        self._hi = np.stack([b[1] for b in bounds])
        self._bounds_lo = np.stack([sim.scene.bounds_lo for sim in self.sims])  # (B, 3) m, each slot's room
        self._bounds_hi = np.stack([sim.scene.bounds_hi for sim in self.sims])
        return spaces.Box(self._lo.min(axis=0), self._hi.max(axis=0), dtype=np.float32)

    def _scene_bounds(self, s: Any) -> tuple[np.ndarray, np.ndarray]:
        c = self.config
        reach = float(np.linalg.norm(s.size)) + c.diverge_m
        lo = np.concatenate([s.bounds_lo - c.diverge_m, np.full(3, -c.max_obs_speed_mps), -np.ones(4), np.full(3, -reach)])
        hi = np.concatenate([s.bounds_hi + c.diverge_m, np.full(3, c.max_obs_speed_mps), np.ones(4), np.full(3, reach)])
        if self.tof_obs:
            lo = np.concatenate([lo, np.zeros(TOF_DIM)])
            hi = np.concatenate([hi, np.ones(TOF_DIM)])
        return lo.astype(np.float32), hi.astype(np.float32)

    # -- flights ---------------------------------------------------------------------------------
    def _start(self, i: int, rng: np.random.Generator) -> Frame:
        """Start slot i's next flight from rng (its start pose, task and noise seeds)."""
        sim_seed, degradation_seed = (int(x) for x in rng.integers(0, 2**63 - 1, size=2))
        sim = self.sims[i]
        start = sim.scene.sample_free(rng, self.config.start_margin_m, z_range=self.config.start_z_range_m)[0]
        yaw = float(rng.uniform(-math.pi, math.pi))
        self.loops[i].reset(start, yaw, t=-self.sim_config.rest_s)
        frame = sim.reset(start, yaw, self.loops[i], seed=sim_seed, record=self.record, controller_sees_truth=False)
        self.appliers[i].reset(np.random.default_rng(degradation_seed))
        self.tasks[i].reset(rng, sim.scene, frame.truth.pos, frame.truth.pos)
        self.steps[i] = 0
        self.true_path[i], self.est_path[i] = [], []
        return frame

    def advance(self, actions: np.ndarray | None, reset: np.ndarray, rngs: list[np.random.Generator],
                active: np.ndarray | None = None) -> StepBatch:
        """Reset the slots flagged in reset (B,) from rngs[i], step the other active slots with actions (B, 4)
        (rows of reset or inactive slots are ignored); inactive slots (active False) stay untouched."""
        n = self.num_envs
        reset = np.asarray(reset, dtype=bool).reshape(n)
        act = np.ones(n, dtype=bool) if active is None else np.asarray(active, dtype=bool).reshape(n)
        moving = act & ~reset
        checked = check_actions(actions, np.flatnonzero(moving), n)  # all actions checked before any slot moves
        for i in np.flatnonzero(act).tolist():
            if reset[i]:
                frame = self._start(i, rngs[i])
            else:
                self.loops[i].set_action(checked[i])
                frame = self.sims[i].step_frame(self.loops[i])
            frame.range_mm, frame.status = self.appliers[i].apply(frame.range_mm, frame.status)
            self.frames[i] = frame
        self.steps[moving] += 1
        frames = self.frames
        # np.array of a list of same-shape arrays stacks them (their dtype) at a third of np.stack's call cost.
        batch = FrameBatch(range_mm=np.array([f.range_mm for f in frames]), status=np.array([f.status for f in frames]),
                           imu=np.array([f.imu for f in frames]), truth_pos=np.array([f.truth.pos for f in frames]),
                           truth_quat=np.array([f.truth.quat for f in frames]),
                           truth_vel=np.array([f.truth.vel for f in frames]))
        fresh = reset & act
        if fresh.any():
            ids = np.flatnonzero(fresh)
            self.source.reset(batch.truth_pos[ids], batch.truth_quat[ids], batch.truth_vel[ids], env_ids=ids,
                              rest_imu=np.stack([self.sims[i].rest_imu for i in ids]))
        est = self.source.update(batch, fresh, None if active is None else act)
        return self._outcome(batch, est, act, fresh)

    def _outcome(self, batch: FrameBatch, est: StateEstimate, act: np.ndarray, fresh: np.ndarray) -> StepBatch:
        """The active slots' observations, rewards, terminations and infos from their frames (batch) and estimates
        (est). Each slot's scalars are Python floats (IEEE doubles: a slot's bits alone and in any batch), as a
        few slots' numpy calls would cost more than their arithmetic; the observations are one compiled call
        (envs.observation_kernel). A fresh slot (frame 0) gets its observation and the common infos."""
        n = self.num_envs
        act_list, fresh_list = act.tolist(), fresh.tolist()
        ids = [i for i in range(n) if act_list[i]]
        pos, vel, quat = est.pos, est.vel, est.quat
        truth_pos = batch.truth_pos
        true_rows, est_rows = truth_pos.copy(), pos.copy()
        for i in ids:
            self.loops[i].set_state(pos[i], vel[i], quat[i], self.frames[i].t)
            self.true_path[i].append(true_rows[i])
            self.est_path[i].append(est_rows[i])
        d = pos - truth_pos
        # np.linalg.norm of one 3-vector is sqrt(x.dot(x)): the same per row
        err = [math.sqrt(d[i].dot(d[i])) if act_list[i] else 0.0 for i in range(n)]
        crashed = [bool(sim.crashed) for sim in self.sims]
        lo, hi = self._bounds_lo.tolist(), self._bounds_hi.tolist()
        steps, c = self.steps.tolist(), self.config
        reward, terminated, truncated = [0.0] * n, [False] * n, [False] * n
        infos: list[dict[str, Any]] = [{} for _ in range(n)]
        for i in ids:
            info: dict[str, Any] = {"gt_pos": truth_pos[i], "gt_quat": batch.truth_quat[i], "gt_vel": batch.truth_vel[i],
                                    "est_pos": pos[i], "est_quat": quat[i], "est_vel": vel[i],
                                    "est_error_m": err[i], "crashed": crashed[i]}
            if not fresh_list[i]:
                r, done, task_info = self.tasks[i].step(truth_pos[i], pos[i])
                p = truth_pos[i].tolist()
                out = any(p[k] < lo[i][k] or p[k] > hi[i][k] for k in range(3))
                diverged = err[i] > c.diverge_m
                failed = crashed[i] or out or diverged
                reward[i] = float(r) - (c.failure_penalty if failed else 0.0)
                terminated[i] = failed or bool(done)
                truncated[i] = not terminated[i] and steps[i] >= self.max_episode_steps
                info.update(task_info, out_of_bounds=out, diverged=diverged)
            infos[i] = info
        if len(ids) == n:
            obs = self._observe(None, batch, pos, vel, quat)
        else:
            obs = np.zeros((n, self._lo.shape[1]), dtype=np.float32)
            if ids:
                obs[ids] = self._observe(np.array(ids), batch, pos, vel, quat)
        return StepBatch(obs, np.array(reward), np.array(terminated), np.array(truncated), infos)

    def _observe(self, ids: np.ndarray | None, batch: FrameBatch, pos: np.ndarray, vel: np.ndarray,
                 quat: np.ndarray) -> np.ndarray:
        """The observations (len(ids), obs_dim) of slots ids (None: every slot) from the estimates pos, vel, quat
        (B, ...) and the degraded frames of batch, each clipped to its slot's bounds (envs.observation_kernel)."""
        rows = range(self.num_envs) if ids is None else ids.tolist()
        arrays = (pos, vel, quat, self._lo, self._hi, batch.range_mm, batch.status)
        if ids is not None:
            arrays = tuple(a[ids] for a in arrays)
        target = np.array([self.tasks[i].target(pos[i]) for i in rows], dtype=np.float64).reshape(-1, 3)
        p, v, q, lo, hi, range_mm, status = arrays
        obs = np.empty((len(rows), lo.shape[1]), dtype=np.float32)
        observation_rows(p, v, q, target, lo, hi, range_mm, status, _VALID_CODES, float(self.sim_config.tof.max_mm),
                         obs)
        return obs

    def close(self) -> None:
        for sim in getattr(self, "sims", []):
            sim.close()
