"""Indoor scenes for the simulated flights: the named builders of rooms of axis-aligned boxes with materials.

Every obstacle, wall, floor and ceiling is an axis-aligned `Box` with a material (envs/materials.py)
and becomes one static pybullet body (baseMass=0). The four real-flight scene types of the TIO-Former
benchmark are modelled (paper, section "Multi-environment evaluation"): `office` (dense non-convex
clutter), `pantry` (reflective tiles and specular surfaces), `corridor` (longitudinal geometric
degeneracy), `meeting_room`; plus `empty_room` (a plain box, for tests and calibration) and `random`
(procedural rooms and furniture).

Conventions: world z up, floor at z = 0, the room centred on the origin in x and y; all sizes in m.
A scene is a pure function of (name, seed, params): the layout is drawn from
`numpy.random.default_rng(seed)` only. The `Box` and `Scene` types and the free-space queries are envs.scene.

The rooms are furnished as such rooms are at the drone's flight heights (0.5-2 m): the office with
cubicle pods (BIFMA panel heights 1.07-1.68 m, desks with monitors, overhead bins), tall storage
(bookcases and cupboards 1.95-2.0 m) along the walls and in islands, structural columns on the aisle grid
and as pilasters, printers, plants and coat stands; every furnished room with doors set back in reveals
behind architraves, and windows in reveals with sills, blinds and radiators; the corridor with doors,
notice boards, fire extinguishers and radiators along its walls and nothing in its free width. Each
dimension's source or estimate is given where it is defined. Reveals reach beyond the interior bounds
(into the walls, which are as thick as their deepest reveal); everything else lies inside them.

Each builder accepts `size=(x, y, z)` (the room interior) and the materials of the shell
(`wall_material`, `floor_material`, `ceiling_material`); `random` also takes `n_furniture` (pieces placed
where they fit; default one per RANDOM_FURNITURE_AREA_M2 of floor, at most 40) and `n_partitions`. An unknown scene, an
unknown parameter or a bad value raises ValueError naming it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import numpy as np
import pybullet as p

from envs.materials import MATERIALS
from envs.scene import Box, Scene

SCENE_NAMES = ("empty_room", "corridor", "office", "pantry", "meeting_room", "random")

WALL_THICKNESS_M = 0.1  # m, shell walls/floor/ceiling; thick enough that no ray tunnels through.
MIN_ROOM_SIDE_M = 0.5  # m, any interior side; a Crazyflie (~0.1 m across) plus margin must fit.
# pybullet's createCollisionShapeArray holds at most 16 child shapes (MAX_COMPOUND_COLLISION_SHAPES in
# SharedMemoryPublic.h); larger groups of one material are split over several compound bodies.
MAX_COMPOUND_BOXES = 16
MAX_ROOM_SIDE_M = 100.0  # m, sanity bound on any side (keeps body sizes and ray lengths sensible).


# ----------------------------------------------------------------------------------------------
# Parameters


_SHELL_KEYS = ("size", "wall_material", "floor_material", "ceiling_material")


@dataclass(frozen=True)
class _SceneSpec:
    builder: Callable[[np.random.Generator, dict], tuple[list[Box], dict]]
    defaults: dict
    min_size: tuple[float, float, float]  # m, smallest interior the furniture layout fits in
    extra_keys: tuple[str, ...] = ()


def _check_size(name: str, size: Any, min_size: tuple[float, float, float]) -> tuple[float, float, float]:
    try:
        s = np.asarray(size, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(f"scene {name!r}: size={size!r} must be three numbers (x, y, z) in m") from None
    if s.shape != (3,) or not np.all(np.isfinite(s)):
        raise ValueError(f"scene {name!r}: size={size!r} must be three finite numbers (x, y, z) in m")
    for axis, v, m in zip("xyz", s, min_size):
        if v < m or v > MAX_ROOM_SIDE_M:
            raise ValueError(f"scene {name!r}: size {axis}={v} m must be in [{m}, {MAX_ROOM_SIDE_M}] m")
    return float(s[0]), float(s[1]), float(s[2])


def _check_int(name: str, key: str, v: Any, lo: int, hi: int) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not lo <= int(v) <= hi:
        raise ValueError(f"scene {name!r}: {key}={v!r} must be an integer in [{lo}, {hi}]")
    return int(v)


# ----------------------------------------------------------------------------------------------
# Building blocks


def _shell(size: tuple[float, float, float], wall: str, floor: str, ceiling: str) -> list[Box]:
    """Floor, ceiling and four walls around the interior [-x/2, x/2] x [-y/2, y/2] x [0, z]."""
    x, y, z = (0.5 * size[0], 0.5 * size[1], size[2])
    t = WALL_THICKNESS_M
    h = 0.5 * t
    return [
        Box((0, 0, -h), (x + t, y + t, h), floor),
        Box((0, 0, z + h), (x + t, y + t, h), ceiling),
        Box((x + h, 0, 0.5 * z), (h, y + t, 0.5 * z), wall),
        Box((-x - h, 0, 0.5 * z), (h, y + t, 0.5 * z), wall),
        Box((0, y + h, 0.5 * z), (x, h, 0.5 * z), wall),
        Box((0, -y - h, 0.5 * z), (x, h, 0.5 * z), wall),
    ]


class _Footprints:
    """Placed floor footprints (x0, y0, x1, y1) [m], for non-overlapping random placement."""

    def __init__(self, size: tuple[float, float, float]):
        self.half = (0.5 * size[0], 0.5 * size[1])
        self.rects: list[tuple[float, float, float, float]] = []

    def free(self, r: tuple[float, float, float, float], clearance: float) -> bool:
        hx, hy = self.half
        if r[0] < -hx or r[1] < -hy or r[2] > hx or r[3] > hy:
            return False
        return all(r[2] + clearance <= q[0] or q[2] + clearance <= r[0]
                   or r[3] + clearance <= q[1] or q[3] + clearance <= r[1] for q in self.rects)

    def add(self, r: tuple[float, float, float, float]) -> None:
        self.rects.append(r)

    def place(self, rng: np.random.Generator, w: float, d: float, clearance: float,
              region: tuple[float, float, float, float] | None = None, tries: int = 60
              ) -> tuple[float, float] | None:
        """Centre (x, y) of a free w x d [m] footprint inside `region` (default: the room), or None."""
        hx, hy = self.half
        x0, y0, x1, y1 = region if region is not None else (-hx, -hy, hx, hy)
        if x1 - x0 < w or y1 - y0 < d:
            return None
        for _ in range(tries):
            cx = rng.uniform(x0 + 0.5 * w, x1 - 0.5 * w)
            cy = rng.uniform(y0 + 0.5 * d, y1 - 0.5 * d)
            r = (cx - 0.5 * w, cy - 0.5 * d, cx + 0.5 * w, cy + 0.5 * d)
            if self.free(r, clearance):
                self.add(r)
                return cx, cy
        return None


def _local_boxes(parts: list[tuple[tuple[float, float, float], tuple[float, float, float], str]],
                 origin: tuple[float, float], rot90: bool) -> list[Box]:
    """Boxes given in a local frame (x, y about `origin`, z absolute), optionally turned 90 deg
    about z (x -> y), which keeps them axis-aligned."""
    out = []
    for (c, he, mat) in parts:
        cx, cy, cz = c
        hx, hy, hz = he
        if rot90:
            cx, cy, hx, hy = -cy, cx, hy, hx
        out.append(Box((origin[0] + cx, origin[1] + cy, cz), (hx, hy, hz), mat))
    return out


def _desk(cx: float, cy: float, top_mat: str = "wood") -> list[tuple]:
    """A 1.4 x 0.7 m desk, top at 0.74 m (EN 527 office desk height ~0.72-0.75 m), two side panels."""
    return [
        ((cx, cy, 0.725), (0.70, 0.35, 0.015), top_mat),
        ((cx - 0.67, cy, 0.355), (0.015, 0.33, 0.355), "grey"),
        ((cx + 0.67, cy, 0.355), (0.015, 0.33, 0.355), "grey"),
    ]


def _office_chair(cx: float, cy: float, facing_y: float) -> list[tuple]:
    """Office chair: seat 0.46 m high (EN 1335 range 0.42-0.53 m), gas column, back on the side
    away from the desk (facing_y = +1: sits facing +y)."""
    return [
        ((cx, cy, 0.45), (0.23, 0.23, 0.04), "fabric"),
        ((cx, cy, 0.2), (0.03, 0.03, 0.2), "black"),
        ((cx, cy - facing_y * 0.22, 0.78), (0.22, 0.025, 0.3), "fabric"),
    ]


def _chair(cx: float, cy: float, facing: np.ndarray) -> list[tuple]:
    """Meeting chair from thin boxes: seat (0.45 m high), backrest, four 3 cm legs. `facing` is the
    unit axis (+-x or +-y) the sitter faces; the backrest is on the opposite edge."""
    fx, fy = float(facing[0]), float(facing[1])
    parts = [((cx, cy, 0.45), (0.22, 0.22, 0.02), "fabric")]
    bx, by = cx - 0.21 * fx, cy - 0.21 * fy
    parts.append(((bx, by, 0.72), (0.22 if fx == 0 else 0.015, 0.22 if fy == 0 else 0.015, 0.25), "fabric"))
    for sx in (-0.19, 0.19):
        for sy in (-0.19, 0.19):
            parts.append(((cx + sx, cy + sy, 0.215), (0.015, 0.015, 0.215), "steel"))
    return parts


def _table(cx: float, cy: float, hx: float, hy: float, top: str = "wood") -> list[tuple]:
    """Table with top at 0.74 m and four 6 cm square legs inset 0.1 m."""
    parts = [((cx, cy, 0.72), (hx, hy, 0.02), top)]
    for sx in (-1, 1):
        for sy in (-1, 1):
            parts.append(((cx + sx * (hx - 0.1), cy + sy * (hy - 0.1), 0.35), (0.03, 0.03, 0.35), "steel"))
    return parts


def _boxes(parts: list[tuple]) -> list[Box]:
    return [Box(c, he, m) for (c, he, m) in parts]


# ----------------------------------------------------------------------------------------------
# Fittings: doors, windows and wall-mounted items, placed along a wall of the room

_SIDES = ("+x", "-x", "+y", "-y")
DOOR_W_M = 0.9  # m, single door leaf width (EN 14351 / US 36 in nominal 0.91 m)
DOOR_H_M = 2.1  # m, door leaf height (EN nominal 2.04-2.1 m; US 84 in = 2.13 m)
ARCHITRAVE_W_M = 0.07  # m, door-frame architrave face width (engineering estimate, 60-90 mm moulding)
ARCHITRAVE_D_M = 0.02  # m, how far the architrave stands proud of the wall (engineering estimate)
DOOR_APPROACH_M = 1.0  # m, floor kept clear in front of a door (its swing, 0.9 m, plus a hand)
SILL_H_M = 0.9  # m, window sill height above the floor (typical office glazing 0.8-1.0 m)
RADIATOR_H_M = (0.15, 0.75)  # m, panel radiator bottom / top: 600 mm panel 150 mm above the floor (EN 442 sizes)
RADIATOR_D_M = (0.04, 0.14)  # m, its depth off the wall: 40 mm brackets, 100 mm type-22 double panel


class _Walls:
    """The four walls of a room: along-wall intervals taken by fittings, and boxes placed on a wall.

    A wall is named by the side of the room it bounds ("+x": the wall at x = +size_x/2). Along-wall
    coordinate u runs along +y on the x walls and along +x on the y walls; depth d is measured from the
    wall's face into the room (negative: into the wall)."""

    def __init__(self, size: tuple[float, float, float], fp: "_Footprints"):
        self.hx, self.hy, self.z = 0.5 * size[0], 0.5 * size[1], size[2]
        self.fp = fp
        self.taken: dict[str, list[tuple[float, float]]] = {s: [] for s in _SIDES}
        # Openings cut through each wall: (u, width, reveal depth, bottom, top) [m]; a door's bottom is 0.
        self.openings: dict[str, list[tuple[float, float, float, float, float]]] = {s: [] for s in _SIDES}

    def length(self, side: str) -> float:
        return 2.0 * (self.hy if side[1] == "x" else self.hx)

    def box(self, side: str, u0: float, u1: float, d0: float, d1: float, z0: float, z1: float, mat: str) -> Box:
        """The box spanning [u0, u1] along the wall, [d0, d1] from its face, [z0, z1] in height [m]."""
        uc, hu, dc, hd = 0.5 * (u0 + u1), 0.5 * (u1 - u0), 0.5 * (d0 + d1), 0.5 * (d1 - d0)
        zc, hz = 0.5 * (z0 + z1), 0.5 * (z1 - z0)
        if side == "+x":
            return Box((self.hx - dc, uc, zc), (hd, hu, hz), mat)
        if side == "-x":
            return Box((-self.hx + dc, uc, zc), (hd, hu, hz), mat)
        if side == "+y":
            return Box((uc, self.hy - dc, zc), (hu, hd, hz), mat)
        return Box((uc, -self.hy + dc, zc), (hu, hd, hz), mat)

    def footprint(self, side: str, u0: float, u1: float, depth: float) -> tuple[float, float, float, float]:
        b = self.box(side, u0, u1, 0.0, depth, 0.0, 1.0, "grey")
        return (float(b.lo[0]), float(b.lo[1]), float(b.hi[0]), float(b.hi[1]))

    def reserve(self, rng: np.random.Generator, side: str, width: float, gap: float, end_clear: float = 0.3,
                depth: float = 0.0, tries: int = 20) -> float | None:
        """Centre u [m] of a free interval `width` wide on `side`, `gap` from other fittings and
        `end_clear` from the corners; its floor strip `depth` deep goes into the footprints. None if full."""
        half = 0.5 * self.length(side)
        lo, hi = -half + end_clear + 0.5 * width, half - end_clear - 0.5 * width
        if hi < lo:
            return None
        for _ in range(tries):
            u = float(rng.uniform(lo, hi))
            a, b = u - 0.5 * width, u + 0.5 * width
            if any(a < q1 + gap and q0 - gap < b for q0, q1 in self.taken[side]):
                continue
            if depth > 0.0:
                r = self.footprint(side, a, b, depth)
                if not self.fp.free(r, 0.0):
                    continue
                self.fp.add(r)
            self.taken[side].append((a, b))
            return u
        return None

    def door(self, rng: np.random.Generator, side: str, depth: float, leaf: str, frame: str,
             width: float = DOOR_W_M) -> list[Box]:
        """A door leaf `depth` [m] back in the wall (its reveal), architrave around the opening, the floor in
        front kept clear. The wall itself is cut around it by `_shell_with_openings`."""
        h = min(DOOR_H_M, self.z - 0.2)
        aw = ARCHITRAVE_W_M
        u = self.reserve(rng, side, width + 2 * aw, 0.3, depth=0.0)
        if u is None:
            return []
        clear = self.footprint(side, u - 0.5 * width, u + 0.5 * width, DOOR_APPROACH_M)
        if not self.fp.free(clear, 0.0):
            self.taken[side].pop()
            return []
        self.fp.add(clear)
        self.openings[side].append((u, width, depth, 0.0, h))
        a, b = u - 0.5 * width, u + 0.5 * width
        boxes = [self.box(side, a, b, -depth - 0.04, -depth, 0.0, h, leaf)]
        ad = ARCHITRAVE_D_M
        boxes.append(self.box(side, a - aw, a, 0.0, ad, 0.0, h + aw, frame))
        boxes.append(self.box(side, b, b + aw, 0.0, ad, 0.0, h + aw, frame))
        boxes.append(self.box(side, a, b, 0.0, ad, h, h + aw, frame))
        return boxes

    def window(self, rng: np.random.Generator, side: str, width: float, blind: str,
               radiator: bool = True) -> list[Box]:
        """A window from the sill to 2.1 m: the pane (specular glass) 0.15-0.3 m back in its reveal (an
        external wall's depth, engineering estimate), a sill board 0.2 m into the room, a blind lowered a
        random share of the glazing, and a panel radiator under it."""
        u = self.reserve(rng, side, width + 0.1, 0.2, depth=0.2)
        if u is None:
            return []
        a, b = u - 0.5 * width, u + 0.5 * width
        head = min(2.1, self.z - 0.2)
        depth = float(rng.uniform(0.15, 0.3))
        self.openings[side].append((u, width, depth, SILL_H_M, head))
        boxes = [self.box(side, a, b, -depth - 0.04, -depth, SILL_H_M, head, "glass"),
                 # sill board 25 mm thick, 0.2 m into the room (timber / stone board, engineering estimate)
                 self.box(side, a - 0.05, b + 0.05, 0.0, 0.2, SILL_H_M - 0.025, SILL_H_M, "white_paint")]
        drop = float(rng.uniform(0.0, 0.9)) * (head - SILL_H_M)
        if drop > 0.05:
            # The blind hangs in the reveal just inside the pane.
            boxes.append(self.box(side, a, b, -depth + 0.01, -depth + 0.03, head - drop, head, blind))
        if radiator:
            boxes.append(self.box(side, a + 0.05, b - 0.05, RADIATOR_D_M[0], RADIATOR_D_M[1],
                                  RADIATOR_H_M[0], RADIATOR_H_M[1], "white_paint"))
        return boxes

    def pilaster(self, side: str, u: float, width: float = 0.4, depth: float = 0.25) -> list[Box]:
        """A structural column engaged in the wall at `u`, `depth` [m] proud (plastered, painted), if free."""
        a, b = u - 0.5 * width, u + 0.5 * width
        half = 0.5 * self.length(side)
        if a < -half + 0.05 or b > half - 0.05 or any(a < q1 + 0.05 and q0 - 0.05 < b for q0, q1 in self.taken[side]):
            return []
        r = self.footprint(side, a, b, depth)
        if not self.fp.free(r, 0.0):
            return []
        self.fp.add(r)
        self.taken[side].append((a, b))
        return [self.box(side, a, b, 0.0, depth, 0.0, self.z, "white_paint")]

    def flat(self, rng: np.random.Generator, side: str, width: float, z0: float, z1: float, depth: float,
             mat: str) -> list[Box]:
        """A flat wall-mounted item (whiteboard, notice board, screen) `depth` [m] proud of the wall."""
        u = self.reserve(rng, side, width, 0.2)
        if u is None:
            return []
        return [self.box(side, u - 0.5 * width, u + 0.5 * width, 0.0, depth, z0, min(z1, self.z - 0.1), mat)]

    def standing(self, rng: np.random.Generator, side: str, width: float, depth: float, height: float, mat: str,
                 gap: float = 0.05) -> list[Box]:
        """A floor-standing item (bookcase, cupboard, printer) `width` x `depth` [m] with its back on the wall."""
        u = self.reserve(rng, side, width, gap, depth=depth)
        if u is None:
            return []
        return [self.box(side, u - 0.5 * width, u + 0.5 * width, 0.0, depth, 0.0, min(height, self.z - 0.3), mat)]


