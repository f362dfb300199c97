"""Scenes: every name builds, is reproducible from its seed, carries materials, answers free-space
queries in numpy, and rejects bad parameters."""

from __future__ import annotations

import json

import numpy as np
import pybullet as p
import pytest

from envs.materials import MATERIALS, Material, get_material
from envs.scene import Box
from envs.scenes import RANDOM_FURNITURE_AREA_M2, SCENE_NAMES, WALL_THICKNESS_M, build_scene
from policies.trajectories import make_trajectory


def _layout(scene):
    return [(b.center.round(9).tolist(), b.half_extents.round(9).tolist(), b.material) for b in scene.boxes]


def _interior(scene):
    """Boxes that are furniture (not the shell): their centres lie inside the room."""
    return [b for b in scene.boxes
            if np.all(b.center > scene.bounds_lo) and np.all(b.center < scene.bounds_hi)]


def test_material_palette_has_the_datasheet_targets():
    assert MATERIALS["white_paint"].reflectivity == 0.88
    assert MATERIALS["grey"].reflectivity == 0.17
    assert MATERIALS["glass"].specular and MATERIALS["mirror"].specular
    assert not MATERIALS["tile"].specular and MATERIALS["tile"].reflectivity > 0.6
    assert MATERIALS["black"].reflectivity <= 0.03
    for key in ("wood", "concrete", "floor", "fabric"):
        assert 0.0 < MATERIALS[key].reflectivity < 1.0
    with pytest.raises(ValueError, match="reflectivity"):
        Material("x", 1.5, False, (1, 1, 1, 1))
    with pytest.raises(ValueError, match="unknown material"):
        get_material("unobtainium")


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_scene_builds_with_a_material_on_every_body(pb_client, name):
    scene = build_scene(name, pb_client, seed=4)
    assert scene.name == name
    # Static compound bodies of one material each, at most 16 boxes per body.
    assert len(scene.body_ids) == len(scene.boxes)
    assert len(set(scene.body_ids)) == p.getNumBodies(physicsClientId=pb_client)
    for uid in set(scene.body_ids):
        members = [b for b, u in zip(scene.boxes, scene.body_ids) if u == uid]
        assert len({b.material for b in members}) == 1 and len(members) <= 16
    json.dumps(scene.params)
    probe_shape = p.createCollisionShape(p.GEOM_SPHERE, radius=0.002, physicsClientId=pb_client)
    probe = p.createMultiBody(0.0, probe_shape, physicsClientId=pb_client)
    for uid, box in zip(scene.body_ids, scene.boxes):
        mat = MATERIALS[box.material]
        assert scene.reflectivity_by_body[uid] == mat.reflectivity
        assert scene.specular_by_body[uid] == mat.specular
        assert scene.material_of_body(uid) == box.material
        assert p.getDynamicsInfo(uid, -1, physicsClientId=pb_client)[0] == 0.0
        # The body is solid at the box's centre: a tiny probe there touches it.
        p.resetBasePositionAndOrientation(probe, box.center.tolist(), [0, 0, 0, 1], physicsClientId=pb_client)
        assert p.getClosestPoints(probe, uid, 0.0, physicsClientId=pb_client), (box, uid)
    p.removeBody(probe, physicsClientId=pb_client)
    assert scene.bounds_lo[2] == 0.0
    # Floor, ceiling and walls are boxes too: the shell encloses the interior on all six sides.
    lo, hi = scene.bounds_lo, scene.bounds_hi
    assert any(abs(b.hi[2] - 0.0) < 1e-9 for b in scene.boxes)
    assert any(abs(b.lo[2] - hi[2]) < 1e-9 for b in scene.boxes)
    for axis in (0, 1):
        assert any(abs(b.hi[axis] - lo[axis]) < 1e-9 for b in scene.boxes)
        assert any(abs(b.lo[axis] - hi[axis]) < 1e-9 for b in scene.boxes)
    # Some free flying space with the trajectory margin.
    pts = scene.sample_free(np.random.default_rng(0), 0.3, n=50)
    assert scene.is_free(pts, 0.3).all()


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_scene_is_reproducible_from_its_seed(name):
    a, b = p.connect(p.DIRECT), p.connect(p.DIRECT)
    try:
        s1, s2 = build_scene(name, a, seed=11), build_scene(name, b, seed=11)
        assert _layout(s1) == _layout(s2) and s1.params == s2.params
        if name in ("office", "pantry", "meeting_room", "random"):
            p.resetSimulation(physicsClientId=b)
            assert _layout(build_scene(name, b, seed=12)) != _layout(s1)
    finally:
        p.disconnect(physicsClientId=a)
        p.disconnect(physicsClientId=b)


