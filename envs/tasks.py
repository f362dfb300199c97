"""The three tasks (Hover, Waypoints, Explore): targets, rewards and success, from the truth.

Rewards and success use the true state; the observation's target is given relative to the estimated
pose (`target(est_pos)`), which is all a policy can know.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from envs.scene import Scene

TASK_NAMES = ("hover", "waypoints", "explore")
REACH_RADIUS_M = 0.25  # m, a target counts as reached within this true distance (issue 4)
# m, heights of the starts, targets and waypoints: the band of the collector's random flights
# (policies.random_flights.RandomFlightConfig.z_range), so that the envs fly where the estimator was trained (its
# training flights lie between 0.56 and 1.95 m, 1st to 99th percentile). A room's full height would
# put half the targets of a 2.6-3 m room above that, where the views see other things (the ceiling within
# reach, the floor's far zones lost).
FLIGHT_BAND_M = (0.5, 2.0)


def check_band(owner: str, band: object) -> tuple[float, float]:
    """band as (z_min, z_max) floats [m]; ValueError unless 0 <= z_min < z_max, both finite."""
    ok = isinstance(band, (tuple, list)) and len(band) == 2 and all(
        isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in band)
    if not ok or not 0.0 <= band[0] < band[1]:
        raise ValueError(f"{owner}={band!r}: expected (z_min, z_max) in m with 0 <= z_min < z_max")
    return float(band[0]), float(band[1])


def _positive(obj: object) -> None:
    for f in fields(obj):
        v = getattr(obj, f.name)
        if f.name == "z_range_m":
            object.__setattr__(obj, f.name, check_band(f"{type(obj).__name__}.z_range_m", v))
            continue
        if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ValueError(f"{type(obj).__name__}.{f.name}={v!r}: expected a finite value > 0")


@dataclass(frozen=True)
class HoverConfig:
    """Hold a setpoint near the start."""

    target_radius_m: float = 1.0  # m, the target is a free point at most this far from the start
    error_scale_m: float = 1.0  # m, reward per step is max(0, 1 - |true error| / error_scale_m)
    margin_m: float = 0.4  # m, clearance of the target from every surface
    z_range_m: tuple[float, float] = FLIGHT_BAND_M  # m, heights the target is drawn in

    def __post_init__(self) -> None:
        _positive(self)


@dataclass(frozen=True)
class WaypointsConfig:
    """Fly a chain of free-space waypoints in order."""

    count: int = 4  # waypoints per episode
    min_leg_m: float = 1.0  # m, shortest distance between consecutive waypoints
    max_leg_m: float = 2.5  # m, longest
    margin_m: float = 0.4  # m, clearance of every waypoint and of each straight leg from every surface
    z_range_m: tuple[float, float] = FLIGHT_BAND_M  # m, heights the waypoints are drawn in
    reach_bonus: float = 10.0  # reward when a waypoint is reached
    progress_gain: float = 1.0  # reward per metre of true distance gained towards the current waypoint

    def __post_init__(self) -> None:
        _positive(self)
        if self.min_leg_m > self.max_leg_m:
            raise ValueError(f"WaypointsConfig.min_leg_m={self.min_leg_m} must be <= max_leg_m={self.max_leg_m}")


@dataclass(frozen=True)
class ExploreConfig:
    """Visit as many free-space voxels as possible."""

    voxel_m: float = 0.5  # m, voxel edge
    margin_m: float = 0.15  # m, a voxel counts as free space when its centre is this far from every surface
    visit_reward: float = 1.0  # reward per newly visited voxel (true position)

    def __post_init__(self) -> None:
        _positive(self)


class Task:
    """One env's task state. `target_world` (3,) is the point the observation points at."""

    name = ""

    def reset(self, rng: np.random.Generator, scene: Scene, start: np.ndarray, est_start: np.ndarray) -> None:
        raise NotImplementedError

    def target(self, est_pos: np.ndarray) -> np.ndarray:
        """The world point (3,) [m] the observation gives relative to the estimated pose."""
        raise NotImplementedError

    def step(self, true_pos: np.ndarray, est_pos: np.ndarray) -> tuple[float, bool, dict]:
        """(reward, task done, info) after one frame at the true position (3,) [m]."""
        raise NotImplementedError


