"""The scene type: a room of axis-aligned boxes with materials, as envs.scenes builds it, and its free-space
queries (`Scene.is_free`, `segment_free`, `sample_free`), numpy over the box list and never pybullet.

World z up, floor at z = 0; sizes in m (docs/design.md section 3).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from envs.free_space import points_free, segment_hits_a_box
from envs.materials import get_material


@dataclass
class Box:
    """An axis-aligned box: centre (3,) and half extents (3,) in m (world frame), material name."""

    center: np.ndarray
    half_extents: np.ndarray
    material: str

    def __post_init__(self) -> None:
        self.center = np.asarray(self.center, dtype=np.float64).reshape(3)
        self.half_extents = np.asarray(self.half_extents, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(self.center)):
            raise ValueError(f"Box center={self.center.tolist()} must be finite")
        if not np.all(self.half_extents > 0) or not np.all(np.isfinite(self.half_extents)):
            raise ValueError(f"Box half_extents={self.half_extents.tolist()} must be finite and > 0 m")
        get_material(self.material)

    @property
    def lo(self) -> np.ndarray:
        """Minimum corner (3,) [m]."""
        return self.center - self.half_extents

    @property
    def hi(self) -> np.ndarray:
        """Maximum corner (3,) [m]."""
        return self.center + self.half_extents


@dataclass
class Scene:
    """A built scene.

    bounds_lo / bounds_hi (3,) [m]: the room interior (floor at z = 0). boxes: every box, shell
    included. body_ids: the pybullet body uid of each box (same order; boxes of one material share
    one compound body). reflectivity_by_body /
    specular_by_body: material properties indexed by body uid (0 / False for uids that are not
    scene bodies, e.g. the drone). boxes_only: the boxes are the bodies' whole geometry, each an
    axis-aligned box at its world position (envs.scenes.build_scene's scenes), so rays may be cast against the
    box list instead of pybullet (envs.raycast); False (the default) for a scene assembled by hand.
    """

    name: str
    params: dict
    bounds_lo: np.ndarray
    bounds_hi: np.ndarray
    boxes: list[Box]
    body_ids: list[int]
    reflectivity_by_body: np.ndarray
    specular_by_body: np.ndarray
    boxes_only: bool = False
    _box_lo: np.ndarray = field(init=False, repr=False)
    _box_hi: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.bounds_lo = np.asarray(self.bounds_lo, dtype=np.float64).reshape(3)
        self.bounds_hi = np.asarray(self.bounds_hi, dtype=np.float64).reshape(3)
        self._box_lo = np.array([b.lo for b in self.boxes]).reshape(-1, 3)
        self._box_hi = np.array([b.hi for b in self.boxes]).reshape(-1, 3)

    @property
    def size(self) -> np.ndarray:
        """Interior size (3,) [m]."""
        return self.bounds_hi - self.bounds_lo

    def material_of_body(self, body_id: int) -> str | None:
        """Material name of a scene body uid, None if the uid is not a scene body."""
        try:
            return self.boxes[self.body_ids.index(int(body_id))].material
        except ValueError:
            return None

    def is_free(self, points: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """True where a point (..., 3) [m] lies inside the interior shrunk by `margin` [m] and outside
        every box inflated by `margin`. Returns bool (...)."""
        pts = np.asarray(points, dtype=np.float64)
        flat = np.ascontiguousarray(pts.reshape(-1, 3))
        out = np.empty(len(flat), dtype=bool)
        points_free(flat, self.bounds_lo, self.bounds_hi, self._box_lo, self._box_hi, float(margin), out)
        return out.reshape(pts.shape[:-1])

    def segment_free(self, a: np.ndarray, b: np.ndarray, margin: float = 0.0) -> bool:
        """True if the whole segment a -> b (3,) [m] is free with `margin` [m] (exact slab test
        against every inflated box; the interior is convex, so the end points decide the bounds)."""
        a = np.asarray(a, dtype=np.float64).reshape(3)
        b = np.asarray(b, dtype=np.float64).reshape(3)
        if not self.is_free(np.stack([a, b]), margin).all():
            return False
        return not segment_hits_a_box(a, b, self._box_lo, self._box_hi, float(margin))

    def sample_free(self, rng: np.random.Generator, margin: float = 0.0, n: int = 1,
                    z_range: tuple[float, float] | None = None) -> np.ndarray:
        """n points (n, 3) [m] drawn uniformly from the free space with `margin` [m] (rejection
        sampling), at heights within z_range (z_min, z_max) [m] when given; ValueError if that free space
        is (nearly) empty."""
        if n < 1:
            raise ValueError(f"sample_free: n={n} must be >= 1")
        lo = self.bounds_lo + margin
        hi = self.bounds_hi - margin
        if z_range is not None:
            lo[2], hi[2] = max(lo[2], float(z_range[0])), min(hi[2], float(z_range[1]))
        if np.any(hi <= lo):
            raise ValueError(f"sample_free: margin={margin} m and z_range={z_range} leave no interior in scene "
                             f"{self.name!r}")
        out: list[np.ndarray] = []
        count = 0
        batch = max(256, 4 * n)
        for _ in range(200):
            cand = rng.uniform(lo, hi, size=(batch, 3))
            ok = cand[self.is_free(cand, margin)]
            out.append(ok)
            count += len(ok)
            if count >= n:
                return np.concatenate(out)[:n]
        raise ValueError(f"sample_free: found only {count} of {n} free points with margin={margin} m "
                         f"in scene {self.name!r}")
