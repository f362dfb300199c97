"""A reactive exploration policy on the six 8x8 ToF grids of the observation (env with `tof_obs=True`).

Each frame it reads clearances from the grids (docs/design.md section 4: views front, right, back, down, left,
up; depth is perpendicular along each boresight) and commands, in the env's velocity action mode:

- forward speed ramped down from `cruise_speed_mps` as the front clearance falls from `slow_range_m`
  to `stop_range_m`, and a slow back-off when it falls under `back_off_range_m`;
- a sideways push away from a left/right view closer than `side_range_m`; the horizontal command keeps to
  directions some view sees: six 45 deg views leave the diagonals between them blind (22.5-67.5 deg off
  each axis), so when the sideways part exceeds tan(half FoV) times the forward part, the forward speed is
  cut to |v_y| tan(half FoV) and the drone moves inside the side view's cone;
- yaw: within `slow_range_m` of the front, a steer towards the more open side (the side view and front
  half together), its side chosen on entering that zone and held until the front is clear past it; a
  turn in place to that side while blocked (front under `stop_range_m`), held until the front is clear
  past `clear_range_m`; otherwise a turn towards the
  observed target (the nearest voxel the drone's own map has not visited), but only when the view in
  that direction is clear, so it does not fight walls;
- height: towards the target's altitude inside an altitude band of the estimated height, overridden
  to keep `min_down_m` over whatever is below and `min_up_m` under whatever is above.

A zone with no valid return (0 in the observation) counts as `max_range_m` away: surfaces that return
nothing (black, glass at a slant, lost views) are invisible to the grids, as they are to the sensor.
Against the ones on the room's walls (the pantry's glazed partition and mirror) the explorer keeps a
geofence: the walls of the room's interior box (the flight volume, static map knowledge like the task's
free voxels), inset by `fence_inset_m`, count as one more obstacle, their distance along each horizontal
view's boresight taken from the estimated pose. Without it, the pantry episodes that crash on the estimator
(seeds 0, 8, 9, 15, 17) crash on ground truth too, each into the glass or the mirror: the cause is the sensing,
not the estimate.
The horizontal views use only their middle rows, so that the floor and ceiling seen at the edges of
the 45 deg field of view do not read as obstacles; the path ahead is the middle columns of the front
view too, so that a wall alongside, seen by the front view's edge columns, does not stop the drone.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from envs.flights import TOF_DIM
from envs.observation_kernel import STATE_DIM
from envs.onboard import ACTION_DIM, ActionConfig, VelocityFilterConfig
from envs.rotations import quat_to_yaw
from envs.tof import VIEW_NAMES
from policies.waypoint import OBS_QUAT, OBS_TARGET, as_batch, flights_of

FRONT, RIGHT, BACK, DOWN, LEFT, UP = (VIEW_NAMES.index(n) for n in ("front", "right", "back", "down", "left", "up"))


# The onboard velocity filter the explorer flies an estimate with (source_gain 0.2, drag_gain 0.1): unshaped, it
# turns harder than the waypoint follower, and on the flight preset the drag reading carries the per-flight drag
# spread and the moving air. Chosen on the flight preset, office and meeting room, seeds 100-104, 60 s episodes,
# the shipped TIO-Former: full episodes without a failure in 60 % and 60 % with these gains, against 20 % and 40 %
# with the loop's default (0.15, 0.2), 20 % and 80 % with (0.3, 0.1), 0 % and 60 % with (0.5, 0.1), 20 % and 40 %
# holding the estimate's velocity (`tio-gym fly --env tio_gym/Explore-v0 --policy explore --velocity-filter S,D`).
VELOCITY_FILTER = VelocityFilterConfig(source_gain=0.2, drag_gain=0.1)


@dataclass(frozen=True)
class ExplorerConfig:
    """Ranges, speeds and gains of the reactive explorer (units per field)."""

    # m/s, forward speed in the open, under the env's 1 m/s action limit. Slow enough to react in time to what
    # enters a view close by: with the blind-diagonal rule below, 0.5 crashes in 5 of 20 office tuning episodes on
    # the estimator (seeds 100-119) where 0.8 crashes in 16 (9 on ground truth). 0.7 covers 6-29 % more of the
    # floor plan but crashes in 2 of 20 office episodes on the estimator and 4 on ground truth (seeds 0-19),
    # where 0.5 crashes in none.
    cruise_speed_mps: float = 0.5
    slow_range_m: float = 1.5  # m, front clearance under which the forward speed ramps down and steering starts
    stop_range_m: float = 0.7  # m, front clearance at which forward motion stops and the drone turns in place
    clear_range_m: float = 1.2  # m, front clearance that ends a turn in place (hysteresis above stop_range_m)
    back_off_range_m: float = 0.4  # m, front clearance under which the drone backs off
    back_off_speed_mps: float = 0.2  # m/s, speed of that back-off
    side_range_m: float = 0.6  # m, left/right clearance under which the drone is pushed sideways
    side_gain_per_s: float = 1.5  # 1/s, sideways speed per metre of intrusion into side_range_m
    yaw_rate_rad_s: float = 1.0  # rad/s, turn rate in place and largest steering rate
    target_yaw_gain_per_s: float = 0.8  # 1/s, yaw rate per radian of target bearing in the open
    z_gain_per_s: float = 1.0  # 1/s, vertical speed per metre of height error
    max_speed_z_mps: float = 0.4  # m/s, vertical speed cap
    min_down_m: float = 0.5  # m, least clearance kept over what is below (down view)
    min_up_m: float = 0.5  # m, least clearance kept under what is above (up view)
    # m, lowest estimated height the target altitude is clamped to: above the desks' 4 cm partitions (tops at
    # 1.08 m) and the tables with their thin legs and glass tops, which the grids see poorly. On the tuning seeds
    # 100-119, 1.2 m fails in 7 of 80 episodes on the estimator over the four scenes where 0.5 m fails in 11
    # (office 2 against 4, pantry 0 against 2), at the same coverage.
    altitude_min_m: float = 1.2
    altitude_max_m: float = 2.2  # m, highest
    max_range_m: float = 4.0  # m, depth of an observation value 1.0 (envs.tof.ToFConfig.max_mm / 1000)
    view_half_fov_deg: float = 22.5  # deg, half the square FoV of each view (envs.tof.ToFConfig.fov_deg / 2)
    band_rows: tuple[int, int] = (2, 6)  # rows [lo, hi) of the horizontal views used (+-8.8 deg about boresight)
    geofence: bool = True  # treat the room's interior box, inset by fence_inset_m, as an obstacle (module docstring)
    # m, how far inside the room's walls the fence stands: room for the estimate's error (the TIO-Former's
    # explore-length flights drift 0.1-0.4 m ATE) before the walls' own stop range applies.
    fence_inset_m: float = 0.2

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "geofence":
                if not isinstance(v, bool):
                    raise ValueError(f"ExplorerConfig.geofence={v!r}: expected True or False")
                continue
            if f.name == "fence_inset_m":
                if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0.0):
                    raise ValueError(f"ExplorerConfig.fence_inset_m={v!r}: expected a finite value >= 0")
                continue
            if f.name == "band_rows":
                ok = (isinstance(v, tuple) and len(v) == 2 and all(isinstance(r, int) for r in v)
                      and 0 <= v[0] < v[1] <= 8)
                if not ok:
                    raise ValueError(f"ExplorerConfig.band_rows={v!r}: expected (lo, hi) with 0 <= lo < hi <= 8")
                continue
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0.0):
                raise ValueError(f"ExplorerConfig.{f.name}={v!r}: expected a finite value > 0")
        if self.view_half_fov_deg >= 90.0:
            raise ValueError(f"ExplorerConfig.view_half_fov_deg={self.view_half_fov_deg!r}: expected a half FoV < 90 deg")
        if not self.back_off_range_m < self.stop_range_m < self.clear_range_m:
            raise ValueError(f"ExplorerConfig: need back_off_range_m ({self.back_off_range_m}) < stop_range_m "
                             f"({self.stop_range_m}) < clear_range_m ({self.clear_range_m}) m")
        if not self.stop_range_m < self.slow_range_m:
            raise ValueError(f"ExplorerConfig: need stop_range_m ({self.stop_range_m}) < slow_range_m "
                             f"({self.slow_range_m}) m")
        if not self.altitude_min_m < self.altitude_max_m:
            raise ValueError(f"ExplorerConfig: need altitude_min_m ({self.altitude_min_m}) < altitude_max_m "
                             f"({self.altitude_max_m}) m")


@dataclass
class Clearances:
    """Per-env clearances [m] read from the grids, each (N,)."""

    front: np.ndarray  # middle rows and columns of the front view: what lies on the flight path
    front_left: np.ndarray  # left half of the front view (columns 0-3, towards +y)
    front_right: np.ndarray  # right half (columns 4-7)
    left: np.ndarray
    right: np.ndarray
    back: np.ndarray
    down: np.ndarray
    up: np.ndarray


def clearances(obs: np.ndarray, config: ExplorerConfig) -> Clearances:
    """Clearances from observations (N, 13 + 384) (module docstring for the rules)."""
    grids = obs[:, STATE_DIM:STATE_DIM + TOF_DIM].reshape(-1, 6, 8, 8) * config.max_range_m
    grids = np.where(grids > 0.0, grids, config.max_range_m)
    lo, hi = config.band_rows
    band = grids[:, :, lo:hi, :]
    centre = band[:, FRONT, :, 2:6]  # +-8.8 deg: a cone wider than the drone at every range that matters
    return Clearances(front=centre.min(axis=(1, 2)), front_left=band[:, FRONT, :, :4].min(axis=(1, 2)),
                      front_right=band[:, FRONT, :, 4:].min(axis=(1, 2)), left=band[:, LEFT].min(axis=(1, 2)),
                      right=band[:, RIGHT].min(axis=(1, 2)), back=band[:, BACK].min(axis=(1, 2)),
                      down=grids[:, DOWN].min(axis=(1, 2)), up=grids[:, UP].min(axis=(1, 2)))


def _ray_to_box(p: np.ndarray, u: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Distance [m] from points p (N, k) inside the box [lo, hi] (k,) along unit directions u (N, k) to its
    boundary; from a point outside it, 0 along a direction that leads further out of it on some axis."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(u > 0.0, (hi - p) / u, np.where(u < 0.0, (lo - p) / u, np.inf))
    return np.clip(t.min(axis=1), 0.0, None)


def fence_clearances(k: Clearances, pos: np.ndarray, yaw: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                     half_fov_deg: float = 22.5) -> Clearances:
    """k with each horizontal clearance capped by the distance along its view's boresight from the estimated
    position pos (N, 3) [m] and heading yaw (N,) [rad] to the walls of the fence [lo, hi] (3,) [m] (module
    docstring; only x and y are used). The front halves use the directions of their centres, half of
    half_fov_deg [deg] off the boresight."""
    xy, lo2, hi2 = pos[:, :2], lo[:2], hi[:2]

    def along(angle: np.ndarray) -> np.ndarray:
        return _ray_to_box(xy, np.stack([np.cos(angle), np.sin(angle)], axis=1), lo2, hi2)

    quarter = math.radians(0.5 * half_fov_deg)  # rad
    return Clearances(
        front=np.minimum(k.front, along(yaw)), front_left=np.minimum(k.front_left, along(yaw + quarter)),
        front_right=np.minimum(k.front_right, along(yaw - quarter)),
        left=np.minimum(k.left, along(yaw + math.pi / 2)), right=np.minimum(k.right, along(yaw - math.pi / 2)),
        back=np.minimum(k.back, along(yaw + math.pi)), down=k.down, up=k.up)


class ReactiveExplorer:
    """ToF-reactive exploration in velocity action mode (module docstring), batched over N envs.

    It keeps two numbers per env, the directions of the steer and of the turn in place in progress; pass
    `episode_start` (N,) to `predict` (as SB3 does) or call `reset()` when episodes start.

    Args:
        config: ranges and gains (ExplorerConfig()).
        action_config: the env's action scaling (envs.onboard.ActionConfig()); `from_env` reads it.
        room: the room's interior (lo (3,), hi (3,)) [m, world] whose walls are the geofence; `from_env` reads
            it from the scene. None (or `config.geofence` False) flies without one.
    """

    def __init__(self, config: ExplorerConfig | None = None, action_config: ActionConfig | None = None,
                 room: tuple[Any, Any] | None = None) -> None:
        self.config = config if config is not None else ExplorerConfig()
        self.action_config = action_config if action_config is not None else ActionConfig()
        self.fence = None
        if room is not None and self.config.geofence:
            lo, hi = (np.asarray(b, dtype=np.float64).reshape(3) for b in room)
            lo, hi = lo + self.config.fence_inset_m, hi - self.config.fence_inset_m
            if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo[:2] < hi[:2])):
                raise ValueError(f"room {room!r} inset by fence_inset_m={self.config.fence_inset_m} m leaves no "
                                 "free volume: expected finite bounds with lo < hi on x and y")
            self.fence = (lo, hi)
        self._turn = np.zeros(0)  # per env: +1 turning left, -1 right, 0 not turning in place
        self._steer = np.zeros(0)  # per env: +1 steering left, -1 right, 0 front clear past slow_range_m

    @classmethod
    def from_env(cls, env: Any, config: ExplorerConfig | None = None) -> "ReactiveExplorer":
        """An explorer matched to a tio-gym env; ValueError unless it observes the ToF grids in velocity mode."""
        flights = flights_of(env)
        if not flights.tof_obs:
            raise ValueError("the explore policy reads the ToF grids: make the env with tof_obs=True")
        mode = flights.loops[0].action_mode
        if mode != "velocity":
            raise ValueError(f"the explore policy flies action_mode='velocity', not {mode!r}")
        base = config if config is not None else ExplorerConfig()
        max_range = flights.sim_config.tof.max_mm * 1e-3  # m
        half_fov = 0.5 * flights.sim_config.tof.fov_deg  # deg
        scene = flights.scene
        return cls(dataclasses.replace(base, max_range_m=max_range, view_half_fov_deg=half_fov), flights.config.action,
                   room=(scene.bounds_lo, scene.bounds_hi))

    def reset(self, env_ids: Any = None) -> None:
        """Forget the steers and turns in progress of env_ids (all when None)."""
        if env_ids is None:
            self._turn, self._steer = np.zeros(0), np.zeros(0)
        elif len(self._turn):
            self._turn[np.asarray(env_ids)] = 0.0
            self._steer[np.asarray(env_ids)] = 0.0

    def predict(self, obs: Any, state: Any = None, episode_start: Any = None,
                deterministic: bool = True) -> tuple[np.ndarray, None]:
        """Actions (N, 4) float32 in [-1, 1] for observations (N, 13 + 384) (or (4,) for one), as SB3's predict."""
        o, single = as_batch(obs, STATE_DIM + TOF_DIM)
        n = len(o)
        if len(self._turn) != n:
            self._turn, self._steer = np.zeros(n), np.zeros(n)
        if episode_start is not None:
            started = np.asarray(episode_start, dtype=bool).reshape(n)
            self._turn[started] = 0.0
            self._steer[started] = 0.0
        a = np.clip(self._act(o), -1.0, 1.0).astype(np.float32)
        return (a[0] if single else a), None

    def _act(self, o: np.ndarray) -> np.ndarray:
        c, ac = self.config, self.action_config
        k = clearances(o, c)
        if self.fence is not None:
            k = fence_clearances(k, o[:, :3], quat_to_yaw(o[:, OBS_QUAT]), *self.fence, c.view_half_fov_deg)
        rel = o[:, OBS_TARGET]

        # Forward speed ramp and back-off.
        ramp = np.clip((k.front - c.stop_range_m) / (c.slow_range_m - c.stop_range_m), 0.0, 1.0)
        vx = c.cruise_speed_mps * ramp
        vx = np.where((k.front < c.back_off_range_m) & (k.back > c.stop_range_m), -c.back_off_speed_mps, vx)

        # Sideways push out of side_range_m, positive to the left (+y).
        push_left = np.maximum(0.0, c.side_range_m - k.right) - np.maximum(0.0, c.side_range_m - k.left)
        vy = np.clip(c.side_gain_per_s * push_left, -c.cruise_speed_mps, c.cruise_speed_mps)
        # Keep out of the blind diagonals: forward at most |v_y| tan(half FoV) once v_y leaves the front cone.
        cone = math.tan(math.radians(c.view_half_fov_deg))
        vx = np.where((vx > 0.0) & (np.abs(vy) > cone * vx), np.minimum(vx, np.abs(vy) * cone), vx)

        # Yaw: turn in place (with hysteresis), steer from the near front, or head for the target.
        open_left = np.where(k.left + k.front_left >= k.right + k.front_right, 1.0, -1.0)
        # The steering side is chosen on entering the slow zone and held until the front is past slow_range_m:
        # re-chosen every frame it would chatter between left and right in a pocket whose two halves read alike,
        # the drone creeping nowhere (office seed 10).
        near = ramp < 1.0
        self._steer = np.where(near & (self._steer == 0.0), open_left, np.where(near, self._steer, 0.0))
        starting = (self._turn == 0.0) & (k.front < c.stop_range_m)
        self._turn = np.where(starting, self._steer, self._turn)
        self._turn = np.where(k.front > c.clear_range_m, 0.0, self._turn)
        steer = self._steer * (1.0 - ramp) * c.yaw_rate_rad_s
        bearing = np.arctan2(rel[:, 1], rel[:, 0])  # rad, positive to the left
        dist_xy = np.linalg.norm(rel[:, :2], axis=1)
        toward = np.select([np.abs(bearing) <= math.pi / 4, bearing > 3 * math.pi / 4, bearing > math.pi / 4,
                            bearing < -3 * math.pi / 4], [k.front, k.back, k.left, k.back], default=k.right)
        seek = np.where(toward > np.minimum(dist_xy, c.slow_range_m), c.target_yaw_gain_per_s * bearing, 0.0)
        seek = np.clip(seek, -c.yaw_rate_rad_s, c.yaw_rate_rad_s)
        yaw = np.where(self._turn != 0.0, self._turn * c.yaw_rate_rad_s, np.where(near, steer, seek))

        # Height: to the target's altitude within the band, then the down/up clearances.
        z = o[:, 2]
        z_goal = np.clip(z + rel[:, 2], c.altitude_min_m, c.altitude_max_m)
        vz = c.z_gain_per_s * (z_goal - z)
        vz = np.where(k.down < c.min_down_m, np.maximum(vz, c.z_gain_per_s * (c.min_down_m - k.down)), vz)
        vz = np.where(k.up < c.min_up_m, np.minimum(vz, -c.z_gain_per_s * (c.min_up_m - k.up)), vz)
        vz = np.clip(vz, -c.max_speed_z_mps, c.max_speed_z_mps)

        out = np.zeros((len(o), ACTION_DIM))
        out[:, 0] = vx / ac.max_speed_xy_mps
        out[:, 1] = vy / ac.max_speed_xy_mps
        out[:, 2] = vz / ac.max_speed_z_mps
        out[:, 3] = yaw / ac.max_yaw_rate_rad_s
        return out