class HoverTask(Task):
    name = "hover"

    def __init__(self, config: HoverConfig | None = None) -> None:
        self.config = config if config is not None else HoverConfig()

    def reset(self, rng: np.random.Generator, scene: Scene, start: np.ndarray, est_start: np.ndarray) -> None:
        c = self.config
        cand = start + rng.uniform(-c.target_radius_m, c.target_radius_m, size=(256, 3))
        in_band = (cand[:, 2] >= c.z_range_m[0]) & (cand[:, 2] <= c.z_range_m[1])
        ok = scene.is_free(cand, c.margin_m) & in_band & (np.linalg.norm(cand - start, axis=1) <= c.target_radius_m)
        reachable = (i for i in np.flatnonzero(ok) if scene.segment_free(start, cand[i], c.margin_m))
        i = next(reachable, None)
        self.goal = np.array(start, dtype=np.float64) if i is None else cand[i]

    def target(self, est_pos: np.ndarray) -> np.ndarray:
        return self.goal

    def step(self, true_pos: np.ndarray, est_pos: np.ndarray) -> tuple[float, bool, dict]:
        err = float(np.linalg.norm(true_pos - self.goal))
        reward = max(0.0, 1.0 - err / self.config.error_scale_m)
        return reward, False, {"target_error_m": err, "is_success": err < REACH_RADIUS_M}


class WaypointsTask(Task):
    name = "waypoints"

    def __init__(self, config: WaypointsConfig | None = None) -> None:
        self.config = config if config is not None else WaypointsConfig()

    def reset(self, rng: np.random.Generator, scene: Scene, start: np.ndarray, est_start: np.ndarray) -> None:
        c = self.config
        points, last = [], np.array(start, dtype=np.float64)
        for _ in range(c.count):
            drawn = []
            for _attempt in range(20):
                cand = scene.sample_free(rng, c.margin_m, n=64, z_range=c.z_range_m)
                d = np.linalg.norm(cand - last, axis=1)
                idx = np.flatnonzero((d >= c.min_leg_m) & (d <= c.max_leg_m))
                idx = [i for i in idx if scene.segment_free(last, cand[i], c.margin_m)]
                if idx:
                    last = cand[idx[0]]
                    break
                drawn.append(cand)
            else:
                last = self._nearest_leg(scene, last, np.concatenate(drawn))
            points.append(last)
        self.waypoints = np.stack(points)
        self.index = 0
        self._dist = float(np.linalg.norm(start - self.waypoints[0]))

    def _nearest_leg(self, scene: Scene, last: np.ndarray, cand: np.ndarray) -> np.ndarray:
        """The drawn free point joined to `last` by a free straight leg whose length is nearest the leg band
        (a start in a corner or behind furniture can have no leg inside it), and at least twice the reach
        radius long; ValueError naming the scene and the point where no drawn point is reachable at all."""
        c = self.config
        d = np.linalg.norm(cand - last, axis=1)
        off_band = np.abs(d - np.clip(d, c.min_leg_m, c.max_leg_m))
        for i in np.argsort(off_band, kind="stable"):
            if d[i] >= 2.0 * REACH_RADIUS_M and scene.segment_free(last, cand[i], c.margin_m):
                return cand[i]
        raise ValueError(f"scene {scene.name!r}: found no free waypoint joined by a free leg to "
                         f"{last.round(2).tolist()} with margin {c.margin_m} m")

    def target(self, est_pos: np.ndarray) -> np.ndarray:
        return self.waypoints[min(self.index, len(self.waypoints) - 1)]

    def step(self, true_pos: np.ndarray, est_pos: np.ndarray) -> tuple[float, bool, dict]:
        c = self.config
        dist = float(np.linalg.norm(true_pos - self.waypoints[self.index]))
        reward = c.progress_gain * (self._dist - dist)
        if dist < REACH_RADIUS_M:
            reward += c.reach_bonus
            self.index += 1
            if self.index < len(self.waypoints):
                dist = float(np.linalg.norm(true_pos - self.waypoints[self.index]))
        self._dist = dist
        done = self.index >= len(self.waypoints)
        return reward, done, {"waypoint_index": self.index, "target_error_m": dist, "is_success": done}