def test_empty_room_is_the_requested_box(pb_client):
    scene = build_scene("empty_room", pb_client, seed=0, size=(4.0, 5.0, 2.5))
    np.testing.assert_allclose(scene.bounds_lo, [-2.0, -2.5, 0.0])
    np.testing.assert_allclose(scene.bounds_hi, [2.0, 2.5, 2.5])
    assert len(scene.boxes) == 6 and _interior(scene) == []
    p.resetSimulation(physicsClientId=pb_client)
    default = build_scene("empty_room", pb_client, seed=0)
    np.testing.assert_allclose(default.size, [6.0, 6.0, 3.0])


def test_corridor_is_long_narrow_and_keeps_its_free_width(pb_client):
    scene = build_scene("corridor", pb_client, seed=0)
    sx, sy, sz = scene.size
    assert sx >= 5 * sy
    # Doors in reveals, frames, boards, extinguishers and radiators line the long walls; nothing stands in
    # the free width, so the lateral views keep the corridor's longitudinal degeneracy between its features.
    fittings = _interior(scene)
    assert len(fittings) >= 10
    hy = 0.5 * sy
    for b in fittings:
        assert b.lo[1] >= hy - 0.25 or b.hi[1] <= -hy + 0.25 or abs(b.center[0]) >= 0.5 * sx - 0.25, b
    # Door leaves sit back in the walls (their reveals), beyond the interior.
    leaves = [b for b in scene.boxes if b.material == "wood" and (b.lo[1] >= hy + 0.1 or b.hi[1] <= -hy - 0.1)]
    assert len(leaves) >= 4


def test_pantry_has_specular_and_tile_surfaces(pb_client):
    mats = {b.material for b in build_scene("pantry", pb_client, seed=0).boxes}
    assert {"tile", "glass", "mirror"} <= mats


def test_meeting_room_has_a_table_and_thin_box_chairs(pb_client):
    scene = build_scene("meeting_room", pb_client, seed=0)
    legs = [b for b in _interior(scene) if b.half_extents[0] <= 0.02 and b.half_extents[1] <= 0.02]
    assert len(legs) >= 4 * 6  # at least six chairs on four legs
    tops = [b for b in _interior(scene) if b.half_extents[0] >= 1.0 and b.half_extents[2] <= 0.03]
    assert len(tops) == 1


def test_office_is_cluttered(pb_client):
    scene = build_scene("office", pb_client, seed=0)
    furniture = _interior(scene)
    assert len(furniture) >= 40
    assert {"wood", "fabric", "concrete"} <= {b.material for b in furniture}


def test_is_free_rejects_furniture_and_outside_points(pb_client):
    scene = build_scene("office", pb_client, seed=2)
    furniture = _interior(scene)
    centres = np.array([b.center for b in furniture])
    assert not scene.is_free(centres, 0.0).any()
    # Just outside a box face is free at margin 0 unless something else is there, never at margin 0.1.
    box = max(furniture, key=lambda b: b.half_extents[2])
    probe = box.center + np.array([box.half_extents[0] + 0.05, 0.0, 0.0])
    assert not scene.is_free(probe[None], 0.1)[0]
    outside = np.array([[0.0, 0.0, -0.1], [0.0, 0.0, scene.bounds_hi[2] + 0.1],
                        [scene.bounds_hi[0] + 0.2, 0.0, 1.0], [0.0, scene.bounds_lo[1] - 0.2, 1.0]])
    assert not scene.is_free(outside, 0.0).any()
    # Inside the room but within the margin of the floor.
    p.resetSimulation(physicsClientId=pb_client)
    empty = build_scene("empty_room", pb_client, seed=0)
    assert empty.is_free(np.array([[0.0, 0.0, 1.0]]), 0.3)[0]
    assert not empty.is_free(np.array([[0.0, 0.0, 0.2]]), 0.3)[0]
    assert empty.is_free(np.zeros((2, 4, 3)) + [0, 0, 1.0], 0.3).shape == (2, 4)