def _shell_with_openings(size: tuple[float, float, float], wall: str, floor: str, ceiling: str, walls: _Walls
                         ) -> list[Box]:
    """The room's floor, ceiling and four walls, each wall cut around its openings (doors, windows): a wall
    with openings is thick enough to hold its deepest reveal plus the leaf or pane, and the floor and
    ceiling reach under it."""
    t = WALL_THICKNESS_M
    thick = {s: max([t] + [o[2] + 0.04 for o in walls.openings[s]]) for s in _SIDES}
    tx, ty = max(thick["+x"], thick["-x"]), max(thick["+y"], thick["-y"])
    x, y, z = walls.hx, walls.hy, walls.z
    out = [Box((0, 0, -0.5 * t), (x + tx, y + ty, 0.5 * t), floor),
           Box((0, 0, z + 0.5 * t), (x + tx, y + ty, 0.5 * t), ceiling)]
    for side in _SIDES:
        # The x walls run past the corners (|u| <= y + t), the y walls between them, as in _shell.
        half = y + t if side[1] == "x" else x
        th = thick[side]
        u0 = -half
        for (u, w, _, z0, z1) in sorted(walls.openings[side]):
            a, b = u - 0.5 * w, u + 0.5 * w
            if a - u0 > 1e-6:
                out.append(walls.box(side, u0, a, -th, 0.0, 0.0, z, wall))
            if z0 > 0.0:
                out.append(walls.box(side, a, b, -th, 0.0, 0.0, z0, wall))
            out.append(walls.box(side, a, b, -th, 0.0, z1, z, wall))
            u0 = b
        if half - u0 > 1e-6:
            out.append(walls.box(side, u0, half, -th, 0.0, 0.0, z, wall))
    return out