class ExploreTask(Task):
    name = "explore"

    def __init__(self, config: ExploreConfig | None = None) -> None:
        self.config = config if config is not None else ExploreConfig()
        self._scene_name: str | None = None

    def _grid(self, scene: Scene) -> None:
        v = self.config.voxel_m
        self._lo = scene.bounds_lo
        self._shape = np.maximum(np.floor(scene.size / v).astype(int), 1)
        idx = np.stack(np.meshgrid(*[np.arange(n) for n in self._shape], indexing="ij"), -1).reshape(-1, 3)
        centres = self._lo + (idx + 0.5) * v
        free = scene.is_free(centres, self.config.margin_m)
        self.free = free.reshape(tuple(self._shape))
        self.centres = centres.reshape(tuple(self._shape) + (3,))
        self.num_free = int(free.sum())
        self.num_free_columns = int(self.free.any(axis=2).sum())  # floor-plan cells with a free voxel above
        if self.num_free == 0:
            raise ValueError(f"scene {scene.name!r} has no free {v} m voxel with margin {self.config.margin_m} m")

    def _voxel(self, pos: np.ndarray) -> tuple[int, int, int] | None:
        ijk = np.floor((pos - self._lo) / self.config.voxel_m).astype(int)
        if np.any(ijk < 0) or np.any(ijk >= self._shape):
            return None
        return tuple(int(i) for i in ijk)

    def reset(self, rng: np.random.Generator, scene: Scene, start: np.ndarray, est_start: np.ndarray) -> None:
        if self._scene_name is None:
            self._grid(scene)
            self._scene_name = scene.name
        self.visited = np.zeros_like(self.free)  # by the true position (reward, coverage)
        self.visited_columns = np.zeros(self.free.shape[:2], dtype=bool)  # floor-plan cells of visited voxels
        self.believed = np.zeros_like(self.free)  # by the estimated position (the onboard map, observation)
        self.step(np.asarray(start, dtype=np.float64), np.asarray(est_start, dtype=np.float64))

    def target(self, est_pos: np.ndarray) -> np.ndarray:
        todo = self.free & ~self.believed
        if not todo.any():
            return np.asarray(est_pos, dtype=np.float64)
        pts = self.centres[todo]
        return pts[np.argmin(np.linalg.norm(pts - est_pos, axis=1))]

    def step(self, true_pos: np.ndarray, est_pos: np.ndarray) -> tuple[float, bool, dict]:
        reward = 0.0
        v = self._voxel(true_pos)
        if v is not None and self.free[v] and not self.visited[v]:
            self.visited[v] = True
            self.visited_columns[v[:2]] = True
            reward = self.config.visit_reward
        b = self._voxel(est_pos)
        if b is not None:
            self.believed[b] = True
        coverage = float(self.visited.sum()) / self.num_free
        plan = float(self.visited_columns.sum()) / self.num_free_columns
        return reward, False, {"coverage": coverage, "plan_coverage": plan}


def make_task(name: str, params: dict | None = None) -> Task:
    """The task `name` (one of TASK_NAMES) with its config fields from params."""
    params = dict(params or {})
    kinds = {"hover": (HoverTask, HoverConfig), "waypoints": (WaypointsTask, WaypointsConfig),
             "explore": (ExploreTask, ExploreConfig)}
    if name not in kinds:
        raise ValueError(f"unknown task {name!r}; expected one of {', '.join(TASK_NAMES)}")
    task_cls, cfg_cls = kinds[name]
    allowed = [f.name for f in fields(cfg_cls)]
    unknown = sorted(set(params) - set(allowed))
    if unknown:
        raise ValueError(f"task {name!r}: unknown parameter(s) {unknown}; allowed: {allowed}")
    return task_cls(cfg_cls(**params))