def test_segment_free_detects_crossing_a_box(pb_client):
    base = build_scene("empty_room", pb_client, seed=0)
    pillar = Box((0.0, 0.0, 1.5), (0.2, 0.2, 1.5), "concrete")
    scene = type(base)(base.name, base.params, base.bounds_lo, base.bounds_hi, base.boxes + [pillar],
                       base.body_ids, base.reflectivity_by_body, base.specular_by_body)
    assert not scene.segment_free(np.array([-1.0, 0.0, 1.0]), np.array([1.0, 0.0, 1.0]), 0.1)
    assert scene.segment_free(np.array([-1.0, 0.5, 1.0]), np.array([1.0, 0.5, 1.0]), 0.1)
    assert not scene.segment_free(np.array([-1.0, 0.5, 1.0]), np.array([1.0, 0.5, 1.0]), 0.35)
    assert not scene.segment_free(np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 1.0]), 0.0)
    assert not scene.segment_free(np.array([-1.0, 0.5, 1.0]), np.array([-1.0, 0.5, 3.5]), 0.1)
    rng = np.random.default_rng(1)
    pts = scene.sample_free(rng, 0.25, n=200)
    assert scene.is_free(pts, 0.25).all()
    assert pts.min(axis=0)[0] < -2 and pts.max(axis=0)[0] > 2  # spread over the room


@pytest.mark.parametrize("name,params,match", [
    ("empty_room", dict(size=(0.4, 6.0, 3.0)), "size x"),
    ("empty_room", dict(size=(6.0, -1.0, 3.0)), "size y"),
    ("empty_room", dict(size=(6.0, 6.0)), "three"),
    ("empty_room", dict(size="big"), "three"),
    ("corridor", dict(size=(20.0, 2.0, 0.3)), "size z"),
    ("office", dict(size=(2.0, 2.0, 2.5)), "size x"),
    ("meeting_room", dict(colour="red"), "unknown parameter"),
    ("empty_room", dict(wall_material="cheese"), "wall_material"),
    ("random", dict(n_furniture=-1), "n_furniture"),
    ("random", dict(n_partitions=2.5), "n_partitions"),
])
def test_bad_parameters_raise(pb_client, name, params, match):
    with pytest.raises(ValueError, match=match):
        build_scene(name, pb_client, seed=0, **params)


def test_unknown_scene_and_bad_seed_raise(pb_client):
    with pytest.raises(ValueError, match="unknown scene 'garage'"):
        build_scene("garage", pb_client, seed=0)
    with pytest.raises(ValueError, match="seed"):
        build_scene("office", pb_client, seed=-3)
    with pytest.raises(ValueError, match="half_extents"):
        Box((0, 0, 0), (0.1, -0.1, 0.1), "wood")
    with pytest.raises(ValueError, match="margin"):
        build_scene("empty_room", pb_client, seed=0).sample_free(np.random.default_rng(0), 4.0)