def _plant(cx: float, cy: float, height: float, pot: str) -> list[Box]:
    """Floor plant: a 0.35 m pot (0.4 m high) and foliage 0.6 m across up to `height` [m] (office floor
    plants 1.2-1.8 m, engineering estimate). Foliage as wood: green leaves reflect ~0.45-0.55 at 940 nm
    (the near-infrared plateau), wood's 0.5."""
    return [Box((cx, cy, 0.2), (0.175, 0.175, 0.2), pot),
            Box((cx, cy, 0.5 * (0.4 + height)), (0.3, 0.3, 0.5 * (height - 0.4)), "wood")]


def _coat_stand(cx: float, cy: float, coats: bool) -> list[Box]:
    """Coat stand 1.8 m high (catalogue range 1.7-1.85 m): 0.4 m base, 40 mm pole, and hung coats (fabric,
    0.5 m across, 1.0-1.7 m) when `coats`."""
    out = [Box((cx, cy, 0.015), (0.2, 0.2, 0.015), "steel"), Box((cx, cy, 0.9), (0.02, 0.02, 0.87), "black")]
    if coats:
        out.append(Box((cx, cy, 1.35), (0.25, 0.25, 0.35), "fabric"))
    return out


def _monitor(cx: float, cy: float, facing_y: float, top_z: float = 0.74) -> list[tuple]:
    """24 in 16:9 monitor (0.54 x 0.33 m with bezel, 50 mm deep) on its stand, screen bottom 0.1 m above
    the desk top at `top_z` [m] (manufacturer data sheets); black plastic front."""
    return [((cx, cy, top_z + 0.1 + 0.165), (0.27, 0.025, 0.165), "black"),
            ((cx, cy - facing_y * 0.06, top_z + 0.05), (0.12, 0.09, 0.05), "black")]


# m, cubicle panel heights: 42, 54 and 66 in, the nominal range of US systems furniture (BIFMA X5.6 panels)
PANEL_HEIGHTS_M = (1.07, 1.37, 1.68)
PANEL_T_M = 0.07  # m, panel thickness (systems panels 2.5-3 in; engineering estimate)
DESK_W_M, DESK_D_M = 1.6, 0.8  # m, workstation desk top (EN 527-1 common 1600 x 800 mm), top at 0.74 m
BOOKCASE_M = (0.8, 0.3, 2.0)  # m, w x d x h: IKEA BILLY 80 x 28 x 202 cm, rounded
CUPBOARD_M = (1.0, 0.45, 1.95)  # m, steel two-door storage cupboard (catalogue range 1.8-2.0 m high, 0.4-0.47 m deep)
# m, floor-standing A3 multifunction printer on its cabinet (engineering estimate, ~0.6 x 0.7 x 1.1-1.2 m)
PRINTER_M = (0.6, 0.7, 1.15)


