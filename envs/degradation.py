"""Degraded sensing (docs/design.md section 8): the one place that turns a degradation string into configs,
and the per-flight applier that degrades each ToF frame as it is captured.

String grammar: comma-joined ``key=value`` terms, each key at most once, in any order::

    view_loss=K:MODE        K whole views lost (0..6); MODE persistent | random | burst
    pixel_loss=RHO:MODE     a fraction RHO (0..1) of the valid zones lost; MODE discrete | patch | burst
    range_noise=SIGMA       extra AR(1) range noise on the returns, stationary std SIGMA [m]
    imu_noise=SCALE         multiplies every IMU noise term (white noise, bias walk, turn-on bias)
    no_return=M1+M2         scene materials (envs.materials names) that return nothing (black, glass, ...)

Example: ``view_loss=5:persistent,pixel_loss=0.3:patch``; the empty string means no degradation.

Per frame, in this order: lost views, lost pixels (drawn among the zones still valid), range noise on
the zones still valid. A lost view or pixel reads as no target: range 0, status 255 (the paper's
masks). ``no_return`` acts on the scene (its materials' reflectivity is set to 0), so the ToF model
itself reports 255 there; ``imu_noise`` acts on the simulator's ImuConfig.

Modes, as the estimator's training perturbations (estimator.augment) but streaming, one frame at a time:

- view ``persistent``: the same K views all flight (drawn at reset); ``random``: K views drawn anew
  each frame; ``burst``: gaps and bursts alternate, each `burst_frames` long (uniform), the first gap
  of random phase, a fresh set of K views lost during each burst.
- pixel ``discrete``: exactly floor(RHO * valid) valid zones per frame, uniformly scattered;
  ``patch``: the same count per frame, the zones nearest (Chebyshev distance scaled by a per-view size)
  to one fixed centre per view (drawn at reset: a smudged lens or a dark object), ties broken at random;
  ``burst``: each view switches between seen and lost as a two-state Markov chain whose stationary
  loss probability is RHO and whose mean lost run is `pixel_burst_mean_frames` (Gilbert-Elliott
  channel), so a fraction RHO of the valid zones is lost on average, in whole-view runs.
- range noise: n_t = gamma n_{t-1} + e_t per zone, e_t ~ N(0, (1 - gamma^2) sigma^2), n_0 ~ N(0, sigma^2);
  gamma = 0.9 (the paper's training noise). Added to the valid returns, rounded to 1 mm; a return
  pushed outside the sensor's window [min_mm, max_mm] reads as no target.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from envs.imu import ImuConfig
from envs.materials import MATERIALS
from envs.scene import Scene
from envs.tof import GRID, STATUS_NEW, STATUS_NO_TARGET, STATUS_VALID

NUM_VIEWS = 6
VIEW_LOSS_MODES = ("persistent", "random", "burst")
PIXEL_LOSS_MODES = ("discrete", "patch", "burst")
TERMS = ("view_loss", "pixel_loss", "range_noise", "imu_noise", "no_return")
RANGE_NOISE_GAMMA = 0.9  # AR(1) coefficient per 15 Hz frame (paper, training perturbations: gamma = 0.9)
MAX_RANGE_NOISE_M = 1.0  # m, sanity bound: beyond this the returns are no longer ranges
MAX_IMU_NOISE_SCALE = 1000.0  # dimensionless, sanity bound on the IMU noise multiplier


@dataclass(frozen=True)
class ViewLoss:
    """K whole views lost per frame. burst_frames: (min, max) length of bursts and gaps [frames]
    (default 5-30 frames = 0.33-2 s at 15 Hz, as estimator.augment.view_loss_mask)."""

    k: int
    mode: str
    burst_frames: tuple[int, int] = (5, 30)

    def __post_init__(self) -> None:
        if isinstance(self.k, bool) or not isinstance(self.k, (int, np.integer)) or not 0 <= self.k <= NUM_VIEWS:
            raise ValueError(f"view_loss K={self.k!r}: expected an integer number of views in [0, {NUM_VIEWS}]")
        if self.mode not in VIEW_LOSS_MODES:
            raise ValueError(f"view_loss MODE={self.mode!r}: expected one of {', '.join(VIEW_LOSS_MODES)}")
        lo, hi = self.burst_frames
        if not 1 <= lo <= hi:
            raise ValueError(f"view_loss burst_frames={self.burst_frames}: expected 1 <= min <= max frames")


@dataclass(frozen=True)
class PixelLoss:
    """A fraction rho of the valid zones lost per frame (on average for `burst`).
    burst_mean_frames: mean length of a lost run in `burst` mode [frames] (10 frames = 0.67 s at 15 Hz,
    inside the 5-30-frame bursts of estimator.augment)."""

    rho: float
    mode: str
    burst_mean_frames: float = 10.0

    def __post_init__(self) -> None:
        if isinstance(self.rho, bool) or not isinstance(self.rho, (int, float)) or not 0.0 <= self.rho <= 1.0:
            raise ValueError(f"pixel_loss RHO={self.rho!r}: expected a fraction in [0, 1]")
        if self.mode not in PIXEL_LOSS_MODES:
            raise ValueError(f"pixel_loss MODE={self.mode!r}: expected one of {', '.join(PIXEL_LOSS_MODES)}")
        if not (math.isfinite(self.burst_mean_frames) and self.burst_mean_frames >= 1.0):
            raise ValueError(f"pixel_loss burst_mean_frames={self.burst_mean_frames!r}: expected >= 1 frame")


@dataclass(frozen=True)
class Degradation:
    """Every sensing degradation of a flight (module docstring). The default degrades nothing."""

    view_loss: ViewLoss | None = None
    pixel_loss: PixelLoss | None = None
    range_noise_m: float = 0.0  # m, stationary std of the extra AR(1) range noise
    imu_noise_scale: float = 1.0  # dimensionless multiplier of the IMU noise (1 = the BMI088 model)
    no_return: tuple[str, ...] = ()  # materials that return nothing

    def __post_init__(self) -> None:
        if not (isinstance(self.range_noise_m, (int, float)) and 0.0 <= self.range_noise_m <= MAX_RANGE_NOISE_M):
            raise ValueError(f"range_noise SIGMA={self.range_noise_m!r}: expected a std in [0, {MAX_RANGE_NOISE_M}] m")
        if not (isinstance(self.imu_noise_scale, (int, float)) and 0.0 <= self.imu_noise_scale <= MAX_IMU_NOISE_SCALE):
            raise ValueError(f"imu_noise SCALE={self.imu_noise_scale!r}: expected a multiplier in "
                             f"[0, {MAX_IMU_NOISE_SCALE:g}]")
        bad = [m for m in self.no_return if m not in MATERIALS]
        if bad:
            raise ValueError(f"no_return material(s) {bad}: expected names from {sorted(MATERIALS)}")

    @property
    def is_identity(self) -> bool:
        """True when no term changes anything."""
        return (self.view_loss is None or self.view_loss.k == 0) and \
            (self.pixel_loss is None or self.pixel_loss.rho == 0.0) and self.range_noise_m == 0.0 and \
            self.imu_noise_scale == 1.0 and not self.no_return

    def imu_config(self, base: ImuConfig) -> ImuConfig:
        """`base` with its noise scaled by imu_noise_scale."""
        return dataclasses.replace(base, noise_scale=base.noise_scale * self.imu_noise_scale)

    def apply_to_scene(self, scene: Scene) -> None:
        """Make the no_return materials of `scene` return nothing (reflectivity 0 for their bodies)."""
        if not self.no_return:
            return
        refl = scene.reflectivity_by_body.copy()
        for box, uid in zip(scene.boxes, scene.body_ids):
            if box.material in self.no_return:
                refl[uid] = 0.0
        scene.reflectivity_by_body = refl

    def to_string(self) -> str:
        """The canonical degradation string (parse_degradation(d.to_string()) == d)."""
        terms = []
        if self.view_loss is not None:
            terms.append(f"view_loss={self.view_loss.k}:{self.view_loss.mode}")
        if self.pixel_loss is not None:
            terms.append(f"pixel_loss={self.pixel_loss.rho:g}:{self.pixel_loss.mode}")
        if self.range_noise_m:
            terms.append(f"range_noise={self.range_noise_m:g}")
        if self.imu_noise_scale != 1.0:
            terms.append(f"imu_noise={self.imu_noise_scale:g}")
        if self.no_return:
            terms.append("no_return=" + "+".join(self.no_return))
        return ",".join(terms)


def _number(term: str, text: str, kind: type) -> float | int:
    try:
        value = kind(text)
    except ValueError:
        raise ValueError(f"degradation term {term!r}: {text!r} is not {'an integer' if kind is int else 'a number'}"
                         ) from None
    if not math.isfinite(value):
        raise ValueError(f"degradation term {term!r}: {text!r} is not finite")
    return value


def _value_mode(term: str, value: str, kind: type, modes: tuple[str, ...]) -> tuple[float | int, str]:
    number, sep, mode = value.partition(":")
    if not sep:
        raise ValueError(f"degradation term {term!r}: expected VALUE:MODE with MODE one of {', '.join(modes)}")
    return _number(term, number.strip(), kind), mode.strip()


def parse_degradation(text: str | Degradation | None) -> Degradation:
    """Degradation of a docs/design.md section 8 string (module docstring); a Degradation or None passes through
    (None: no degradation). ValueError naming the bad term and what is allowed."""
    if text is None:
        return Degradation()
    if isinstance(text, Degradation):
        return text
    if not isinstance(text, str):
        raise ValueError(f"degradation must be a string like 'view_loss=2:random,pixel_loss=0.3:patch', "
                         f"got {type(text).__name__}")
    fields: dict = {}
    seen: set[str] = set()
    for raw in text.split(","):
        term = raw.strip()
        if not term:
            if text.strip():
                raise ValueError(f"degradation {text!r}: empty term (stray comma)")
            continue
        key, sep, value = term.partition("=")
        key, value = key.strip(), value.strip()
        if not sep or not value:
            raise ValueError(f"degradation term {term!r}: expected KEY=VALUE with KEY one of {', '.join(TERMS)}")
        if key not in TERMS:
            raise ValueError(f"degradation term {term!r}: unknown key {key!r}; expected one of {', '.join(TERMS)}")
        if key in seen:
            raise ValueError(f"degradation {text!r}: {key!r} given twice")
        seen.add(key)
        if key == "view_loss":
            k, mode = _value_mode(term, value, int, VIEW_LOSS_MODES)
            fields["view_loss"] = ViewLoss(int(k), mode)
        elif key == "pixel_loss":
            rho, mode = _value_mode(term, value, float, PIXEL_LOSS_MODES)
            fields["pixel_loss"] = PixelLoss(float(rho), mode)
        elif key == "range_noise":
            fields["range_noise_m"] = float(_number(term, value, float))
        elif key == "imu_noise":
            fields["imu_noise_scale"] = float(_number(term, value, float))
        else:
            names = tuple(m.strip() for m in value.split("+"))
            if any(not m for m in names):
                raise ValueError(f"degradation term {term!r}: expected MATERIAL[+MATERIAL...] from {sorted(MATERIALS)}")
            fields["no_return"] = names
    return Degradation(**fields)


class DegradationApplier:
    """Degrades the ToF frames of one flight, frame by frame, with its own Generator.

    reset(rng) at the start of each flight (draws the persistent views and the patch centres, starts
    the burst and noise processes); apply(range_mm, status) once per frame, in order. `lost_views` (6,)
    and `lost_pixels` (6, 8, 8) hold what the last apply removed (views and pixels separately).
    """

    def __init__(self, degradation: Degradation, min_mm: int = 15, max_mm: int = 4000) -> None:
        self.degradation = degradation
        self.min_mm, self.max_mm = min_mm, max_mm  # mm, the ToF validity window (ToFConfig)
        self.rng = np.random.default_rng(0)
        self.lost_views = np.zeros(NUM_VIEWS, dtype=bool)
        self.lost_pixels = np.zeros((NUM_VIEWS, GRID, GRID), dtype=bool)
        self._noise: np.ndarray | None = None

    def reset(self, rng: np.random.Generator) -> None:
        """Start a new flight drawing from `rng` (kept and used by every later apply)."""
        self.rng = rng
        d = self.degradation
        vl, pl = d.view_loss, d.pixel_loss
        self._views = self._pick_views() if vl is not None else np.zeros(NUM_VIEWS, dtype=bool)
        # View bursts: negative counter = frames left in a gap, positive = frames left in a burst.
        if vl is not None and vl.mode == "burst":
            self._burst_left = -int(rng.integers(0, vl.burst_frames[1] + 1))
        if pl is not None and pl.mode == "patch":
            self._centre = rng.uniform(0.0, GRID - 1.0, size=(NUM_VIEWS, 2))
            self._size = rng.uniform(0.5, 1.5, size=NUM_VIEWS)
        if pl is not None and pl.mode == "burst":
            self._pixel_burst = rng.random(NUM_VIEWS) < pl.rho  # stationary start
        self._noise = None

    def _pick_views(self) -> np.ndarray:
        lost = np.zeros(NUM_VIEWS, dtype=bool)
        lost[self.rng.permutation(NUM_VIEWS)[:self.degradation.view_loss.k]] = True
        return lost

    def _view_mask(self) -> np.ndarray:
        vl = self.degradation.view_loss
        if vl is None or vl.k == 0:
            return np.zeros(NUM_VIEWS, dtype=bool)
        if vl.mode == "persistent":
            return self._views
        if vl.mode == "random":
            return self._pick_views()
        lo, hi = vl.burst_frames
        if self._burst_left == 0:  # a gap ended: a burst starts with fresh views
            self._views = self._pick_views()
            self._burst_left = int(self.rng.integers(lo, hi + 1))
        if self._burst_left > 0:
            self._burst_left -= 1
            if self._burst_left == 0:  # the burst ended: a gap follows
                self._burst_left = -int(self.rng.integers(lo, hi + 1))
            return self._views
        self._burst_left += 1
        return np.zeros(NUM_VIEWS, dtype=bool)

    def _pixel_mask(self, valid: np.ndarray) -> np.ndarray:
        pl = self.degradation.pixel_loss
        if pl is None:
            return np.zeros_like(valid)
        if pl.mode == "burst":
            # Two-state Markov chain per view: P(lost -> seen) = 1/L, P(seen -> lost) = rho / (L (1 - rho)),
            # stationary P(lost) = rho, mean lost run L frames.
            u = self.rng.random(NUM_VIEWS)
            if pl.rho >= 1.0:
                self._pixel_burst[:] = True
            else:
                leave = 1.0 / pl.burst_mean_frames
                enter = min(pl.rho * leave / (1.0 - pl.rho), 1.0)
                self._pixel_burst = np.where(self._pixel_burst, u >= leave, u < enter)
            return valid & self._pixel_burst[:, None, None]
        n = math.floor(pl.rho * int(valid.sum()) + 1e-9)
        jitter = self.rng.random(valid.shape)
        if pl.mode == "discrete":
            score = jitter
        else:
            ii, jj = np.meshgrid(np.arange(GRID), np.arange(GRID), indexing="ij")
            cheb = np.maximum(np.abs(ii - self._centre[:, 0, None, None]), np.abs(jj - self._centre[:, 1, None, None]))
            score = cheb / self._size[:, None, None] + 1e-3 * jitter
        score = np.where(valid, score, np.inf).ravel()
        mask = np.zeros(valid.size, dtype=bool)
        if n > 0:
            mask[np.argpartition(score, n - 1)[:n]] = True
        return mask.reshape(valid.shape)

    def apply(self, range_mm: np.ndarray, status: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Degraded copies of one frame's (range_mm uint16 (6, 8, 8), status uint8 (6, 8, 8))."""
        range_mm = np.array(range_mm, dtype=np.uint16)
        status = np.array(status, dtype=np.uint8)
        if range_mm.shape != (NUM_VIEWS, GRID, GRID) or status.shape != range_mm.shape:
            raise ValueError(f"DegradationApplier.apply: range_mm {range_mm.shape} and status {status.shape} "
                             f"must both be (6, 8, 8)")
        d = self.degradation
        if (d.view_loss is None or d.view_loss.k == 0) and d.pixel_loss is None and d.range_noise_m <= 0.0:
            # Nothing of the frame is lost or perturbed, and nothing is drawn: the copies as they are.
            self.lost_views = np.zeros(NUM_VIEWS, dtype=bool)
            self.lost_pixels = np.zeros(status.shape, dtype=bool)
            return range_mm, status
        self.lost_views = self._view_mask().copy()
        lost = np.broadcast_to(self.lost_views[:, None, None], status.shape).copy()
        valid = ((status == STATUS_VALID) | (status == STATUS_NEW)) & ~lost
        self.lost_pixels = self._pixel_mask(valid)
        lost |= self.lost_pixels
        sigma = self.degradation.range_noise_m
        if sigma > 0.0:
            eps = self.rng.standard_normal(status.shape) * sigma
            if self._noise is None:
                self._noise = eps
            else:
                self._noise = RANGE_NOISE_GAMMA * self._noise + math.sqrt(1.0 - RANGE_NOISE_GAMMA**2) * eps
            keep = valid & ~lost
            noisy = np.rint(range_mm + 1e3 * self._noise)
            out = keep & ((noisy < self.min_mm) | (noisy > self.max_mm))
            range_mm = np.where(keep & ~out, noisy, range_mm).astype(np.uint16)
            lost |= out
        range_mm[lost] = 0
        status[lost] = STATUS_NO_TARGET
        return range_mm, status
