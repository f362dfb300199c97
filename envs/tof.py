"""Six 8x8 multi-zone ToF arrays (VL53L5CX / TOFSense-M class), ray-cast in pybullet.

Geometry (docs/design.md section 4): view v has boresight b, image up u and image right r = b x u in the body
frame (FLU); zone (i, j), row i = 0 at the top (+u), column j = 0 at the left (-r), has the centre ray
normalize(b + ((j - cx)/fx) r + ((cy - i)/fy) u) with fx = fy = 4 / tan(FoV/2), cx = cy = 3.5. Each
sensor sits `mount_offset_m` from the body origin along its boresight.

Measurement model, per zone:

- Target: the first scene surface each ray hits (pybullet `rayTestBatch`, one call for all
  384 * k * k rays; for a scene of axis-aligned boxes the same cast in compiled code, envs.raycast,
  as `caster` selects). Reported value = perpendicular depth along b (not the radial range), in mm.
- Return signal of a ray: reflectivity * cos(incidence) / range^2 (range = radial distance in m).
  Specular materials (glass, mirror) return only when the incidence angle is within
  `specular_cone_deg`, otherwise nothing. The detection threshold is set so that reflectivity 0.88
  at normal incidence is detected out to `white_range_m`: T = 0.88 / white_range_m^2.
- Sub-rays (k > 1): a zone casts k x k rays on a regular grid over its footprint. Rays whose depths
  lie within `target_separation_m` of each other belong to one target; the zone reports the
  strongest target (the VL53L5CX default "strongest" target order, UM2884), its depth the
  signal-weighted mean depth of that target's rays and its signal the target's summed ray signal
  divided by k*k (a zone half covered by a target receives half the photons). With k = 1 this is just
  the centre ray.
- Status: signal >= T and depth in [min_mm, max_mm] -> 0 (valid), or 10 when that zone was not valid
  in the previous frame; low_confidence_ratio * T <= signal < T (in the window) -> 4 (low
  confidence: the range is reported but flagged invalid); anything else (no hit, a weaker return,
  a specular surface seen off-normal, depth outside the window) -> 255 with range 0.
  The "previous frame" memory is per zone and per ToFArray; `reset()` clears it, so the first frame
  after a reset reports every valid zone as 10 (nothing was being tracked yet), as the real sensor
  does after it starts ranging.
- Noise (when `noise`): the reported depth is truth + systematic error + temporal noise, rounded to
  1 mm; the validity window is applied to the noisy value. ST specifies ranging error as accuracy (the
  offset of the mean of many measurements) and repeatability (their standard deviation); odometry sees
  frame-to-frame differences, in which a systematic error cancels and the temporal noise does not.
  - Temporal: Gaussian, 1-sigma max(noise_floor_mm, noise_rel * depth) * (1 + ambient), drawn anew each
    frame; with `reflectance_noise` multiplied by sqrt(S_white / S) (shot noise: S_white is the return a
    white target at normal incidence gives at the same range), capped at `noise_max_factor`. `ambient` is
    a dimensionless extra-noise factor for ambient light (0 = dark, as characterised in DS13754).
  - Systematic, drawn per flight at `reset(rng)`: a per-sensor offset, a per-zone fixed-pattern offset,
    a per-sensor range-proportional bias (scale error), and a warm-up drift A exp(-(t_on + t) / tau) of
    each sensor's readings, t_on the sensor's time since power-on at frame 0.
- Detection (with `detection_softness` > 0): photon counting makes detection near the threshold a
  matter of chance; a zone is detected with probability 1 / (1 + (S / T)^(-1 / softness)) instead of the
  hard S >= T, so weak returns flicker between valid (then newly acquired, 10) and invalid.
- Mounting (with `misalignment_std_deg` > 0): each sensor's optical axes are rotated by a small rotation
  drawn per flight (the deck's build tolerance), unknown to the estimator; depth stays along the
  sensor's own, rotated boresight.

Own body: rays start at the sensor, inside the drone's collision hull. With `ignore_body` given,
the rays use collisionFilterMask = STATIC_FILTER_GROUP, pybullet's group of every mass-0 body (all
scene bodies are static, the drone is dynamic, group 1), so the drone is never hit; should a ray
still report `ignore_body` (its filter group changed by the caller), it is re-cast from just past that
hit. Without `ignore_body` rays hit every body.

Timing: the frame time tau_t is the timestamp on the IMU clock; the views are captured before it, by
`latency_s` (exposure, read-out and transfer; a per-frame Gaussian jitter `latency_jitter_s` on top) and,
when staggered, by the polling order. The simulation captures each view at the pose of its capture time.

Staggered capture: `capture` takes either one pose (pos (3,), quat (4,)) for all six views, or one
pose per view (pos (6, 3), quat (6, 4)), still in one ray batch. With `stagger=True` the caller
(the simulation) passes the pose at each view's capture time t + `view_time_offsets_s[v]`
(v * stagger_dt_s: the real driver polls the six sensors in turn over I2C).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from itertools import chain
from typing import TYPE_CHECKING

import numpy as np
import pybullet as p

from envs.scene import Scene
from estimator.constants import FRAME_DT_S
from estimator.rotations import quat_to_matrix, rotvec_to_quat

if TYPE_CHECKING:
    from envs.raycast import BoxCaster

VIEW_NAMES = ("front", "right", "back", "down", "left", "up")

# Body-frame boresight b and image-up u per view (docs/design.md section 4); image right r = b x u.
VIEW_BORESIGHT = np.array([[1, 0, 0], [0, -1, 0], [-1, 0, 0], [0, 0, -1], [0, 1, 0], [0, 0, 1]], dtype=np.float64)
VIEW_UP = np.array([[0, 0, 1], [0, 0, 1], [0, 0, 1], [1, 0, 0], [0, 0, 1], [1, 0, 0]], dtype=np.float64)
VIEW_RIGHT = np.cross(VIEW_BORESIGHT, VIEW_UP)

GRID = 8  # zones per side (VL53L5CX 8x8 mode, DS13754)
STATUS_VALID = 0
STATUS_NEW = 10
STATUS_LOW_CONFIDENCE = 4
STATUS_NO_TARGET = 255

STATIC_FILTER_GROUP = 2  # btBroadphaseProxy::StaticFilter: pybullet puts every mass-0 body in it
RAY_CASTERS = ("auto", "pybullet", "compiled")  # ToFConfig.caster's values
WHITE_REFLECTIVITY = 0.88  # ST DS13754 reference white target
MAX_RAYS_PER_BATCH = int(getattr(p, "MAX_RAY_INTERSECTION_BATCH_SIZE", 16384))  # pybullet per-call cap


@dataclass(frozen=True)
class ToFConfig:
    """ToF array model parameters (units and sources per field)."""

    fov_deg: float = 45.0  # deg, square FoV per sensor; DS13754: 45 x 45 deg (63 deg diagonal); TOFSense-M 45 x 45
    mount_offset_m: float = 0.02  # m, sensor origin along its boresight from the body origin (tio-gym deck)
    subrays: int = 1  # k: k x k rays per zone (1 = zone centre ray only)
    min_mm: int = 15  # mm, shortest valid depth (the paper's mask bound; DS13754 ranges from 2 cm)
    max_mm: int = 4000  # mm, longest valid depth (paper's mask bound; DS13754 max 400 cm)
    noise_floor_mm: float = 5.6  # mm, 1-sigma ranging noise floor, dark (DS13754 ranging accuracy table)
    noise_rel: float = 0.0185  # 1-sigma noise as a fraction of depth, 1.85 % (DS13754, dark, beyond ~0.3 m)
    ambient: float = 0.0  # dimensionless, noise multiplier (1 + ambient) for ambient light (0 = dark)
    noise: bool = True  # add ranging noise
    white_range_m: float = 3.5  # m, detection range of a 0.88-reflectivity target at normal incidence (DS13754 ~3.5-4 m, dark)
    low_confidence_ratio: float = 0.5  # returns between this fraction of the threshold and the threshold -> status 4
    specular_cone_deg: float = 10.0  # deg, specular surfaces return only within this incidence (~ zone + emitter cone)
    target_separation_m: float = 0.6  # m, two targets in one zone are resolved beyond this (UM2884: 600 mm)
    stagger: bool = False  # capture the views one after another instead of all at the frame time
    stagger_dt_s: float = 0.008  # s, time between consecutive views when staggered (I2C polling, 6-10 ms)
    ray_margin_m: float = 0.05  # m, rays reach max_mm / cos(angle) plus this, so depths just past max read 255
    # Error structure (module docstring). Zero / False everywhere gives the datasheet model: independent
    # per-frame noise of the full +-5 % accuracy band; envs.realism's presets set them with their sources.
    reflectance_noise: bool = False  # temporal noise grows as 1 / sqrt(return signal) (shot noise)
    noise_max_factor: float = 4.0  # cap of the shot-noise multiplier sqrt(S_white / S), dimensionless, >= 1
    sensor_offset_std_mm: float = 0.0  # mm, 1-sigma per-sensor range offset, drawn per flight
    zone_offset_std_mm: float = 0.0  # mm, 1-sigma per-zone fixed-pattern offset, drawn per flight
    range_scale_std: float = 0.0  # 1-sigma per-sensor bias proportional to depth (fraction), drawn per flight
    warmup_drift_mm: float = 0.0  # mm, mean amplitude A of each sensor's warm-up drift at power-on
    warmup_tau_s: float = 60.0  # s, time constant of the warm-up drift
    warmup_elapsed_max_s: float = 0.0  # s, frame 0 falls uniformly in [0, this] after the sensors' power-on
    detection_softness: float = 0.0  # width of the detection probability in ln(S / T); 0 = hard threshold
    misalignment_std_deg: float = 0.0  # deg, 1-sigma per axis of each sensor's mounting rotation, per flight
    latency_s: float = 0.0  # s, from the capture of the last view to its frame's timestamp on the IMU clock
    latency_jitter_s: float = 0.0  # s, 1-sigma frame-to-frame variation of that latency
    # Ray caster: "pybullet" (rayTestBatch, any shape), "compiled" (envs.raycast, scenes of axis-aligned boxes
    # only; bodies outside the scene are not seen) or "auto" (compiled where the world holds only the scene's
    # boxes and the drone, else pybullet). Where they differ (0.2 % of rays) it is Bullet's 1 mm tolerance.
    caster: str = "auto"

    def __post_init__(self) -> None:
        def finite(name: str) -> float:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)) or not math.isfinite(v):
                raise ValueError(f"ToFConfig.{name}={v!r} must be a finite number")
            return float(v)

        fov = finite("fov_deg")
        if not 0.0 < fov < 180.0:
            raise ValueError(f"ToFConfig.fov_deg={fov} must be in (0, 180) deg, exclusive")
        if finite("mount_offset_m") < 0.0:
            raise ValueError(f"ToFConfig.mount_offset_m={self.mount_offset_m} must be >= 0 m")
        k_max = int(math.isqrt(MAX_RAYS_PER_BATCH // (6 * GRID * GRID)))
        if isinstance(self.subrays, bool) or not isinstance(self.subrays, (int, np.integer)) \
                or not 1 <= self.subrays <= k_max:
            raise ValueError(f"ToFConfig.subrays={self.subrays!r} must be an integer in [1, {k_max}] "
                             f"(384*k*k rays must fit pybullet's batch of {MAX_RAYS_PER_BATCH})")
        lo, hi = finite("min_mm"), finite("max_mm")
        if not 0.0 <= lo < hi <= 65535.0:
            raise ValueError(f"ToFConfig.min_mm={self.min_mm}, max_mm={self.max_mm}: need 0 <= min_mm < max_mm <= 65535 mm")
        for name in ("noise_floor_mm", "noise_rel", "ambient", "stagger_dt_s", "ray_margin_m",
                     "sensor_offset_std_mm", "zone_offset_std_mm", "range_scale_std", "warmup_drift_mm",
                     "warmup_elapsed_max_s", "detection_softness", "misalignment_std_deg", "latency_s",
                     "latency_jitter_s"):
            if finite(name) < 0.0:
                raise ValueError(f"ToFConfig.{name}={getattr(self, name)} must be >= 0")
        if not isinstance(self.reflectance_noise, bool):
            raise ValueError(f"ToFConfig.reflectance_noise={self.reflectance_noise!r} must be True or False")
        if finite("noise_max_factor") < 1.0:
            raise ValueError(f"ToFConfig.noise_max_factor={self.noise_max_factor} must be >= 1")
        if finite("warmup_tau_s") <= 0.0:
            raise ValueError(f"ToFConfig.warmup_tau_s={self.warmup_tau_s} must be > 0 s")
        if finite("range_scale_std") >= 0.2:
            raise ValueError(f"ToFConfig.range_scale_std={self.range_scale_std} must be < 0.2 (a fraction of depth)")
        if finite("misalignment_std_deg") > 10.0:
            raise ValueError(f"ToFConfig.misalignment_std_deg={self.misalignment_std_deg} must be <= 10 deg")
        if finite("white_range_m") <= 0.0:
            raise ValueError(f"ToFConfig.white_range_m={self.white_range_m} must be > 0 m")
        if not 0.0 < finite("low_confidence_ratio") <= 1.0:
            raise ValueError(f"ToFConfig.low_confidence_ratio={self.low_confidence_ratio} must be in (0, 1]")
        if not 0.0 <= finite("specular_cone_deg") <= 90.0:
            raise ValueError(f"ToFConfig.specular_cone_deg={self.specular_cone_deg} must be in [0, 90] deg")
        if finite("target_separation_m") <= 0.0:
            raise ValueError(f"ToFConfig.target_separation_m={self.target_separation_m} must be > 0 m")
        # Six views polled in turn, the latency and its jitter must fit in one 15 Hz frame (66.7 ms).
        if 5.0 * self.stagger_dt_s + self.latency_s + 3.0 * self.latency_jitter_s >= FRAME_DT_S:
            raise ValueError(f"ToFConfig stagger_dt_s={self.stagger_dt_s}, latency_s={self.latency_s}, "
                             f"latency_jitter_s={self.latency_jitter_s}: 5 * stagger_dt_s + latency_s + "
                             "3 * latency_jitter_s must be < 1/15 s (one frame)")
        if self.caster not in RAY_CASTERS:
            raise ValueError(f"ToFConfig.caster={self.caster!r} must be one of {list(RAY_CASTERS)}")

    @property
    def per_flight_errors(self) -> bool:
        """Whether `ToFArray.reset` draws per-flight errors (and so needs an rng)."""
        return self.noise and (self.sensor_offset_std_mm > 0 or self.zone_offset_std_mm > 0
                               or self.range_scale_std > 0 or self.warmup_drift_mm > 0) \
            or self.misalignment_std_deg > 0

    @property
    def threshold(self) -> float:
        """Detection threshold on reflectivity * cos(incidence) / range^2 [1/m^2]."""
        return WHITE_REFLECTIVITY / self.white_range_m**2


def _zone_rays(fov_deg: float, k: int) -> np.ndarray:
    """Unit ray directions (6, 8, 8, k*k, 3) in the body frame; k x k sub-rays centred in each zone."""
    f = (GRID / 2) / math.tan(math.radians(fov_deg) / 2.0)
    c = (GRID - 1) / 2.0
    sub = (np.arange(k) + 0.5) / k - 0.5  # sub-ray offsets inside a zone, in zone units
    i = (np.arange(GRID)[:, None] + sub[None, :]).reshape(GRID, 1, k, 1)
    j = (np.arange(GRID)[:, None] + sub[None, :]).reshape(1, GRID, 1, k)
    a = np.broadcast_to((j - c) / f, (GRID, GRID, k, k)).reshape(GRID, GRID, k * k)  # along r
    e = np.broadcast_to((c - i) / f, (GRID, GRID, k, k)).reshape(GRID, GRID, k * k)  # along u
    d = (VIEW_BORESIGHT[:, None, None, None, :] + a[None, ..., None] * VIEW_RIGHT[:, None, None, None, :]
         + e[None, ..., None] * VIEW_UP[:, None, None, None, :])
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


class ToFArray:
    """The six ToF sensors of the drone, with per-zone status memory (see the module docstring).

    num_threads: pybullet rayTestBatch threads; 1 (default) suits one simulation per core.
    """

    def __init__(self, config: ToFConfig | None = None, num_threads: int = 1):
        self.config = config if config is not None else ToFConfig()
        self.num_threads = int(num_threads)
        k = self.config.subrays
        self._k2 = k * k
        self._nominal_dirs = _zone_rays(self.config.fov_deg, k)  # (6, 8, 8, K, 3)
        self._dirs = self._nominal_dirs
        self._dirs_rows = np.ascontiguousarray(self._dirs.reshape(6, -1, 3))  # view_rays's (6, 64 K, 3)
        self._centre_dirs = _zone_rays(self.config.fov_deg, 1)[..., 0, :]  # (6, 8, 8, 3)
        self._cos_b = np.einsum("vijkc,vc->vijk", self._dirs, VIEW_BORESIGHT)  # cos(angle to boresight)
        self._cos_b_centre = np.einsum("vijc,vc->vij", self._centre_dirs, VIEW_BORESIGHT)
        # The compiled measurement's constants (subrays = 1), built on its first call.
        self._measure_params: np.ndarray | None = None
        self._cos_b_pair: np.ndarray | None = None
        # Each ray's cast length [m], flat in the rays' order: the window's far end along the boresight, plus margin.
        self._length_rows = np.ascontiguousarray(
            ((self.config.max_mm * 1e-3 + self.config.ray_margin_m) / self._cos_b).reshape(-1))
        self._origin_b = self.config.mount_offset_m * VIEW_BORESIGHT  # (6, 3)
        self._cos_cone = math.cos(math.radians(self.config.specular_cone_deg))
        self._prev_valid = np.zeros((6, GRID, GRID), dtype=bool)
        self.last_signal_ratio = np.zeros((6, GRID, GRID))
        """Zone signal / detection threshold of the last capture (diagnostics)."""
        self.bias_mm = np.zeros((6, GRID, GRID))
        """This flight's range-independent systematic error per zone [mm] (sensor + fixed-pattern offset)."""
        self.range_scale = np.zeros((6, 1, 1))
        """This flight's per-sensor bias as a fraction of depth."""
        self.warmup_mm = np.zeros((6, 1, 1))
        """This flight's warm-up drift amplitude per sensor at frame 0 [mm] (decays with warmup_tau_s)."""
        self.mount_rotation = np.broadcast_to(np.eye(3), (6, 3, 3))
        """This flight's mounting rotation of each sensor (6, 3, 3), body frame."""
        self._boxes: tuple[Scene, BoxCaster] | None = None  # the last scene cast by the compiled caster, and its caster

    @property
    def zone_dirs_body(self) -> np.ndarray:
        """Unit zone-centre ray directions (6, 8, 8, 3) in the body frame."""
        return self._centre_dirs.copy()

    @property
    def view_time_offsets_s(self) -> np.ndarray:
        """Capture time of each view relative to the frame time [s], (6,): zeros unless staggered."""
        if not self.config.stagger:
            return np.zeros(6)
        return np.arange(6) * self.config.stagger_dt_s

    def reset(self, rng: np.random.Generator | None = None) -> None:
        """Start a flight: forget which zones were valid (the next valid zones report status 10) and, when
        the config has per-flight errors (`config.per_flight_errors`), draw them from rng."""
        self._prev_valid[:] = False
        cfg = self.config
        if not cfg.per_flight_errors:
            return
        if rng is None:
            raise ValueError("ToFArray.reset: rng is required when the ToFConfig has per-flight errors")
        if cfg.noise:
            self.bias_mm = (cfg.sensor_offset_std_mm * rng.standard_normal((6, 1, 1))
                            + cfg.zone_offset_std_mm * rng.standard_normal((6, GRID, GRID)))
            self.range_scale = cfg.range_scale_std * rng.standard_normal((6, 1, 1))
            t_on = rng.uniform(0.0, cfg.warmup_elapsed_max_s, (6, 1, 1))
            self.warmup_mm = cfg.warmup_drift_mm * rng.uniform(0.5, 1.5, (6, 1, 1)) \
                * np.exp(-t_on / cfg.warmup_tau_s)
        if cfg.misalignment_std_deg > 0:
            rv = math.radians(cfg.misalignment_std_deg) * rng.standard_normal((6, 3))
            self.mount_rotation = quat_to_matrix(rotvec_to_quat(rv))
            # Rotate each sensor's rays about its own mounting point: R_v d for every zone of view v.
            self._dirs = np.einsum("vij,vabkj->vabki", self.mount_rotation, self._nominal_dirs)
            self._dirs_rows = np.ascontiguousarray(self._dirs.reshape(6, -1, 3))

    def capture(self, client_id: int, scene: Scene, pos: np.ndarray, quat: np.ndarray,
                rng: np.random.Generator | None = None, ignore_body: int | None = None, t_s: float = 0.0
                ) -> tuple[np.ndarray, np.ndarray]:
        """One frame of all six sensors.

        pos: body position in the world [m], (3,) or one per view (6, 3); quat: body orientation
        (x, y, z, w), (4,) or (6, 4). rng: required when config.noise or config.detection_softness.
        ignore_body: the drone's body uid, never hit. t_s: time since frame 0 [s] (the warm-up drift).
        Returns (range_mm uint16 (6, 8, 8), status uint8 (6, 8, 8)).
        """
        cfg = self.config
        if (cfg.noise or cfg.detection_softness > 0) and rng is None:
            raise ValueError("ToFArray.capture: rng is required when ToFConfig.noise is True or "
                             "detection_softness > 0")
        pos = np.asarray(pos, dtype=np.float64)
        quat = np.asarray(quat, dtype=np.float64)
        if pos.shape not in ((3,), (6, 3)) or quat.shape not in ((4,), (6, 4)):
            raise ValueError(f"ToFArray.capture: pos {pos.shape} must be (3,) or (6, 3) and quat "
                             f"{quat.shape} (4,) or (6, 4)")
        from envs.tof_kernel import abs_cos, view_rays  # numba's import waits for the first capture

        pos6, quat6 = np.empty((6, 3)), np.empty((6, 4))
        pos6[:], quat6[:] = pos, quat  # one pose for all views, or one each
        n = self._dirs_rows.shape[0] * self._dirs_rows.shape[1]
        start, dirs_f = np.empty((n, 3)), np.empty((n, 3))
        view_rays(pos6, quat6, self._origin_b, self._dirs_rows, start, dirs_f)
        dist, uid, normal = self._cast(client_id, start, dirs_f, self._length_rows, ignore_body, scene)
        cos_inc = np.empty(n)
        abs_cos(normal, dirs_f, cos_inc)
        # Zone-centre rays (every realism preset's) are measured in compiled code.
        measure = self._measure_compiled if self._k2 == 1 else self._measure
        return measure(dist, uid, cos_inc, scene, rng, t_s)

    def _measure(self, dist: np.ndarray, uid: np.ndarray, cos_inc: np.ndarray, scene: Scene,
                 rng: np.random.Generator | None, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """`capture`'s measurement (module docstring) from the cast's radial distances dist [m] (N,), hit uids (N,)
        (-1: none) and |cos(incidence)| (N,) of its rays: (range_mm uint16 (6, 8, 8), status uint8 (6, 8, 8))."""
        cfg = self.config
        hit = uid >= 0
        n_known = len(scene.reflectivity_by_body)
        known = hit & (uid < n_known)
        uid_c = np.where(known, uid, 0)
        refl = np.where(known, scene.reflectivity_by_body[uid_c], 0.0)
        specular = known & scene.specular_by_body[uid_c]
        signal = refl * cos_inc / np.maximum(dist, 1e-3) ** 2
        signal = np.where(specular & (cos_inc < self._cos_cone), 0.0, signal)
        signal = np.where(hit, signal, 0.0).reshape(6, GRID, GRID, self._k2)
        depth = (dist * self._cos_b.reshape(-1)).reshape(6, GRID, GRID, self._k2)  # m along b

        if self._k2 == 1:
            zone_signal = signal[..., 0]
            zone_depth = depth[..., 0]
        else:
            zone_signal, zone_depth = self._strongest_target(signal, depth)

        ratio = zone_signal / cfg.threshold
        self.last_signal_ratio = ratio
        depth_mm = zone_depth * 1e3
        if cfg.noise:
            sigma = np.maximum(cfg.noise_floor_mm, cfg.noise_rel * depth_mm) * (1.0 + cfg.ambient)
            if cfg.reflectance_noise:
                # S_white / S at the zone's radial range: 0.88 / (reflectivity * cos(incidence)).
                radial_m = zone_depth / self._cos_b_centre
                rel = zone_signal * radial_m**2 / WHITE_REFLECTIVITY
                sigma = sigma * np.minimum(cfg.noise_max_factor, 1.0 / np.sqrt(np.maximum(rel, 1e-12)))
            systematic = self.bias_mm + self.range_scale * depth_mm \
                + self.warmup_mm * math.exp(-t_s / cfg.warmup_tau_s)
            depth_mm = depth_mm + systematic + sigma * rng.standard_normal(depth_mm.shape)
        meas = np.rint(depth_mm)
        in_window = (meas >= cfg.min_mm) & (meas <= cfg.max_mm)
        if cfg.detection_softness > 0:
            # P(detect) = 1 / (1 + ratio^(-1/softness)); a zero return is never detected.
            with np.errstate(divide="ignore"):
                logit = np.log(ratio) / cfg.detection_softness
            detected = rng.random(ratio.shape) < 0.5 * (1.0 + np.tanh(0.5 * logit))
        else:
            detected = ratio >= 1.0
        valid = in_window & detected
        low = in_window & ~valid & (ratio >= cfg.low_confidence_ratio)

        status = np.full((6, GRID, GRID), STATUS_NO_TARGET, dtype=np.uint8)
        status[low] = STATUS_LOW_CONFIDENCE
        status[valid] = np.where(self._prev_valid[valid], STATUS_VALID, STATUS_NEW)
        self._prev_valid = valid
        range_mm = np.where(valid | low, meas, 0.0).astype(np.uint16)
        return range_mm, status

    def _measure_compiled(self, dist: np.ndarray, uid: np.ndarray, cos_inc: np.ndarray, scene: Scene,
                          rng: np.random.Generator | None, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """`_measure` of the zone-centre rays (subrays = 1) in compiled code, envs.tof_kernel: the same numbers, the
        same draws from rng."""
        from envs.tof_kernel import measure_params, measure_zones  # numba is loaded by the flight core already

        cfg = self.config
        shape = (6, GRID, GRID)
        if self._measure_params is None:
            self._measure_params = measure_params(cfg, self._cos_cone, WHITE_REFLECTIVITY)
            self._cos_b_pair = np.stack([self._cos_b.reshape(-1), self._cos_b_centre.reshape(-1)])
        terms = np.zeros((2, 6))  # per view: the range scale and the warm-up drift now [mm] (read with noise only)
        if cfg.noise:
            draws = rng.standard_normal(shape).reshape(-1)
            terms[0] = np.ravel(self.range_scale)  # (6, 1, 1), or broadcast from one value
            terms[1] = np.ravel(self.warmup_mm * math.exp(-t_s / cfg.warmup_tau_s))
        else:
            draws = cos_inc  # not read
        uniforms = rng.random(shape).reshape(-1) if cfg.detection_softness > 0 else cos_inc  # read when soft
        n = dist.shape[0]
        ratio, valid = np.empty(n), np.empty(n, dtype=bool)
        range_mm, status = np.empty(n, dtype=np.uint16), np.empty(n, dtype=np.uint8)
        bias = self.bias_mm if np.shape(self.bias_mm) == shape else np.broadcast_to(self.bias_mm, shape)
        measure_zones(dist, uid, cos_inc, scene.reflectivity_by_body, scene.specular_by_body, self._cos_b_pair,
                      self._measure_params, bias.reshape(-1), terms, draws, uniforms, self._prev_valid.reshape(-1),
                      ratio, range_mm, status, valid)
        self.last_signal_ratio = ratio.reshape(shape)
        self._prev_valid = valid.reshape(shape)
        return range_mm.reshape(shape), status.reshape(shape)

    def _cast(self, client_id: int, start: np.ndarray, dirs: np.ndarray, length: np.ndarray,
              ignore_body: int | None, scene: Scene | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Ray test; returns radial hit distance [m] (N,), hit uid (N,) (-1: none), hit normal (N, 3).
        Cast against `scene`'s boxes in compiled code where `config.caster` selects it, else by pybullet."""
        boxes = self._compiled_caster(client_id, scene, ignore_body)
        if boxes is not None:
            return boxes.cast(start, dirs, length)
        mask = STATIC_FILTER_GROUP if ignore_body is not None else -1
        end = start + dirs * length[:, None]
        res = p.rayTestBatch(start, end, numThreads=self.num_threads, collisionFilterMask=mask,
                             physicsClientId=client_id)
        # One transpose of pybullet's tuples in C (zip), then np.fromiter: half the time of np.array on
        # nested tuples (measured, 384 rays).
        n = len(res)
        uid_t, _, frac_t, _, normal_t = zip(*res)
        uid = np.fromiter(uid_t, dtype=np.int64, count=n)
        frac = np.fromiter(frac_t, dtype=np.float64, count=n)
        normal = np.fromiter(chain.from_iterable(normal_t), dtype=np.float64, count=3 * n).reshape(n, 3)
        dist = frac * length
        if ignore_body is not None:
            # Fallback when the drone's filter group includes the static bit: re-cast past its hull.
            # A ray starting within Bullet's collision margin of a face reports that face again at
            # fraction 0, so each retry starts a growing step (1, 2, 4, ... mm) past the last hit.
            for attempt in range(8):
                again = np.flatnonzero(uid == ignore_body)
                if again.size == 0:
                    break
                skip = dist[again] + 1e-3 * 2.0**attempt
                rest = np.maximum(length[again] - skip, 1e-6)
                s2 = start[again] + dirs[again] * skip[:, None]
                res2 = p.rayTestBatch(s2, s2 + dirs[again] * rest[:, None], numThreads=self.num_threads,
                                      collisionFilterMask=mask, physicsClientId=client_id)
                uid[again] = [r[0] for r in res2]
                dist[again] = skip + np.array([r[2] for r in res2]) * rest
                normal[again] = np.array([r[4] for r in res2]).reshape(-1, 3)
        return dist, uid, normal

    def _compiled_caster(self, client_id: int, scene: Scene | None, ignore_body: int | None) -> BoxCaster | None:
        """The envs.raycast.BoxCaster of `scene` where `config.caster` selects it for this cast, else None.
        "auto" selects it when the client holds only the scene's bodies (and the drone, `ignore_body`): the
        box list is then all that pybullet's rays could hit."""
        mode = self.config.caster
        if mode == "pybullet" or scene is None or (mode == "auto" and not scene.boxes_only):
            return None
        if self._boxes is None or self._boxes[0] is not scene:
            from envs.raycast import BoxCaster  # numba's import (0.2-0.4 s) waits for the first box scene's cast

            self._boxes = (scene, BoxCaster.from_scene(scene))
        boxes = self._boxes[1]
        if mode == "auto" and p.getNumBodies(physicsClientId=client_id) != boxes.num_bodies + (ignore_body is not None):
            return None
        return boxes

    def _strongest_target(self, signal: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Combine k*k sub-rays (..., K) into the zone's strongest target: (signal, depth) (...)."""
        lit = signal > 0.0
        same = (np.abs(depth[..., :, None] - depth[..., None, :]) <= self.config.target_separation_m) \
            & lit[..., :, None] & lit[..., None, :]
        group = np.einsum("...ab,...b->...a", same, signal)  # summed signal of the target around ray a
        best = np.argmax(group, axis=-1)
        members = np.take_along_axis(same, best[..., None, None], axis=-2)[..., 0, :]
        g = np.take_along_axis(group, best[..., None], axis=-1)[..., 0]
        wdepth = np.einsum("...b,...b->...", members * signal, depth) / np.maximum(g, 1e-300)
        return g / self._k2, np.where(g > 0, wdepth, 0.0)
