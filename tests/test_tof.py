"""ToF array model: geometry against an analytic room, status memory, noise, detection range,
specular returns, sub-ray target selection, own-body filtering, staggered poses, config checks."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pybullet as p
import pytest

from envs.materials import MATERIALS
from envs.rotations import yaw_to_quat
from envs.scene import Box, Scene
from envs.scenes import build_scene
from envs.tof import (STATUS_LOW_CONFIDENCE, STATUS_NEW, STATUS_NO_TARGET, STATUS_VALID, VIEW_BORESIGHT,
                      ToFArray, ToFConfig)
from estimator.rotations import quat_to_matrix, rotvec_to_quat

NOISE_OFF = ToFConfig(noise=False)
IDENTITY = np.array([0.0, 0.0, 0.0, 1.0])
CENTRE = (slice(3, 5), slice(3, 5))  # the four zones around the optical axis


def predict_room(tof: ToFArray, size, materials: dict, pos, quat):
    """Analytic reading of an empty box room (interior [-x/2,x/2] x [-y/2,y/2] x [0,z]) for the zone
    centre rays: perpendicular depth [m], signal ratio (signal / threshold), and the gap [m] between
    the nearest and second-nearest plane hit (small near an edge of the room). `materials` maps
    'wall', 'floor', 'ceiling' to material names."""
    cfg = tof.config
    rot = quat_to_matrix(np.asarray(quat, dtype=float))
    dirs = tof.zone_dirs_body @ rot.T  # (6, 8, 8, 3) world
    origin = np.asarray(pos) + (cfg.mount_offset_m * VIEW_BORESIGHT) @ rot.T  # (6, 3)
    b_w = VIEW_BORESIGHT @ rot.T
    planes = [(0, -size[0] / 2, "wall"), (0, size[0] / 2, "wall"), (1, -size[1] / 2, "wall"),
              (1, size[1] / 2, "wall"), (2, 0.0, "floor"), (2, size[2], "ceiling")]
    ts = []
    for axis, c, _ in planes:
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (c - origin[:, None, None, axis]) / dirs[..., axis]
        ts.append(np.where(t > 0, t, np.inf))
    ts = np.stack(ts, axis=-1)  # (6, 8, 8, 6)
    order = np.sort(ts, axis=-1)
    k = np.argmin(ts, axis=-1)
    t = order[..., 0]
    axis = np.array([pl[0] for pl in planes])[k]
    cos_inc = np.abs(np.take_along_axis(dirs, axis[..., None], axis=-1)[..., 0])
    mat = [MATERIALS[materials[pl[2]]] for pl in planes]
    refl = np.array([m.reflectivity for m in mat])[k]
    spec = np.array([m.specular for m in mat])[k]
    signal = refl * cos_inc / t**2
    signal = np.where(spec & (cos_inc < math.cos(math.radians(cfg.specular_cone_deg))), 0.0, signal)
    depth = t * np.einsum("vijc,vc->vij", dirs, b_w)
    return depth, signal / cfg.threshold, order[..., 1] - t, cos_inc


def expected_status(cfg: ToFConfig, depth, ratio):
    """Status the model must give (0 standing for 0-or-10), and a mask of zones too close to a
    threshold for the comparison to be meaningful."""
    mm = depth * 1e3
    in_window = (np.rint(mm) >= cfg.min_mm) & (np.rint(mm) <= cfg.max_mm)
    st = np.full(depth.shape, STATUS_NO_TARGET)
    st[in_window & (ratio >= cfg.low_confidence_ratio)] = STATUS_LOW_CONFIDENCE
    st[in_window & (ratio >= 1.0)] = STATUS_VALID
    ambiguous = (np.abs(ratio - 1.0) < 1e-3) | (np.abs(ratio - cfg.low_confidence_ratio) < 1e-3) \
        | (np.abs(mm - cfg.max_mm) < 1.0) | (np.abs(mm - cfg.min_mm) < 1.0)
    return st, ambiguous


ROOM_MATERIALS = {"wall": "white_paint", "floor": "floor", "ceiling": "ceiling_tile"}


@pytest.mark.parametrize("size,white_range", [((6.0, 6.0, 3.0), 3.5), ((10.0, 8.0, 3.0), 8.0)])
def test_every_zone_reads_the_depth_the_room_geometry_predicts(pb_client, size, white_range):
    scene = build_scene("empty_room", pb_client, seed=0, size=size)
    cfg = dataclasses.replace(NOISE_OFF, white_range_m=white_range)
    tof = ToFArray(cfg)
    rng = np.random.default_rng(7)
    checked = far = 0
    for n in range(8):
        pos = rng.uniform(scene.bounds_lo + 0.4, scene.bounds_hi - 0.4)
        # Level-ish yawed poses and fully tilted ones.
        rv = np.array([0.0, 0.0, rng.uniform(-np.pi, np.pi)]) if n < 3 else rng.normal(size=3)
        quat = rotvec_to_quat(rv)
        tof.reset()
        rng_mm, status = tof.capture(pb_client, scene, pos, quat)
        depth, ratio, gap, _ = predict_room(tof, size, ROOM_MATERIALS, pos, quat)
        want, ambiguous = expected_status(cfg, depth, ratio)
        # Within ~mm of a room edge Bullet's GJK ray cast may report the neighbouring face's normal
        # (same hit point, other incidence); those zones are left out of the status comparison.
        ok = ~ambiguous & (gap > 0.01)
        got = np.where(status == STATUS_NEW, STATUS_VALID, status)
        np.testing.assert_array_equal(got[ok], want[ok])
        # First frame after reset: every valid zone is "newly acquired".
        assert not np.any(status == STATUS_VALID)
        measured = ok & (want != STATUS_NO_TARGET)
        np.testing.assert_allclose(rng_mm[measured], depth[measured] * 1e3, atol=1.0)
        assert np.all(rng_mm[status == STATUS_NO_TARGET] == 0)
        checked += measured.sum()
        far += (ok & (depth > 4.0)).sum()
    assert checked > 1000
    if white_range > 4.0:
        assert far > 20  # the 4 m window, not the signal, decides these zones


def test_flat_wall_reads_the_same_depth_in_every_zone(pb_client):
    scene = build_scene("empty_room", pb_client, seed=0, size=(6.0, 6.0, 3.0))
    tof = ToFArray(NOISE_OFF)
    # 1.5 m from the +x wall, at mid-height: the front view sees only the wall.
    rng_mm, status = tof.capture(pb_client, scene, [1.5, 0.0, 1.5], IDENTITY)
    assert np.all(status[0] == STATUS_NEW)
    assert np.all(np.abs(rng_mm[0].astype(int) - 1480) <= 1)


def test_zone_that_loses_and_regains_its_target_reports_255_then_10_then_0(pb_client):
    scene = build_scene("empty_room", pb_client, seed=0, size=(12.0, 4.0, 3.0))
    tof = ToFArray(NOISE_OFF)
    # Front wall at x = +6: depth = 6 - x - 0.02 m. Centre-zone ratio = (3.5 / depth)^2 cos^3(2.96 deg).
    xs = [3.0, 3.0, 2.3, 1.5, 3.0, 3.0]  # depth 2.98 (valid), 3.68 (weak), 4.48 (out of window)
    seq = []
    for x in xs:
        rng_mm, status = tof.capture(pb_client, scene, [x, 0.0, 1.5], IDENTITY)
        seq.append(status[0][CENTRE].ravel())
        if x == 2.3:
            assert np.all(np.abs(rng_mm[0][CENTRE].astype(int) - 3680) <= 1)
        if x == 1.5:
            assert np.all(rng_mm[0][CENTRE] == 0)
    want = [STATUS_NEW, STATUS_VALID, STATUS_LOW_CONFIDENCE, STATUS_NO_TARGET, STATUS_NEW, STATUS_VALID]
    for got, w in zip(seq, want):
        assert np.all(got == w), (got, w)
    tof.reset()
    _, status = tof.capture(pb_client, scene, [3.0, 0.0, 1.5], IDENTITY)
    assert np.all(status[0][CENTRE] == STATUS_NEW)


@pytest.mark.parametrize("ambient", [0.0, 1.0])
def test_noise_std_is_max_of_floor_and_relative_term(pb_client, ambient):
    size = (6.0, 6.0, 3.0)
    scene = build_scene("empty_room", pb_client, seed=0, size=size)
    cfg = ToFConfig(ambient=ambient)
    tof = ToFArray(cfg)
    pos, quat = np.array([0.3, -0.2, 0.25]), yaw_to_quat(0.3)
    depth, ratio, gap, _ = predict_room(tof, size, ROOM_MATERIALS, pos, quat)
    rng = np.random.default_rng(3)
    frames = np.stack([tof.capture(pb_client, scene, pos, quat, rng)[0] for _ in range(150)]).astype(float)
    mm = depth * 1e3
    sigma = np.maximum(5.6, 0.0185 * mm) * (1.0 + ambient)  # DS13754 1-sigma
    usable = (ratio > 1.05) & (mm < 3700) & (gap > 1e-3)
    z = (frames - mm) / sigma  # (150, 6, 8, 8)
    floor_regime = usable & (mm < 300.0)  # 5.6 mm floor below 5.6 / 0.0185 = 303 mm
    rel_regime = usable & (mm > 600.0)
    assert floor_regime.sum() >= 40 and rel_regime.sum() >= 100
    # 150 frames x >= 40 zones: the sample std of a unit normal is within ~1 % of 1 (plus the
    # 1 mm quantisation, 0.29 mm rms, negligible against 5.6 mm); allow 10 %.
    for regime in (floor_regime, rel_regime):
        zs = z[:, regime]
        assert abs(zs.std() - 1.0) < 0.1
        assert abs(zs.mean()) < 0.05


def _front_centre(pb_client, material: str, depth_m: float):
    scene = build_scene("empty_room", pb_client, seed=0, size=(12.0, 6.0, 3.0), wall_material=material)
    tof = ToFArray(NOISE_OFF)
    x = 6.0 - 0.02 - depth_m
    rng_mm, status = tof.capture(pb_client, scene, [x, 0.0, 1.5], IDENTITY)
    p.resetSimulation(physicsClientId=pb_client)
    return rng_mm[0][CENTRE], status[0][CENTRE]


def test_grey_target_is_detected_to_about_1p5_m_and_white_to_3p5_m(pb_client):
    cfg = ToFConfig()
    grey_range = math.sqrt(MATERIALS["grey"].reflectivity / cfg.threshold)
    assert grey_range == pytest.approx(1.54, abs=0.01)
    # Centre zones are 2.96 deg off axis: detection depth = range * cos^1.5 = 0.9960 * range.
    for material, r_det in (("grey", grey_range), ("white_paint", 3.5)):
        d_det = r_det * math.cos(math.atan(math.hypot(0.5, 0.5) / 9.6569)) ** 1.5
        _, st = _front_centre(pb_client, material, d_det - 0.08)
        assert np.all(st == STATUS_NEW), material
        _, st = _front_centre(pb_client, material, d_det + 0.08)
        assert np.all(st == STATUS_LOW_CONFIDENCE), material
    # Below half the threshold the return is lost: grey at 2.3 m (ratio 0.44).
    rng_mm, st = _front_centre(pb_client, "grey", 2.3)
    assert np.all(st == STATUS_NO_TARGET) and np.all(rng_mm == 0)


def test_specular_walls_return_only_near_normal_incidence(pb_client):
    size = (6.0, 6.0, 3.0)
    mats = {"wall": "mirror", "floor": "floor", "ceiling": "ceiling_tile"}
    scene = build_scene("empty_room", pb_client, seed=0, size=size, wall_material="mirror")
    cfg = NOISE_OFF
    tof = ToFArray(cfg)
    pos = np.array([1.5, 0.0, 1.5])
    for yaw_deg in (0.0, 8.0, 35.0):
        quat = yaw_to_quat(math.radians(yaw_deg))
        _, status = tof.capture(pb_client, scene, pos, quat)
        depth, ratio, gap, cos_inc = predict_room(tof, size, mats, pos, quat)
        inc = np.degrees(np.arccos(np.clip(cos_inc, -1, 1)))
        want, ambiguous = expected_status(cfg, depth, ratio)
        ok = ~ambiguous & (np.abs(inc - cfg.specular_cone_deg) > 0.2) & (gap > 0.01)
        got = np.where(status == STATUS_NEW, STATUS_VALID, status)
        np.testing.assert_array_equal(got[ok], want[ok])
        front = status[0]
        near_normal = inc[0] < cfg.specular_cone_deg - 0.2
        assert np.all(front[near_normal] != STATUS_NO_TARGET)
        assert np.all(front[inc[0] > cfg.specular_cone_deg + 0.2] == STATUS_NO_TARGET)
        if yaw_deg == 0.0:
            assert 4 <= near_normal.sum() < 64  # the inner zones only
        if yaw_deg == 35.0:
            assert near_normal.sum() == 0 and np.all(front == STATUS_NO_TARGET)


def test_subrays_report_the_strongest_target_not_a_mixed_depth(pb_client):
    base = build_scene("empty_room", pb_client, seed=0, size=(6.0, 6.0, 3.0))
    # A white pillar whose face is at x = 1.0 covering y <= -0.05: it splits front-view column 4
    # (rays at y = -0.025 miss it, rays at y = -0.076 hit it, at 0.98 m depth).
    box = Box((1.1, -1.05, 1.5), (0.1, 1.0, 1.5), "white_paint")
    col = p.createCollisionShape(p.GEOM_BOX, halfExtents=box.half_extents.tolist(), physicsClientId=pb_client)
    uid = p.createMultiBody(baseMass=0.0, baseCollisionShapeIndex=col, basePosition=box.center.tolist(),
                            physicsClientId=pb_client)
    refl = np.zeros(uid + 1)
    spec = np.zeros(uid + 1, dtype=bool)
    refl[: len(base.reflectivity_by_body)] = base.reflectivity_by_body
    refl[uid] = MATERIALS["white_paint"].reflectivity
    scene = Scene("test", {}, base.bounds_lo, base.bounds_hi, base.boxes + [box], base.body_ids + [uid], refl, spec)
    one = ToFArray(NOISE_OFF).capture(pb_client, scene, [0.0, 0.0, 1.5], IDENTITY)
    two = ToFArray(dataclasses.replace(NOISE_OFF, subrays=2)).capture(pb_client, scene, [0.0, 0.0, 1.5], IDENTITY)
    rows = slice(2, 6)
    # k = 1: the zone-4 centre ray (y = -0.051) hits the pillar.
    assert np.all(np.abs(one[0][0, rows, 4].astype(int) - 980) <= 1)
    # k = 2: two sub-rays on the pillar (signal 0.92 each), two on the wall at 2.98 m (0.10 each):
    # the pillar is the strongest target and its depth is reported, not the 2 m mixture.
    assert np.all(np.abs(two[0][0, rows, 4].astype(int) - 980) <= 1)
    assert np.all(two[1][0, rows, 4] == STATUS_NEW)
    # Zones fully on one surface read the same with k = 1 and k = 2.
    for j in (2, 3, 6):
        np.testing.assert_allclose(two[0][0, rows, j].astype(int), one[0][0, rows, j].astype(int), atol=1)
    assert np.all(np.abs(one[0][0, rows, 3].astype(int) - 2980) <= 1)


def test_rays_ignore_the_drone_body(pb_client):
    scene = build_scene("empty_room", pb_client, seed=0, size=(6.0, 6.0, 3.0))
    tof = ToFArray(NOISE_OFF)
    pos = np.array([0.5, 0.3, 1.2])
    clear = tof.capture(pb_client, scene, pos, IDENTITY)
    # A dynamic "hull" box straddling every sensor origin (0.02 m out) and a guard plate in front of
    # the front sensor, both one body.
    col = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.05, 0.05, 0.05], physicsClientId=pb_client)
    guard = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.005, 0.04, 0.04], physicsClientId=pb_client)
    drone = p.createMultiBody(baseMass=0.03, baseCollisionShapeIndex=col, basePosition=pos.tolist(),
                              linkMasses=[0.001], linkCollisionShapeIndices=[guard], linkVisualShapeIndices=[-1],
                              linkPositions=[[0.06, 0, 0]], linkOrientations=[[0, 0, 0, 1]],
                              linkInertialFramePositions=[[0, 0, 0]], linkInertialFrameOrientations=[[0, 0, 0, 1]],
                              linkParentIndices=[0], linkJointTypes=[p.JOINT_FIXED], linkJointAxis=[[0, 0, 1]],
                              physicsClientId=pb_client)
    tof.reset()
    blocked = tof.capture(pb_client, scene, pos, IDENTITY)
    assert np.any(blocked[1][0] == STATUS_NO_TARGET)  # without ignore_body the guard blocks the front view
    tof.reset()
    ignored = tof.capture(pb_client, scene, pos, IDENTITY, ignore_body=drone)
    np.testing.assert_array_equal(ignored[0], clear[0])
    # Fallback path: the caller put the drone in the static filter group too; hits on it are re-cast.
    for link in (-1, 0):
        p.setCollisionFilterGroupMask(drone, link, 3, -1, physicsClientId=pb_client)
    tof.reset()
    recast = tof.capture(pb_client, scene, pos, IDENTITY, ignore_body=drone)
    np.testing.assert_array_equal(recast[0], clear[0])


def test_per_view_poses_give_each_view_its_own_pose(pb_client):
    scene = build_scene("empty_room", pb_client, seed=0, size=(6.0, 6.0, 3.0))
    tof = ToFArray(dataclasses.replace(NOISE_OFF, stagger=True))
    np.testing.assert_allclose(tof.view_time_offsets_s, np.arange(6) * 0.008)
    assert np.all(ToFArray(NOISE_OFF).view_time_offsets_s == 0.0)
    pos = np.array([0.0, 0.0, 1.5])
    same = tof.capture(pb_client, scene, np.tile(pos, (6, 1)), np.tile(IDENTITY, (6, 1)))
    tof.reset()
    single = tof.capture(pb_client, scene, pos, IDENTITY)
    np.testing.assert_array_equal(same[0], single[0])
    poses = np.tile(pos, (6, 1))
    poses[0, 0] += 0.5  # only the front view's pose moves 0.5 m towards the +x wall
    moved = tof.capture(pb_client, scene, poses, np.tile(IDENTITY, (6, 1)))
    np.testing.assert_allclose(moved[0][0].astype(int), single[0][0].astype(int) - 500, atol=1)
    np.testing.assert_array_equal(moved[0][1:], single[0][1:])


def test_zone_directions_follow_the_mounting_table():
    tof = ToFArray()
    d = tof.zone_dirs_body
    assert d.shape == (6, 8, 8, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0)
    # Centre of each view is the boresight; row 0 leans to +u, column 0 to -r.
    np.testing.assert_allclose(d[:, 3:5, 3:5].mean(axis=(1, 2)) / np.linalg.norm(d[:, 3:5, 3:5].mean(axis=(1, 2)),
                               axis=-1, keepdims=True), VIEW_BORESIGHT, atol=1e-12)
    assert d[0, 0, 4, 2] > 0 and d[0, 7, 4, 2] < 0  # front: up = +z
    assert d[0, 4, 0, 1] > 0 and d[0, 4, 7, 1] < 0  # front: right = -y
    assert d[3, 0, 4, 0] > 0 and d[3, 4, 7, 1] < 0  # down: up = +x, right = -z x x = -y
    # Edge zones are (3.5 / fx) off axis: FoV edges at 45 / 2 deg.
    fx = 4.0 / math.tan(math.radians(22.5))
    assert math.degrees(math.atan2(-d[0, 4, 7, 1], d[0, 4, 7, 0])) == pytest.approx(math.degrees(math.atan(3.5 / fx)))


@pytest.mark.parametrize("field,value", [
    ("fov_deg", 0.0), ("fov_deg", 180.0), ("fov_deg", -5.0), ("noise_floor_mm", -1.0), ("noise_rel", -0.1),
    ("ambient", -0.5), ("min_mm", 5000), ("subrays", 0), ("subrays", 7), ("subrays", 1.5),
    ("white_range_m", 0.0), ("low_confidence_ratio", 0.0), ("specular_cone_deg", 91.0),
    ("stagger_dt_s", 0.02), ("mount_offset_m", -0.01), ("target_separation_m", 0.0), ("fov_deg", float("nan")),
])
def test_config_rejects_out_of_range_values(field, value):
    with pytest.raises(ValueError, match=field):
        ToFConfig(**{field: value})


def test_capture_requires_rng_with_noise_and_checks_pose_shapes(pb_client):
    scene = build_scene("empty_room", pb_client, seed=0)
    with pytest.raises(ValueError, match="rng"):
        ToFArray(ToFConfig()).capture(pb_client, scene, [0, 0, 1], IDENTITY)
    with pytest.raises(ValueError, match="pos"):
        ToFArray(NOISE_OFF).capture(pb_client, scene, np.zeros((2, 3)), IDENTITY)


def test_every_scene_gives_mostly_valid_returns_from_free_poses(pb_client):
    from envs.scenes import SCENE_NAMES
    rng = np.random.default_rng(0)
    for name in SCENE_NAMES:
        p.resetSimulation(physicsClientId=pb_client)
        scene = build_scene(name, pb_client, seed=1)
        tof = ToFArray()
        for pos in scene.sample_free(rng, 0.3, n=3):
            rng_mm, status = tof.capture(pb_client, scene, pos, yaw_to_quat(rng.uniform(-3, 3)), rng)
            assert rng_mm.dtype == np.uint16 and status.dtype == np.uint8
            assert set(np.unique(status)) <= {0, 4, 10, 255}
            assert np.all(rng_mm[status == 255] == 0)
            assert np.all((rng_mm[status != 255] >= 15) & (rng_mm[status != 255] <= 4000))
        assert np.mean(status != 255) > 0.2, name


@pytest.mark.parametrize("errors", [
    {},
    {"noise": False},
    {"reflectance_noise": True, "sensor_offset_std_mm": 3.0, "zone_offset_std_mm": 2.0, "range_scale_std": 0.01,
     "warmup_drift_mm": 8.0, "warmup_elapsed_max_s": 30.0, "misalignment_std_deg": 1.0, "ambient": 0.3},
    {"detection_softness": 0.15},
    {"noise": False, "detection_softness": 0.3},
])
def test_compiled_measurement_gives_the_numpy_paths_bits(pb_client, errors):
    """envs.tof_kernel against ToFArray._measure on the same casts and draws, frame after frame (the status memory
    included), in the office and the meeting room (glass: specular returns), with the datasheet errors, none, every
    per-flight and shot-noise term, and the soft detection (`flight`'s)."""
    cfg = ToFConfig(**errors)
    for name in ("office", "meeting_room"):
        p.resetSimulation(physicsClientId=pb_client)
        scene = build_scene(name, pb_client, seed=2)
        rng = np.random.default_rng(5)
        compiled, reference = ToFArray(cfg), ToFArray(cfg)
        compiled.reset(np.random.default_rng(1))
        reference.reset(np.random.default_rng(1))
        calls = []
        reference._measure_compiled = lambda *a: calls.append(a) or reference._measure(*a)
        for k, pos in enumerate(scene.sample_free(rng, 0.3, n=12)):
            quat = rotvec_to_quat(rng.normal(0.0, 0.3, 3))
            got = compiled.capture(pb_client, scene, pos, quat, np.random.default_rng(k), t_s=0.1 * k)
            want = reference.capture(pb_client, scene, pos, quat, np.random.default_rng(k), t_s=0.1 * k)
            for g, w in zip(got, want):
                assert g.dtype == w.dtype and g.shape == w.shape
                np.testing.assert_array_equal(g, w)
            np.testing.assert_array_equal(compiled.last_signal_ratio, reference.last_signal_ratio)
            np.testing.assert_array_equal(compiled._prev_valid, reference._prev_valid)
        assert len(calls) == 12  # the reference went through the numpy path every frame
        assert np.isin(want[1], (STATUS_VALID, STATUS_NEW)).any()


def test_compiled_view_rays_are_the_rotated_zone_rays_of_each_views_pose():
    """envs.tof_kernel.view_rays against quat_to_matrix and numpy products: one pose for every view and one each,
    unit and unnormalised quaternions (the matrix normalises), within float64 rounding."""
    from envs.tof_kernel import view_rays

    rng = np.random.default_rng(3)
    dirs_b = rng.normal(size=(6, 64, 3))
    origin_b = rng.normal(size=(6, 3)) * 0.02
    for k in range(40):
        quat = rng.normal(size=(6, 4)) if k % 2 else np.tile(rng.normal(size=4), (6, 1))
        if k % 4 < 2:
            quat /= np.linalg.norm(quat, axis=1, keepdims=True)
        pos = rng.normal(size=(6, 3))
        start, dirs = np.empty((384, 3)), np.empty((384, 3))
        view_rays(pos, quat, origin_b, dirs_b, start, dirs)
        rot = quat_to_matrix(quat)
        want_start = np.repeat(pos + np.einsum("vij,vj->vi", rot, origin_b), 64, axis=0)
        want_dirs = np.einsum("vij,vkj->vki", rot, dirs_b).reshape(-1, 3)
        np.testing.assert_allclose(start, want_start, rtol=0, atol=1e-14)
        np.testing.assert_allclose(dirs, want_dirs, rtol=0, atol=1e-14)
