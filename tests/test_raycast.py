"""The compiled box caster (envs.raycast) against pybullet's rayTestBatch: agreement over every scene and
many poses with the cause of every difference, the semantics at faces and inside boxes, and the choice of
caster behind ToFArray."""

from __future__ import annotations

import dataclasses

import numpy as np
import pybullet as p
import pytest

from envs.raycast import BoxCaster
from envs.rotations import yaw_to_quat
from envs.scene import Box, Scene
from envs.scenes import SCENE_NAMES, build_scene
from envs.tof import STATIC_FILTER_GROUP, VIEW_BORESIGHT, ToFArray, ToFConfig
from estimator.rotations import quat_to_matrix

NOISE_OFF = ToFConfig(noise=False)
SCENES = [(name, 0) for name in SCENE_NAMES if name != "random"] + [("random", s) for s in (1, 2, 3, 4)]
POSES_PER_SCENE = 100
# Bullet's ray test against a convex shape, btGjkConvexCast::calcTimeOfImpact (bullet3,
# src/BulletCollision/NarrowPhaseCollision/btGjkConvexCast.cpp): conservative advancement that stops once the
# ray point is within `radius = 0.001` m of the shape, and declines a hit whose closest-point normal does not
# face the ray (`n.dot(r) >= -m_allowedPenetration`).
BULLET_TOLERANCE_M = 1e-3


def _bullet_cast(client: int, start: np.ndarray, dirs: np.ndarray, length: np.ndarray):
    """pybullet's answer in BoxCaster.cast's form: distance [m], uid, normal."""
    res = p.rayTestBatch(start, start + dirs * length[:, None], collisionFilterMask=STATIC_FILTER_GROUP,
                         physicsClientId=client)
    uid = np.array([r[0] for r in res])
    dist = np.array([r[2] for r in res]) * length
    normal = np.array([r[4] for r in res], dtype=np.float64).reshape(-1, 3)
    return dist, uid, normal


def _frame_rays(tof: ToFArray, pos: np.ndarray, quat: np.ndarray):
    """The 384 zone-centre rays of one frame as the ToF model casts them: start, unit dirs (N, 3), length (N,) [m]."""
    cfg = tof.config
    rot = quat_to_matrix(quat)
    dirs_b = tof.zone_dirs_body.reshape(-1, 3)
    cos_b = (dirs_b.reshape(6, -1, 3) * VIEW_BORESIGHT[:, None, :]).sum(-1).reshape(-1)
    origin = pos + (cfg.mount_offset_m * VIEW_BORESIGHT) @ rot.T
    start = np.repeat(origin, 64, axis=0)
    return start, dirs_b @ rot.T, (cfg.max_mm * 1e-3 + cfg.ray_margin_m) / cos_b