def _pod(n: int, panel_h: float, panel: str, rng: np.random.Generator) -> list[tuple]:
    """A cluster of 2 x n cubicle workstations in a local frame (long axis x, centred on 0): desks back
    to back on either side of a spine panel, a side panel between neighbours and at both ends (all
    `panel_h` high), a monitor on each desk, overhead bins on some desks of the tallest panels, chairs
    pulled out a random amount."""
    half_w = 0.5 * n * DESK_W_M
    t = 0.5 * PANEL_T_M
    parts: list[tuple] = [((0.0, 0.0, 0.5 * panel_h), (half_w, t, 0.5 * panel_h), panel)]
    for k in range(n + 1):
        x = -half_w + k * DESK_W_M
        parts.append(((x, 0.0, 0.5 * panel_h), (t, DESK_D_M + t, 0.5 * panel_h), panel))
    for k in range(n):
        x = -half_w + (k + 0.5) * DESK_W_M
        for sy in (-1.0, 1.0):
            y = sy * (t + 0.5 * DESK_D_M)
            parts.append(((x, y, 0.725), (0.5 * DESK_W_M - t, 0.5 * DESK_D_M, 0.015), "wood"))
            parts += _monitor(x + rng.uniform(-0.3, 0.3), sy * (t + 0.2), 0.0)
            if panel_h >= 1.6 and rng.random() < 0.5:
                # Overhead storage bin hung on the spine over the desk: 0.37 m deep, 0.38 m high, its top
                # 0.05 m under the panel's (engineering estimate from systems furniture catalogues).
                parts.append(((x, sy * (t + 0.185), panel_h - 0.24), (0.5 * DESK_W_M - t - 0.05, 0.185, 0.19),
                              panel))
            if rng.random() < 0.85:
                parts += _office_chair(x + rng.uniform(-0.3, 0.3), sy * (t + DESK_D_M + rng.uniform(0.05, 0.25)),
                                       facing_y=-sy)
    return parts


def _storage_island(rng: np.random.Generator, units: int) -> tuple[list[tuple], float, float]:
    """Back-to-back bookcases / cupboards, `units` wide, in a local frame (long axis x). Returns the parts and
    the footprint (w, d) [m]."""
    kind = BOOKCASE_M if rng.random() < 0.5 else CUPBOARD_M
    w, d, h = kind
    mat = str(rng.choice(["wood", "white_paint"])) if kind is BOOKCASE_M else str(rng.choice(["steel", "white_paint"]))
    x0 = -0.5 * units * w
    parts = [((x0 + (k + 0.5) * w, sy * 0.5 * d, 0.5 * h), (0.5 * w, 0.5 * d, 0.5 * h), mat)
             for k in range(units) for sy in (-1.0, 1.0)]
    return parts, units * w, 2 * d