def test_random_scene_takes_parameters(pb_client):
    scene = build_scene("random", pb_client, seed=5, size=(8.0, 6.0, 2.8), n_furniture=0, n_partitions=0)
    # Without furniture only the walls' fittings (doors, windows, sills, radiators, plants) stand in it.
    assert all(b.hi[2] <= 2.2 or b.material == "wood" for b in _interior(scene))
    np.testing.assert_allclose(scene.size, [8.0, 6.0, 2.8])
    assert scene.params["n_furniture"] == 0
    p.resetSimulation(physicsClientId=pb_client)
    walled = build_scene("random", pb_client, seed=5, size=(8.0, 6.0, 2.8), n_furniture=0, n_partitions=2)
    partitions = [b for b in walled.boxes if b.half_extents[0] == 0.05 and b.half_extents[2] >= 0.3
                  and abs(b.center[0]) < 3.9]
    assert partitions  # partition walls with doorways
    # The doorway leaves a free path through each partition.
    pts = walled.sample_free(np.random.default_rng(0), 0.3, n=400)
    assert pts[:, 0].min() < -2.5 and pts[:, 0].max() > 2.5
    # By default the furniture count follows the floor area (RANDOM_FURNITURE_AREA_M2 per piece).
    p.resetSimulation(physicsClientId=pb_client)
    default = build_scene("random", pb_client, seed=5, size=(8.0, 6.0, 2.8))
    assert default.params["n_furniture"] == round(48.0 / RANDOM_FURNITURE_AREA_M2)


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_every_box_lies_in_the_room_or_its_walls(pb_client, name):
    for seed in range(4):
        p.resetSimulation(physicsClientId=pb_client)
        scene = build_scene(name, pb_client, seed=seed)
        lo, hi = scene.bounds_lo, scene.bounds_hi
        # Walls are at most a reveal (0.35 m) plus a leaf (0.04 m) thick; the floor and ceiling one wall thickness.
        outer_lo = lo - [0.4, 0.4, WALL_THICKNESS_M + 1e-9]
        outer_hi = hi + [0.4, 0.4, WALL_THICKNESS_M + 1e-9]
        for b in scene.boxes:
            assert np.all(b.lo >= outer_lo - 1e-9) and np.all(b.hi <= outer_hi + 1e-9), (name, seed, b)
            if np.all(b.center > lo) and np.all(b.center < hi):  # furniture and fittings: wholly inside
                assert np.all(b.lo >= lo - 1e-9) and np.all(b.hi <= hi + 1e-9), (name, seed, b)


@pytest.mark.parametrize("name", ["office", "meeting_room", "random", "corridor", "pantry"])
def test_furnished_scenes_leave_the_flight_planner_room(pb_client, name):
    """The collection's trajectories (random flights, canonical paths) fit with their free-space margins."""
    for seed in range(3):
        p.resetSimulation(physicsClientId=pb_client)
        scene = build_scene(name, pb_client, seed=seed)
        for kind in ("random", "circle", "line"):
            traj = make_trajectory(kind, scene, np.random.default_rng(seed))
            pos = traj.sample(np.linspace(0.0, traj.duration_s, 400)).pos
            assert scene.is_free(pos, 0.25).all(), (name, seed, kind)


def _horizontal_fan_hits(client, scene, pts, yaw):
    """For each point, whether a 45 deg horizontal view at `yaw` [rad] (8 x 3 rays, -15/0/+15 deg pitch,
    4 m) sees furniture (a hit off the shell's faces) within 3 m."""
    az = yaw + np.radians(np.linspace(-19.7, 19.7, 8))
    el = np.radians([-15.0, 0.0, 15.0])
    a, e = np.meshgrid(az, el)
    dirs = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], -1).reshape(-1, 3)
    starts = np.repeat(pts, len(dirs), axis=0)
    ends = starts + 4.0 * np.tile(dirs, (len(pts), 1))
    res = p.rayTestBatch(starts.tolist(), ends.tolist(), physicsClientId=client)
    lo, hi = scene.bounds_lo + 0.01, scene.bounds_hi - 0.01
    seen = np.zeros(len(starts), dtype=bool)
    for i, r in enumerate(res):
        if r[0] >= 0 and r[2] * 4.0 <= 3.0:
            hit = np.asarray(r[3])
            seen[i] = bool(np.all(hit > lo) and np.all(hit < hi))
    return seen.reshape(len(pts), -1).any(axis=1)


def test_office_views_from_mid_room_see_furniture_within_range(pb_client):
    """A furnished office: from the free space 1.5 m or more from the walls, at 1-2 m (the upper flight
    heights, above desks and most panels), a horizontal view in any of the four directions sees furniture
    within 3 m in most places (the unfurnished layout of desks below the views: 0.67 on average)."""
    shares = []
    for seed in range(3):
        p.resetSimulation(physicsClientId=pb_client)
        scene = build_scene("office", pb_client, seed=seed)
        pts = scene.sample_free(np.random.default_rng(seed), 0.3, n=400, z_range=(1.0, 2.0))
        mid = pts[np.all(np.abs(pts[:, :2]) < 0.5 * scene.size[:2] - 1.5, axis=1)][:60]
        assert len(mid) >= 30
        for yaw in (0.0, 0.5 * np.pi, np.pi, 1.5 * np.pi):
            shares.append(_horizontal_fan_hits(pb_client, scene, mid, yaw).mean())
    assert min(shares) >= 0.7 and np.mean(shares) >= 0.85, shares