def _random_quats(rng: np.random.Generator, n: int) -> np.ndarray:
    """n orientations uniform over SO(3) (normalised 4-D Gaussians): every view meets every face at every angle."""
    q = rng.standard_normal((n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _distance_to_boxes(x: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Distance [m] from a point (3,) to each box (M,), 0 inside."""
    return np.linalg.norm(np.maximum(np.maximum(lo - x, x - hi), 0.0), axis=1)


def _on_box(scene: Scene, x: np.ndarray, uid: int) -> tuple[np.ndarray, np.ndarray]:
    """Corners (lo, hi) of the boxes of body `uid` whose surface or inside holds the point x."""
    lo = np.array([b.lo for b in scene.boxes])
    hi = np.array([b.hi for b in scene.boxes])
    on = (_distance_to_boxes(x, lo, hi) < 1e-9) & (np.asarray(scene.body_ids) == uid)
    return lo[on], hi[on]


def _near_edge(scene: Scene, x: np.ndarray, uid: int, tolerance: float = BULLET_TOLERANCE_M) -> bool:
    """Whether the hit point x on body `uid` lies within `tolerance` [m] (Bullet's 1 mm) of an edge of its box (two
    faces that close)."""
    lo, hi = _on_box(scene, x, uid)
    faces = np.sort(np.concatenate([x - lo, hi - x], axis=1), axis=1)
    return bool(np.any(faces[:, 1] <= tolerance))


def _classify(scene: Scene, o, d, bullet, compiled) -> str:
    """Which of Bullet's tolerances (BULLET_TOLERANCE_M) explains one ray on which the two casters differ."""
    (d_b, u_b), (d_c, u_c) = bullet, compiled
    # The compiled caster enters a box Bullet passes: where the ray clips it within 1 mm of an edge, Bullet's
    # closest-point normal at its stopping point does not face the ray and it declines the hit.
    if u_c >= 0 and (u_b < 0 or d_c < d_b) and _near_edge(scene, o + d * d_c, u_c):
        return "edge clip declined by Bullet"
    # Bullet stops within 1 mm of a surface of the body it reports: short of the true hit (1 mm along the normal is
    # 1 mm / cos(incidence) along the ray), or on a box that the ray passes within 1 mm of without entering.
    if u_b >= 0:
        scene_lo = np.array([b.lo for b in scene.boxes])
        scene_hi = np.array([b.hi for b in scene.boxes])
        mine = np.asarray(scene.body_ids) == u_b
        if _distance_to_boxes(o + d * d_b, scene_lo[mine], scene_hi[mine]).min() <= BULLET_TOLERANCE_M + 1e-9:
            return "stopped within Bullet's 1 mm of a surface"
    return "unexplained"


def _summary(classes: dict[str, list[tuple[float, str, str]]]) -> str:
    """Count and largest difference (value, unit, example) of each class."""
    return "; ".join(f"{cls}: {len(v)}, largest {max(v)[0]:.4g} {max(v)[1]} ({max(v)[2]})"
                     for cls, v in sorted(classes.items()))


def test_compiled_caster_agrees_with_rayTestBatch_in_every_scene_up_to_bullets_tolerance(pb_client):
    """Every scene, POSES_PER_SCENE free poses each at orientations uniform over SO(3), the 384 zone rays of each
    pose: same uid and distance within 0.1 mm on >= 99.5 % of rays (measured 99.78 %), the same ToF status on
    >= 99.9 % of zones (measured 99.97 %), and every other difference one of Bullet's tolerances:

    - "stopped within Bullet's 1 mm of a surface" (about 0.2 % of rays): btGjkConvexCast ends once the ray point is
      within 1 mm of the box, exact only where its first closest point already lies on the face hit; at grazing
      incidence 1 mm along the normal is up to a few hundred mm along the ray;
    - "edge clip declined by Bullet" (about 0.02 %): a ray that enters a box within 1 mm of an edge and leaves
      through the neighbouring face, which Bullet reports as a miss of that box (the largest differences, metres:
      the ray goes on to the next wall);
    - normals: where the distances agree Bullet's normal is the face's to 1e-6, except within 1 mm of an edge, where
      it is its closest-point direction, a blend of the two faces' normals (about 0.07 % of hits);
    - zones: a status or 1 mm range differs only on those rays, or where a difference under 0.1 mm rounds to the
      other millimetre.
    99.9 % within 0.1 mm is out of reach against pybullet: its own error reaches 1 mm.
    """
    rng = np.random.default_rng(26)
    tof = ToFArray(NOISE_OFF)
    by_pybullet = ToFArray(dataclasses.replace(NOISE_OFF, caster="pybullet"))
    compiled = ToFArray(dataclasses.replace(NOISE_OFF, caster="compiled"))
    n_rays = agree = n_zones = same_status = 0
    rays: dict[str, list[tuple[float, str, str]]] = {}
    zones: dict[str, list[tuple[float, str, str]]] = {}
    for name, seed in SCENES:
        p.resetSimulation(physicsClientId=pb_client)
        scene = build_scene(name, pb_client, seed)
        caster = BoxCaster.from_scene(scene)
        # Free space 0.1 m from every surface: the hull's clearance, so no ray starts inside or on a box.
        for pos, quat in zip(scene.sample_free(rng, 0.1, n=POSES_PER_SCENE), _random_quats(rng, POSES_PER_SCENE)):
            start, dirs, length = _frame_rays(tof, pos, quat)
            d_b, u_b, n_b = _bullet_cast(pb_client, start, dirs, length)
            d_c, u_c, n_c = caster.cast(start, dirs, length)
            same = (u_b == u_c) & (np.abs(d_b - d_c) <= 1e-4)
            n_rays += len(same)
            agree += int(same.sum())
            cause = np.full(len(same), "", dtype=object)
            for k in np.flatnonzero(~same):
                cause[k] = _classify(scene, start[k], dirs[k], (d_b[k], u_b[k]), (d_c[k], u_c[k]))
                rays.setdefault(cause[k], []).append((1e3 * abs(d_b[k] - d_c[k]), "mm", (
                    f"{name}/{seed}: bullet {d_b[k]:.4f} m uid {u_b[k]}, compiled {d_c[k]:.4f} m uid {u_c[k]}")))
            for k in np.flatnonzero(same & (u_c >= 0) & (np.abs(n_b - n_c).max(axis=1) > 1e-6)):
                # Bullet takes its normal at its stopping point, up to 1 mm off the face along the normal, i.e. up
                # to 1 mm x tan(incidence) beside the hit point: its blend reaches that much farther from the edge.
                cos_i = max(abs(float(n_c[k] @ dirs[k])), 1e-3)
                tol = BULLET_TOLERANCE_M * (1.0 + np.sqrt(1.0 - cos_i**2) / cos_i)
                near = _near_edge(scene, start[k] + dirs[k] * d_c[k], u_c[k], tol)
                cause[k] = "normal blended within 1 mm of an edge" if near else "unexplained normal"
                rays.setdefault(cause[k], []).append((float(np.abs(n_b[k] - n_c[k]).max()), "in a normal component",
                                                      f"{name}/{seed}: {n_b[k].round(3)} vs {n_c[k]}"))
            for k in np.flatnonzero(same & (cause == "") & (d_b != d_c)):
                cause[k] = "rounding of a difference under 0.1 mm"

            r_b, s_b = by_pybullet.capture(pb_client, scene, pos, quat)
            r_c, s_c = compiled.capture(pb_client, scene, pos, quat)
            by_pybullet.reset()
            compiled.reset()
            n_zones += s_b.size
            same_status += int((s_b == s_c).sum())
            for k in np.flatnonzero(((r_b != r_c) | (s_b != s_c)).reshape(-1)):
                zones.setdefault(cause[k] or "unexplained", []).append(
                    (abs(int(r_b.flat[k]) - int(r_c.flat[k])), "mm",
                     f"{name}/{seed}: {r_b.flat[k]} mm status {s_b.flat[k]} vs {r_c.flat[k]} mm status {s_c.flat[k]}"))
    report = (f"rays: {agree} of {n_rays} agree within 0.1 mm with the same uid ({100 * agree / n_rays:.3f} %); "
              f"{_summary(rays)}. zones: {same_status} of {n_zones} with the same status "
              f"({100 * same_status / n_zones:.3f} %); differing zones by their ray's cause: {_summary(zones)}")
    print(report)
    assert not any(cls.startswith("unexplained") for cls in list(rays) + list(zones)), report
    assert agree / n_rays >= 0.995 and same_status / n_zones >= 0.999, report


def _one_box_world(client: int) -> Scene:
    """A world of one static box [0, 1] x [0, 1] x [0, 1] m, described as build_scene describes its scenes."""
    box = Box((0.5, 0.5, 0.5), (0.5, 0.5, 0.5), "white_paint")
    col = p.createCollisionShapeArray(shapeTypes=[p.GEOM_BOX], halfExtents=[box.half_extents.tolist()],
                                      collisionFramePositions=[box.center.tolist()], physicsClientId=client)
    uid = p.createMultiBody(baseMass=0.0, baseCollisionShapeIndex=col, physicsClientId=client)
    return Scene("one_box", {}, np.zeros(3), np.ones(3), [box], [uid], np.array([0.88]), np.array([False]),
                 boxes_only=True)


def test_box_caster_reads_faces_misses_and_starts_inside_a_box_as_bullet_does(pb_client):
    scene = _one_box_world(pb_client)
    caster = BoxCaster.from_scene(scene)
    s3 = 1 / np.sqrt(3)
    start = np.array([[-1.0, 0.5, 0.5],  # square onto the x = 0 face
                      [0.5, 0.5, 2.0],  # down onto the top face
                      [-1.0, -1.0, -1.0],  # from beyond the (0, 0, 0) corner onto the z = 0 face
                      [-1.0, 2.0, 0.5],  # parallel to the box, beside it: a miss
                      [0.5, 0.5, 0.5],  # from inside: Bullet does not report the box it starts in
                      [0.3, 0.2, 0.6]])
    dirs = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [s3, s3 * 1.1, s3 * 0.9], [1.0, 0.0, 0.0],
                     [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    length = np.full(6, 4.0)
    d_c, u_c, n_c = caster.cast(start, dirs, length)
    d_b, u_b, n_b = _bullet_cast(pb_client, start, dirs, length)
    np.testing.assert_array_equal(u_c, u_b)
    exact = [0, 1, 3, 4, 5]
    np.testing.assert_allclose(d_c[exact], d_b[exact], atol=1e-9)
    np.testing.assert_allclose(n_c[exact], n_b[exact], atol=1e-9)
    np.testing.assert_allclose(d_c[:2], [1.0, 1.0])
    # The corner is the point of the box nearest that start: Bullet's advancement towards it ends within its 1 mm
    # tolerance short of the face (along the face normal), the slab test on it.
    np.testing.assert_allclose(start[2] + dirs[2] * d_c[2], [1 / 9, 2 / 9, 0.0], atol=1e-12)
    assert 0.0 < (d_c[2] - d_b[2]) * dirs[2, 2] <= BULLET_TOLERANCE_M
    assert u_c[3] == u_c[4] == u_c[5] == -1 and np.all(d_c[3:] == 4.0) and np.all(n_c[3:] == 0.0)
    # A ray starting on a face and pointing in hits it at 0 (Bullet: at 0 from anywhere within its 1 mm).
    d0, u0, n0 = caster.cast(np.array([[0.0, 0.5, 0.5]]), np.array([[1.0, 0.0, 0.0]]), np.array([1.0]))
    assert d0[0] == 0.0 and u0[0] == scene.body_ids[0] and n0[0].tolist() == [-1.0, 0.0, 0.0]


def test_box_caster_rejects_a_scene_it_cannot_describe_and_mismatched_rays(pb_client):
    scene = dataclasses.replace(_one_box_world(pb_client), boxes_only=False)
    with pytest.raises(ValueError, match="boxes_only"):
        BoxCaster.from_scene(scene)
    with pytest.raises(ValueError, match="lo <= hi"):
        BoxCaster(np.ones((1, 3)), np.zeros((1, 3)), [0])
    caster = BoxCaster(np.zeros((1, 3)), np.ones((1, 3)), [0])
    with pytest.raises(ValueError, match="one entry per ray"):
        caster.cast(np.zeros((2, 3)), np.ones((3, 3)), np.ones(2))


def test_auto_caster_casts_compiled_only_where_the_world_is_the_scenes_boxes(pb_client, monkeypatch):
    calls = []
    cast = BoxCaster.cast
    monkeypatch.setattr(BoxCaster, "cast", lambda self, *a: calls.append(1) or cast(self, *a))
    scene = build_scene("office", pb_client, seed=0)
    assert scene.boxes_only
    pos = scene.sample_free(np.random.default_rng(0), 0.3, n=1)[0]
    tof = ToFArray(NOISE_OFF)
    alone = tof.capture(pb_client, scene, pos, yaw_to_quat(0.3))
    assert len(calls) == 1
    # A dynamic body in the world: without ignore_body pybullet's rays may hit it, so pybullet casts.
    col = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.05, 0.05, 0.02], physicsClientId=pb_client)
    drone = p.createMultiBody(baseMass=0.03, baseCollisionShapeIndex=col, basePosition=pos.tolist(),
                              physicsClientId=pb_client)
    tof.reset()
    tof.capture(pb_client, scene, pos, yaw_to_quat(0.3))
    assert len(calls) == 1
    # With it as ignore_body (the drone) the compiled caster serves again, and reads as without the drone.
    tof.reset()
    flown = tof.capture(pb_client, scene, pos, yaw_to_quat(0.3), ignore_body=drone)
    assert len(calls) == 2
    np.testing.assert_array_equal(flown[0], alone[0])
    np.testing.assert_array_equal(flown[1], alone[1])
    # "pybullet" never uses it; a hand-assembled scene (boxes_only False) is pybullet's under "auto" and refused
    # by "compiled".
    ToFArray(dataclasses.replace(NOISE_OFF, caster="pybullet")).capture(pb_client, scene, pos, yaw_to_quat(0.3),
                                                                         ignore_body=drone)
    assert len(calls) == 2
    hand = dataclasses.replace(scene, boxes_only=False)
    ToFArray(NOISE_OFF).capture(pb_client, hand, pos, yaw_to_quat(0.3), ignore_body=drone)
    assert len(calls) == 2
    with pytest.raises(ValueError, match="boxes_only"):
        ToFArray(dataclasses.replace(NOISE_OFF, caster="compiled")).capture(pb_client, hand, pos, yaw_to_quat(0.3))


def test_config_rejects_an_unknown_caster():
    with pytest.raises(ValueError, match="caster"):
        ToFConfig(caster="embree")