def _furnish_walls(rng: np.random.Generator, walls: _Walls, window_side: str, n_storage: int,
                   extras: bool = True, n_windows: int | None = None) -> list[Box]:
    """Perimeter fittings of an office-type room: windows with sills, radiators and blinds along
    `window_side` (`n_windows`, default one per 2.2 m of wall), and on the other walls bookcases and
    cupboards (in runs), a whiteboard, a printer, a coat stand by the door and plants in the corners.
    Doors are placed before (walls.door)."""
    boxes: list[Box] = []
    wl = walls.length(window_side)
    n_win = max(1, int((wl - 0.6) // 2.2)) if n_windows is None else n_windows
    for _ in range(n_win):
        boxes += walls.window(rng, window_side, float(rng.uniform(1.2, 1.6)),
                              blind=str(rng.choice(["white_paint", "fabric"])))
    others = [s for s in _SIDES if s != window_side]
    for _ in range(n_storage):
        side = others[int(rng.integers(len(others)))]
        w, d, h = BOOKCASE_M if rng.random() < 0.5 else CUPBOARD_M
        units = int(rng.integers(1, 4))
        mat = str(rng.choice(["wood", "white_paint", "steel"]))
        boxes += walls.standing(rng, side, units * w, d, h, mat)
    if extras:
        side = others[int(rng.integers(len(others)))]
        boxes += walls.flat(rng, side, 1.8, 0.9, 2.1, 0.02, "whiteboard")  # 1.8 x 1.2 m board, bottom 0.9 m
        side = others[int(rng.integers(len(others)))]
        boxes += walls.standing(rng, side, PRINTER_M[0], PRINTER_M[1], PRINTER_M[2], "white_paint", gap=0.3)
    # Coat stands by the doors and plants in free corners (0.35 m from both walls).
    for side, ds in walls.openings.items():
        for (u, w, _, z0, _) in ds:
            if z0 > 0.0:
                continue  # a window
            for off in (-1.0, 1.0):
                uc = u + off * (0.5 * w + 0.5)
                b = walls.box(side, uc - 0.3, uc + 0.3, 0.05, 0.65, 0.0, 1.0, "grey")
                c = walls.fp.place(rng, 0.5, 0.5, 0.05, region=(b.lo[0], b.lo[1], b.hi[0], b.hi[1]), tries=4)
                if c is not None:
                    boxes += _coat_stand(c[0], c[1], coats=bool(rng.random() < 0.7))
                    break
    hx, hy = walls.hx, walls.hy
    for sx in (-1.0, 1.0):
        for sy in (-1.0, 1.0):
            if rng.random() < 0.6:
                cx, cy = sx * (hx - 0.35), sy * (hy - 0.35)
                if walls.fp.free((cx - 0.3, cy - 0.3, cx + 0.3, cy + 0.3), 0.0):
                    walls.fp.add((cx - 0.3, cy - 0.3, cx + 0.3, cy + 0.3))
                    boxes += _plant(cx, cy, float(rng.uniform(1.2, 1.8)), str(rng.choice(["grey", "white_paint"])))
    return boxes


def _build_office(rng: np.random.Generator, prm: dict) -> tuple[list[Box], dict]:
    size = prm["size"]
    fp = _Footprints(size)
    walls = _Walls(size, fp)
    hx, z = 0.5 * size[0], size[2]
    boxes: list[Box] = []
    # Workstation pods on a grid in the interior, 0.85 m in from the walls (a storage run and a passage),
    # long axis along x, a 0.5 m chair zone on either side; 1.5 m aisles between pod ends, 0.9 m between the
    # chair zones of two rows.
    inset, gx, gy = 0.85, 1.5, 0.9
    rx, ry = size[0] - 2 * inset, size[1] - 2 * inset
    # Two or three desks per side of a pod, whichever seats more in the room (the seed breaks a tie).
    seats = {k: k * max(1, int((rx + gx) // (k * DESK_W_M + PANEL_T_M + gx))) for k in (2, 3)}
    n = 3 if seats[3] > seats[2] or (seats[3] == seats[2] and rng.random() < 0.5) else 2
    pod_w, pod_d = n * DESK_W_M + PANEL_T_M, 2 * DESK_D_M + PANEL_T_M + 2 * 0.5
    cols = max(1, int((rx + gx) // (pod_w + gx)))
    rows = max(1, int((ry + gy) // (pod_d + gy)))
    sx0 = -0.5 * (cols * pod_w + (cols - 1) * gx)
    sy0 = -0.5 * (rows * pod_d + (rows - 1) * gy)
    aisle_side = {(row, col): bool(rng.integers(2)) for row in range(rows) for col in range(cols)}
    pods: dict[tuple[int, int], tuple[float, float]] = {}
    for row in range(rows):
        for col in range(cols):
            c = (sx0 + col * (pod_w + gx) + 0.5 * pod_w, sy0 + row * (pod_d + gy) + 0.5 * pod_d)
            rect = (c[0] - 0.5 * pod_w, c[1] - 0.5 * pod_d, c[0] + 0.5 * pod_w, c[1] + 0.5 * pod_d)
            if not fp.free(rect, 0.0):
                continue
            if cols * rows > 1 and rng.random() < 0.25:
                # An open cell: a storage island of tall units instead of a pod.
                parts, w, d = _storage_island(rng, int(rng.integers(2, 4)))
                fp.add((c[0] - 0.5 * w, c[1] - 0.5 * d, c[0] + 0.5 * w, c[1] + 0.5 * d))
                boxes += _local_boxes(parts, c, rot90=False)
                continue
            fp.add(rect)
            panel_h = min(float(rng.choice(PANEL_HEIGHTS_M, p=(0.15, 0.4, 0.45))), z - 0.6)
            # Panel finish: fabric tiles, or painted steel / white laminate tiles (systems offer both).
            panel = str(rng.choice(["fabric", "white_paint", "grey"], p=(0.4, 0.5, 0.1)))
            boxes += _local_boxes(_pod(n, panel_h, panel, rng), c, rot90=False)
            pods[(row, col)] = c
    # End-of-run storage: a tall cupboard (CUPBOARD_M, 0.45 m deep) across a pod's end, on one of the two
    # pods each inner aisle separates (the aisle keeps 1.05 m, above the 0.9 m of a secondary aisle) and on
    # outer ends where the passage to the wall stays at least 0.9 m wide.
    core = DESK_D_M + 0.5 * PANEL_T_M
    ends = []
    for (row, col), c in pods.items():
        for end in (-1.0, 1.0):
            nb = (row, col + int(end))
            if nb in pods:
                # Inner aisle: the left pod of the pair takes it with probability 1/2, else the right one.
                if (end > 0) != bool(aisle_side[(row, min(col, nb[1]))]):
                    continue
            ends.append((c, end))
    for c, end in ends:
        x_end = c[0] + end * 0.5 * pod_w
        x_far = x_end + end * CUPBOARD_M[1]
        if hx - abs(x_far) < 0.9 or rng.random() < 0.3:
            continue
        tower = (min(x_end, x_far), c[1] - core, max(x_end, x_far), c[1] + core)
        if fp.free(tower, 0.0):
            fp.add(tower)
            boxes.append(Box((0.5 * (x_end + x_far), c[1], 0.5 * CUPBOARD_M[2]),
                             (0.5 * CUPBOARD_M[1], core, 0.5 * CUPBOARD_M[2]),
                             str(rng.choice(["steel", "white_paint", "wood"]))))
    # Structural columns (0.4 m square, plastered and painted) where the aisles between the pods cross, the
    # column grid of an open-plan floor (7.5-9 m spans leave columns inside rooms this size), then in the
    # free floor up to 1-3 by room size.
    for col in range(1, cols):
        for row in range(1, rows):
            c = (sx0 + col * (pod_w + gx) - 0.5 * gx, sy0 + row * (pod_d + gy) - 0.5 * gy)
            if fp.free((c[0] - 0.2, c[1] - 0.2, c[0] + 0.2, c[1] + 0.2), 0.0):
                fp.add((c[0] - 0.2, c[1] - 0.2, c[0] + 0.2, c[1] + 0.2))
                boxes.append(Box((c[0], c[1], 0.5 * z), (0.2, 0.2, 0.5 * z), "white_paint"))
    for _ in range(min(3, 1 + int(size[0] * size[1] // 40))):
        c = fp.place(rng, 0.4, 0.4, clearance=0.6)
        if c is not None:
            boxes.append(Box((c[0], c[1], 0.5 * z), (0.2, 0.2, 0.5 * z), "concrete"))
    # The column grid continues in the walls: pilasters on the long walls in line with the aisles between
    # pod columns, and on the short walls in line with the aisles between pod rows.
    for col in range(1, cols):
        for side in ("+y", "-y"):
            boxes += walls.pilaster(side, sx0 + col * (pod_w + gx) - 0.5 * gx)
    for row in range(1, rows):
        for side in ("+x", "-x"):
            boxes += walls.pilaster(side, sy0 + row * (pod_d + gy) - 0.5 * gy)
    # Doors, placed once the pods stand, where their approach is free: one on a short wall, one on the
    # long wall opposite the windows (+y), in reveals 0.1-0.25 m deep.
    for side in (str(rng.choice(["-x", "+x"])), "-y"):
        boxes += walls.door(rng, side, float(rng.uniform(0.1, 0.25)), "wood", str(rng.choice(["wood", "white_paint"])))
    boxes += _furnish_walls(rng, walls, "+y", n_storage=int(rng.integers(4, 8)))
    # The floor the pods leave: storage islands, free-standing screens and plants, tried once per 5 m^2 of
    # room (engineering estimate), each 0.7 m clear of the rest so the aisles stay flyable.
    for _ in range(int(size[0] * size[1] // 5.0)):
        kind = rng.choice(["storage", "screen", "plant"], p=(0.5, 0.3, 0.2))
        rot = bool(rng.integers(2))
        if kind == "storage":
            parts, w, d = _storage_island(rng, int(rng.integers(1, 3)))
            c = fp.place(rng, *((d, w) if rot else (w, d)), clearance=0.7)
            if c is not None:
                boxes += _local_boxes(parts, c, rot90=rot)
        elif kind == "screen":
            length = float(rng.uniform(1.2, 1.8))
            w, d = (PANEL_T_M, length) if rot else (length, PANEL_T_M)
            c = fp.place(rng, w, d, clearance=0.7)
            if c is not None:
                h = min(float(rng.choice(PANEL_HEIGHTS_M)), z - 0.6)
                boxes.append(Box((c[0], c[1], 0.5 * h), (0.5 * w, 0.5 * d, 0.5 * h),
                                 str(rng.choice(["fabric", "white_paint"]))))
        else:
            c = fp.place(rng, 0.6, 0.6, clearance=0.7)
            if c is not None:
                boxes += _plant(c[0], c[1], float(rng.uniform(1.2, 1.8)), "grey")
    shell = _shell_with_openings(size, prm["wall_material"], prm["floor_material"], prm["ceiling_material"], walls)
    return shell + boxes, {}


# ----------------------------------------------------------------------------------------------
# Scene builders: (rng, resolved params) -> (boxes, extra resolved params)


def _build_empty_room(rng: np.random.Generator, prm: dict) -> tuple[list[Box], dict]:
    return _shell(prm["size"], prm["wall_material"], prm["floor_material"], prm["ceiling_material"]), {}


def _build_corridor(rng: np.random.Generator, prm: dict) -> tuple[list[Box], dict]:
    # Long axis x. Along the two long walls what an office corridor carries: doors to the rooms every
    # 3-5 m (an office module), set back in reveals 0.15-0.35 m deep (the wall plus the alcove that keeps
    # a swinging leaf out of the escape route), radiators, notice boards and fire extinguishers; at the
    # ends a double door and a window. Nothing stands in the free width: seen from its middle, the
    # corridor stays translation-invariant along x but where a reveal or an end is in view (the
    # paper's "longitudinal geometric degeneracy").
    size = prm["size"]
    fp = _Footprints(size)
    walls = _Walls(size, fp)
    boxes: list[Box] = []
    for side in ("+y", "-y"):
        for _ in range(max(0, int(size[0] // 4.0))):
            boxes += walls.door(rng, side, float(rng.uniform(0.15, 0.35)), "wood",
                                str(rng.choice(["wood", "white_paint", "steel"])))
    if size[1] >= DOOR_W_M * 2 + 0.8:
        boxes += walls.door(rng, "+x", 0.1, "wood", "steel", width=min(1.8, size[1] - 0.8))  # double fire door
    boxes += walls.window(rng, "-x", min(1.2, size[1] - 0.4), blind="fabric", radiator=True)
    for _ in range(max(1, int(size[0] // 8.0))):
        side = str(rng.choice(["+y", "-y"]))
        # Cork notice board 1.2 x 0.9 m, bottom 1.0 m, 20 mm proud (cork as wood: ~0.5 at 940 nm, estimate).
        boxes += walls.flat(rng, side, 1.2, 1.0, 1.9, 0.02, "wood")
        side = str(rng.choice(["+y", "-y"]))
        # Fire extinguisher on its bracket: 6 kg cylinder 0.18 m across, 0.6 m high, handle at ~1.1 m
        # (EN 3 / BS 5306-8: handle about 1 m above the floor), 0.05 m off the wall; red paint as steel.
        u = walls.reserve(rng, side, 0.2, 0.3)
        if u is not None:
            boxes.append(walls.box(side, u - 0.09, u + 0.09, 0.05, 0.23, 0.45, 1.05, "steel"))
        side = str(rng.choice(["+y", "-y"]))
        w = float(rng.uniform(0.8, 1.4))
        u = walls.reserve(rng, side, w, 0.3, depth=RADIATOR_D_M[1])
        if u is not None:
            boxes.append(walls.box(side, u - 0.5 * w, u + 0.5 * w, RADIATOR_D_M[0], RADIATOR_D_M[1],
                                   RADIATOR_H_M[0], RADIATOR_H_M[1], "white_paint"))
    shell = _shell_with_openings(size, prm["wall_material"], prm["floor_material"], prm["ceiling_material"], walls)
    return shell + boxes, {}


def _build_pantry(rng: np.random.Generator, prm: dict) -> tuple[list[Box], dict]:
    size = prm["size"]
    boxes = _shell(size, prm["wall_material"], prm["floor_material"], prm["ceiling_material"])
    hx, hy, z = 0.5 * size[0], 0.5 * size[1], size[2]
    # Kitchen run along the -y wall: base units 0.6 m deep, 0.86 m high, worktop 0.04 m (top at
    # 0.9 m, the usual kitchen worktop height), wall units 0.35 m deep from 1.45 m to 2.15 m.
    run = min(size[0] - 1.4, 3.6)
    x0 = -hx + rng.uniform(0.0, size[0] - run - 0.8)
    boxes.append(Box((x0 + 0.5 * run, -hy + 0.3, 0.43), (0.5 * run, 0.3, 0.43), "white_paint"))
    boxes.append(Box((x0 + 0.5 * run, -hy + 0.31, 0.88), (0.5 * run, 0.31, 0.02), "grey"))
    top = min(2.15, z - 0.05)
    boxes.append(Box((x0 + 0.5 * run, -hy + 0.175, 0.5 * (1.45 + top)), (0.5 * run, 0.175, 0.5 * (top - 1.45)),
                     "white_paint"))
    # Appliances on the worktop: black microwave and coffee machine.
    mx = x0 + rng.uniform(0.3, run - 0.3)
    boxes.append(Box((mx, -hy + 0.25, 0.9 + 0.15), (0.25, 0.18, 0.15), "black"))
    cx = x0 + (0.3 if mx > x0 + 0.5 * run else run - 0.3)
    boxes.append(Box((cx, -hy + 0.2, 0.9 + 0.2), (0.15, 0.15, 0.2), "black"))
    # Fridge (steel, 0.7 x 0.7 x 1.8 m) right of the run.
    fx = x0 + run + 0.4
    boxes.append(Box((fx, -hy + 0.35, 0.9), (0.35, 0.35, min(0.9, 0.5 * z - 0.05)), "steel"))
    # A mirror on the +x wall and a glass panel (glazed door / partition) on the +y wall, both
    # specular: they return only near normal incidence.
    mh = min(0.9, z - 1.2)
    my = rng.uniform(-0.3, 0.3) * size[1]
    boxes.append(Box((hx - 0.005, my, 1.0 + 0.5 * mh), (0.005, min(0.6, 0.3 * size[1]), 0.5 * mh), "mirror"))
    gx = rng.uniform(-0.25, 0.25) * size[0]
    gh = min(2.1, z - 0.1)
    boxes.append(Box((gx, hy - 0.01, 0.5 * gh), (min(0.9, 0.25 * size[0]), 0.01, 0.5 * gh), "glass"))
    # Island / small table with a glass top in the middle of the free floor.
    free_y0 = -hy + 0.6 + 0.9  # aisle in front of the kitchen run
    if hy - 0.9 - free_y0 >= 0.7:
        ty = rng.uniform(free_y0 + 0.35, hy - 0.9 - 0.35)
        tx = rng.uniform(-0.2, 0.2) * size[0]
        boxes += _boxes(_table(tx, ty, 0.6, 0.35, top="glass"))
    return boxes, {}


def _build_meeting_room(rng: np.random.Generator, prm: dict) -> tuple[list[Box], dict]:
    size = prm["size"]
    fp = _Footprints(size)
    walls = _Walls(size, fp)
    hx, hy, z = 0.5 * size[0], 0.5 * size[1], size[2]
    boxes: list[Box] = []
    boxes += walls.door(rng, "+y", float(rng.uniform(0.1, 0.25)), "wood", str(rng.choice(["wood", "white_paint"])))
    # Big table along x, leaving a 1.3 m walkway + chair zone on every side.
    thx = min(2.0, hx - 1.3)
    thy = min(0.6, hy - 1.3)
    tx = rng.uniform(-0.1, 0.1)
    ty = rng.uniform(-0.1, 0.1)
    boxes += _boxes(_table(tx, ty, thx, thy))
    fp.add((tx - thx - 0.7, ty - thy - 0.7, tx + thx + 0.7, ty + thy + 0.7))
    # Chairs along both long sides, 0.7 m pitch (typical meeting-chair spacing), and one at each head.
    n_side = max(1, int(2 * thx / 0.7))
    xs = tx + (np.arange(n_side) - 0.5 * (n_side - 1)) * (2 * thx / n_side)
    for sy in (-1.0, 1.0):
        for x in xs:
            pull = rng.uniform(0.0, 0.15)
            boxes += _boxes(_chair(float(x + rng.uniform(-0.05, 0.05)), ty + sy * (thy + 0.2 + pull),
                                   np.array([0.0, -sy])))
    for sx in (-1.0, 1.0):
        boxes += _boxes(_chair(tx + sx * (thx + 0.3 + rng.uniform(0.0, 0.1)), ty, np.array([-sx, 0.0])))
    # Whiteboard (2.4 x 1.2 m, the largest common catalogue size, bottom 0.9 m) on the -x wall, a 65 in screen (1.45 x 0.83 m, 60 mm deep with
    # its mount; manufacturer data) on the +x wall with a low credenza under it, windows along -y.
    wb_h = min(1.2, z - 1.1)
    boxes += walls.flat(rng, "-x", min(2.4, size[1] - 1.0), 0.9, 0.9 + wb_h, 0.02, "whiteboard")
    tv_h = min(0.83, z - 1.3)
    boxes += walls.flat(rng, "+x", min(1.45, size[1] - 1.0), 1.0, 1.0 + tv_h, 0.06, "black")
    cw = min(1.6, size[1] - 2.0)
    boxes += walls.standing(rng, "+x", cw, 0.45, 0.75, "wood", gap=0.0) if cw > 0.5 else []
    # A flip chart on its easel (0.7 m wide pad up to 1.9 m, engineering estimate) in a free corner zone.
    c = fp.place(rng, 0.7, 0.6, clearance=0.4)
    if c is not None:
        boxes.append(Box((c[0], c[1], 1.4), (0.35, 0.02, 0.5), "white_paint"))
        boxes.append(Box((c[0], c[1], 0.45), (0.02, 0.02, 0.45), "steel"))
    # One window: meeting rooms often sit inside the floor plate with a single outside window or none.
    boxes += _furnish_walls(rng, walls, "-y", n_storage=int(rng.integers(2, 5)), extras=False, n_windows=1)
    shell = _shell_with_openings(size, prm["wall_material"], prm["floor_material"], prm["ceiling_material"], walls)
    return shell + boxes, {}


_RANDOM_WALLS = ("white_paint", "grey", "concrete", "tile", "wood")
# Interior walls are mostly painted in light colours (engineering estimate); the ST grey target's 17 % is rare.
_RANDOM_WALLS_P = (0.5, 0.05, 0.15, 0.15, 0.15)
_RANDOM_FLOORS = ("floor", "carpet", "concrete", "tile", "wood")
_RANDOM_FURNITURE = ("wood", "steel", "white_paint", "grey", "fabric", "black", "glass", "mirror")
_RANDOM_FURNITURE_P = (0.25, 0.2, 0.15, 0.15, 0.12, 0.05, 0.04, 0.04)
# Kinds of furniture of the random rooms and their odds.
_RANDOM_KINDS = ("pod", "island", "desk", "table", "cabinet", "bookcase", "panel", "plant", "coat_stand", "printer",
                 "pillar", "crate")
_RANDOM_KINDS_P = (0.1, 0.12, 0.12, 0.06, 0.1, 0.1, 0.14, 0.1, 0.04, 0.03, 0.03, 0.06)
RANDOM_FURNITURE_AREA_M2 = 3.0  # m^2 of floor per piece by default (a furnished office: 2-4 m^2, estimate)


def _build_random(rng: np.random.Generator, prm: dict) -> tuple[list[Box], dict]:
    size = prm["size"]
    fp = _Footprints(size)
    walls = _Walls(size, fp)
    hx, hy, z = 0.5 * size[0], 0.5 * size[1], size[2]
    boxes: list[Box] = []
    # Partition walls across x, each with a doorway (0.9-1.4 m wide, 2.1 m high or less), so the
    # interior becomes a suite of rooms. Each sub-room is kept >= 2 m long.
    n_part = min(prm["n_partitions"], int(size[0] // 2.0) - 1) if size[0] >= 4.0 else 0
    cuts = np.sort(rng.uniform(-hx + 2.0, hx - 2.0, size=max(n_part, 0)))
    placed_x: list[float] = []
    for xc in cuts:
        if any(abs(xc - q) < 2.0 for q in placed_x):
            continue
        placed_x.append(float(xc))
        door_w = rng.uniform(0.9, min(1.4, size[1] - 0.4))
        door_c = rng.uniform(-hy + 0.2 + 0.5 * door_w, hy - 0.2 - 0.5 * door_w)
        door_h = min(2.1, z - 0.2)
        mat = prm["wall_material"]
        y_lo, y_hi = door_c - 0.5 * door_w, door_c + 0.5 * door_w
        if y_lo + hy > 1e-3:
            boxes.append(Box((xc, 0.5 * (-hy + y_lo), 0.5 * z), (0.05, 0.5 * (y_lo + hy), 0.5 * z), mat))
        if hy - y_hi > 1e-3:
            boxes.append(Box((xc, 0.5 * (y_hi + hy), 0.5 * z), (0.05, 0.5 * (hy - y_hi), 0.5 * z), mat))
        boxes.append(Box((xc, door_c, 0.5 * (door_h + z)), (0.05, 0.5 * door_w, 0.5 * (z - door_h)), mat))
        fp.add((xc - 0.05, -hy, xc + 0.05, y_lo))
        fp.add((xc - 0.05, y_hi, xc + 0.05, hy))
        fp.add((xc - 0.8, y_lo, xc + 0.8, y_hi))  # keep the doorway approach clear
        for side in ("+y", "-y"):
            walls.taken[side].append((float(xc) - 0.1, float(xc) + 0.1))
    # A door or two in reveals, windows along one wall.
    for _ in range(int(rng.integers(1, 3))):
        boxes += walls.door(rng, str(rng.choice(_SIDES)), float(rng.uniform(0.1, 0.25)), "wood",
                            str(rng.choice(["wood", "white_paint", "steel"])))
    boxes += _furnish_walls(rng, walls, str(rng.choice(_SIDES)), n_storage=0, extras=False)
    # Pieces are drawn until n_furniture stand or 4 x n_furniture draws are spent (a full room).
    placed = 0
    for _ in range(4 * prm["n_furniture"]):
        if placed >= prm["n_furniture"]:
            break
        n_before = len(boxes)
        kind = rng.choice(_RANDOM_KINDS, p=_RANDOM_KINDS_P)
        mat = str(rng.choice(_RANDOM_FURNITURE, p=_RANDOM_FURNITURE_P))
        rot = bool(rng.integers(2))
        if kind == "pod":
            # A cluster of 2 x 1 or 2 x 2 cubicles (as in the office), its long axis along x or y.
            n = int(rng.integers(1, 3))
            w, d = n * DESK_W_M + PANEL_T_M, 2 * DESK_D_M + PANEL_T_M + 2 * 0.5
            c = fp.place(rng, *((d, w) if rot else (w, d)), clearance=0.6)
            if c is not None:
                panel_h = min(float(rng.choice(PANEL_HEIGHTS_M)), z - 0.6)
                boxes += _local_boxes(_pod(n, panel_h, str(rng.choice(["fabric", "white_paint", "grey"])), rng),
                                      c, rot90=rot)
        elif kind == "island":
            parts, w, d = _storage_island(rng, int(rng.integers(1, 4)))
            c = fp.place(rng, *((d, w) if rot else (w, d)), clearance=0.7)
            if c is not None:
                boxes += _local_boxes(parts, c, rot90=rot)
        elif kind == "desk":
            # A workstation: desk, monitor, chair, in a 1.6 x 1.4 m footprint (desk plus chair zone).
            c = fp.place(rng, *((1.4, 1.6) if rot else (1.6, 1.4)), clearance=0.5)
            if c is not None:
                parts = _desk(0.0, 0.35) + _monitor(0.0, 0.55, 1.0) + _office_chair(0.0, -0.3, facing_y=1.0)
                boxes += _local_boxes(parts, c, rot90=rot)
        elif kind == "table":
            w, d = rng.uniform(0.8, 2.0), rng.uniform(0.6, 1.0)
            c = fp.place(rng, w, d, clearance=0.6)
            if c is not None:
                h = min(rng.uniform(0.7, 0.8), z - 0.4)
                boxes.append(Box((c[0], c[1], h - 0.015), (0.5 * w, 0.5 * d, 0.015), mat))
                for sx in (-1, 1):
                    boxes.append(Box((c[0] + sx * (0.5 * w - 0.02), c[1], 0.5 * (h - 0.03)),
                                     (0.02, 0.5 * d - 0.02, 0.5 * (h - 0.03)), "grey"))
        elif kind in ("cabinet", "bookcase", "printer"):
            w, dd, h = (CUPBOARD_M if kind == "cabinet" else BOOKCASE_M if kind == "bookcase" else PRINTER_M)
            units = int(rng.integers(1, 4)) if kind != "printer" else 1
            side = str(rng.choice(_SIDES))
            boxes += walls.standing(rng, side, units * w, dd, h, "white_paint" if kind == "printer" else mat,
                                    gap=0.3)
        elif kind == "panel":
            # A free-standing partition screen, 1.2-1.8 m long.
            length = float(rng.uniform(1.2, 1.8))
            w, d = (PANEL_T_M, length) if rot else (length, PANEL_T_M)
            c = fp.place(rng, w, d, clearance=0.8)
            if c is not None:
                h = min(float(rng.choice(PANEL_HEIGHTS_M)), z - 0.6)
                boxes.append(Box((c[0], c[1], 0.5 * h), (0.5 * w, 0.5 * d, 0.5 * h),
                                 str(rng.choice(["fabric", "white_paint", "grey", "wood"]))))
        elif kind == "plant":
            c = fp.place(rng, 0.6, 0.6, clearance=0.5)
            if c is not None:
                boxes += _plant(c[0], c[1], min(float(rng.uniform(1.2, 1.8)), z - 0.6), "grey")
        elif kind == "coat_stand":
            c = fp.place(rng, 0.5, 0.5, clearance=0.5)
            if c is not None:
                boxes += _coat_stand(c[0], c[1], coats=bool(rng.random() < 0.7))
        elif kind == "pillar":
            s = rng.uniform(0.25, 0.5)
            c = fp.place(rng, s, s, clearance=0.8)
            if c is not None:
                boxes.append(Box((c[0], c[1], 0.5 * z), (0.5 * s, 0.5 * s, 0.5 * z), "concrete"))
        else:
            s = rng.uniform(0.3, 0.8, size=3)
            s[2] = min(s[2], z - 0.4)
            c = fp.place(rng, s[0], s[1], clearance=0.6)
            if c is not None:
                boxes.append(Box((c[0], c[1], 0.5 * s[2]), 0.5 * s, mat))
        placed += len(boxes) > n_before
    shell = _shell_with_openings(size, prm["wall_material"], prm["floor_material"], prm["ceiling_material"], walls)
    return shell + boxes, {}


_SPECS: dict[str, _SceneSpec] = {
    "empty_room": _SceneSpec(_build_empty_room, dict(size=(6.0, 6.0, 3.0), wall_material="white_paint",
                             floor_material="floor", ceiling_material="ceiling_tile"),
                             (MIN_ROOM_SIDE_M,) * 3),
    "corridor": _SceneSpec(_build_corridor, dict(size=(20.0, 2.0, 2.6), wall_material="white_paint",
                           floor_material="floor", ceiling_material="ceiling_tile"),
                           (MIN_ROOM_SIDE_M,) * 3),
    "office": _SceneSpec(_build_office, dict(size=(10.0, 8.0, 2.8), wall_material="white_paint",
                         floor_material="carpet", ceiling_material="ceiling_tile"), (4.0, 4.0, 2.2)),
    "pantry": _SceneSpec(_build_pantry, dict(size=(5.0, 4.0, 2.6), wall_material="tile",
                         floor_material="tile", ceiling_material="ceiling_tile"), (3.0, 3.0, 2.2)),
    "meeting_room": _SceneSpec(_build_meeting_room, dict(size=(7.0, 5.0, 2.8), wall_material="white_paint",
                               floor_material="carpet", ceiling_material="ceiling_tile"), (4.0, 3.6, 2.2)),
    "random": _SceneSpec(_build_random, dict(size=None, wall_material=None, floor_material=None,
                         ceiling_material="ceiling_tile", n_furniture=None, n_partitions=1),
                         (3.0, 3.0, 2.2), extra_keys=("n_furniture", "n_partitions")),
}


def _resolve_params(name: str, rng: np.random.Generator, params: dict) -> dict:
    spec = _SPECS[name]
    allowed = _SHELL_KEYS + spec.extra_keys
    unknown = sorted(set(params) - set(allowed))
    if unknown:
        raise ValueError(f"scene {name!r}: unknown parameter(s) {unknown}; allowed: {list(allowed)}")
    prm = dict(spec.defaults)
    prm.update(params)
    if name == "random":
        # Drawn first and in a fixed order, so the same seed gives the same room whatever is overridden.
        drawn_size = (rng.uniform(4.0, 12.0), rng.uniform(4.0, 10.0), rng.uniform(2.4, 3.2))
        drawn_wall = str(rng.choice(_RANDOM_WALLS, p=_RANDOM_WALLS_P))
        drawn_floor = str(rng.choice(_RANDOM_FLOORS))
        if prm["size"] is None:
            prm["size"] = drawn_size
        if prm["wall_material"] is None:
            prm["wall_material"] = drawn_wall
        if prm["floor_material"] is None:
            prm["floor_material"] = drawn_floor
        if prm["n_furniture"] is None:
            prm["n_furniture"] = min(40, int(round(prm["size"][0] * prm["size"][1] / RANDOM_FURNITURE_AREA_M2)))
        prm["n_furniture"] = _check_int(name, "n_furniture", prm["n_furniture"], 0, 40)
        prm["n_partitions"] = _check_int(name, "n_partitions", prm["n_partitions"], 0, 4)
    prm["size"] = _check_size(name, prm["size"], spec.min_size)
    for key in ("wall_material", "floor_material", "ceiling_material"):
        if prm[key] not in MATERIALS:
            raise ValueError(f"scene {name!r}: {key}={prm[key]!r} is not a material; "
                             f"expected one of {sorted(MATERIALS)}")
    return prm


def build_scene(name: str, client_id: int, seed: int, **params: Any) -> Scene:
    """Build scene `name` (one of SCENE_NAMES) into pybullet client `client_id`, laid out from
    `seed` (a non-negative int), with the builder's parameters (module docstring) as keywords.
    One static compound body per material. Returns the Scene; ValueError on an unknown name or bad parameter."""
    if name not in _SPECS:
        raise ValueError(f"unknown scene {name!r}; expected one of {list(SCENE_NAMES)}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"scene {name!r}: seed={seed!r} must be a non-negative integer")
    rng = np.random.default_rng(int(seed))
    prm = _resolve_params(name, rng, params)
    boxes, extra = _SPECS[name].builder(rng, prm)
    prm.update(extra)
    size = prm["size"]
    bounds_lo = np.array([-0.5 * size[0], -0.5 * size[1], 0.0])
    bounds_hi = np.array([0.5 * size[0], 0.5 * size[1], size[2]])

    # One static compound body per material: bullet's step cost grows with the number of collision
    # objects (40 us per 600 Hz step for 91 single-box bodies against 10 us for 6, measured), and the
    # ToF model needs only the material of what a ray hits.
    body_ids = [-1] * len(boxes)
    for material in sorted({box.material for box in boxes}):
        members = [i for i, box in enumerate(boxes) if box.material == material]
        for start in range(0, len(members), MAX_COMPOUND_BOXES):
            chunk = members[start:start + MAX_COMPOUND_BOXES]
            kwargs = dict(shapeTypes=[p.GEOM_BOX] * len(chunk),
                          halfExtents=[boxes[i].half_extents.tolist() for i in chunk], physicsClientId=client_id)
            frames = [boxes[i].center.tolist() for i in chunk]
            col = p.createCollisionShapeArray(collisionFramePositions=frames, **kwargs)
            vis = p.createVisualShapeArray(visualFramePositions=frames, **kwargs)
            uid = p.createMultiBody(baseMass=0.0, baseCollisionShapeIndex=col, baseVisualShapeIndex=vis,
                                    basePosition=[0.0, 0.0, 0.0], physicsClientId=client_id)
            if uid < 0:
                raise RuntimeError(f"pybullet createMultiBody failed for scene {name!r} (client {client_id})")
            p.changeVisualShape(uid, -1, rgbaColor=list(MATERIALS[material].rgba), physicsClientId=client_id)
            for i in chunk:
                body_ids[i] = int(uid)

    n = max(body_ids) + 1
    refl = np.zeros(n, dtype=np.float64)
    spec = np.zeros(n, dtype=bool)
    for uid, box in zip(body_ids, boxes):
        refl[uid] = MATERIALS[box.material].reflectivity
        spec[uid] = MATERIALS[box.material].specular
    json_params = {k: (list(v) if isinstance(v, tuple) else v) for k, v in prm.items()}
    return Scene(name=name, params=json_params, bounds_lo=bounds_lo, bounds_hi=bounds_hi, boxes=boxes,
                 body_ids=body_ids, reflectivity_by_body=refl, specular_by_body=spec, boxes_only=True)
