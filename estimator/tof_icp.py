"""Frame-to-frame ToF odometry by point-to-plane ICP: a classical, learning-free baseline of how much motion the
six 8x8 arrays carry on their own.

Geometry (docs/design.md section 4, re-derived here; tests/test_tof_icp.py checks it against envs/tof.py): view v
has boresight b, image up u and image right r = b x u in the body frame (FLU) and sits ``mount_offset_m`` along b
from the body origin. Zone (i, j) reports the perpendicular depth d along b of its centre ray
b + a_j r + e_i u, a_j = (j - cx) / fx, e_i = (cy - i) / fy, fx = fy = 4 / tan(FoV / 2), cx = cy = 3.5, so its
point in the body frame is o_v + d (b + a_j r + e_i u): no normalisation, the depth is the b-component.

Per frame pair (t-1, t):

1. Back-projection of the valid zones (status 0 or 10, 15 mm <= d <= 4000 mm) of both frames.
2. Normals of frame t-1 from each zone's 3x3 grid neighbourhood within its view (principal component analysis of
   the depth-continuous valid neighbours), oriented towards the sensor; zones with too few neighbours, a
   non-planar or line-like patch, a grazing normal or (``reject_edges``) a depth jump beside them are unusable.
3. Projective association: frame t's point x (body t) maps into body t-1 as q = dR x + dp (the convention of
   estimator.data.relative_motion: dR = R_{t-1}^T R_t, dp = R_{t-1}^T (p_t - p_{t-1})), is projected into the same
   view of frame t-1 and paired with the nearest zone; pairs whose predicted depth differs from that zone's by more
   than the depth gate, or whose zone has no usable normal, are rejected.
4. Gauss-Newton on r = n^T (q - y) over (dphi, dp) (6-DoF, mode a) or dp alone with dR from a prior (mode b),
   Huber weights, and a Gaussian prior on each parameter that holds unconstrained directions at the prior (zero,
   or the given rotation) instead of letting them explode. A translation eigen-direction is unconstrained when the
   data alone (the rotation block eliminated) give it less information than ``degenerate_min_points`` perfectly
   aligned points would; a body axis is reported degenerate in a frame when more than half of it (squared) lies in
   the unconstrained directions (a corridor's long axis, 45 deg or less away from the body axis).

All frame pairs of a flight are solved at once (arrays over frames, views and zones). :func:`icp_increments` is
numpy only; :func:`evaluate_icp` scores it with the project's 4-7 m segments, Eq. 1 and metrics (estimator.data,
estimator.pose, estimator.metrics).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from estimator.data import FlightSequence, segment_bounds
from estimator.metrics import aggregate, ate_p, trajectory_metrics
from estimator.pose import integrate
from estimator.rotations import matrix_to_quat, quat_to_matrix, quat_to_rotvec, rotvec_to_quat
from estimator.streaming import gyro_delta_phi
from estimator.view_geometry import (BORESIGHT, FOV_DEG, GRID, IMAGE_RIGHT, IMAGE_UP, MOUNT_OFFSET_M, NUM_VIEWS,
                                     VIEW_AXES_T, VIEW_NAMES, focal, zone_coordinates)

VALID_STATUS = (0, 10)  # docs/design.md section 4: 0 valid, 10 valid and newly acquired
CLAMP_POINTS = 1e6  # point-equivalents of the prior along a degenerate direction: holds it at the prior
LEVER_M = 1.0  # m, lever arm that puts rotation information in point-equivalents (a scene ~1 m away)


@dataclass(frozen=True)
class IcpConfig:
    """Point-to-plane ICP settings. Sensor values follow docs/design.md section 4; the rest are engineering
    estimates for 8x8 zones of ~5.6 deg at 0.3-4 m and a drone moving <= ~2 m/s (<= 0.13 m per frame)."""

    fov_deg: float = FOV_DEG  # deg, square FoV of each array (docs/design.md section 4)
    mount_offset_m: float = MOUNT_OFFSET_M  # m, sensor origin along its boresight from the body origin (section 4)
    min_mm: float = 15.0  # mm, shortest valid depth (section 4, the paper's mask bound)
    max_mm: float = 4000.0  # mm, longest valid depth (section 4)
    iterations: int = 6  # Gauss-Newton iterations per frame pair (engineering estimate; converged by ~4)
    continuity_m: float = 0.08  # m, neighbours within this + continuity_rel * depth share a surface (estimate)
    continuity_rel: float = 0.05  # fraction of depth added to continuity_m (estimate: a 60 deg oblique wall)
    min_neighbours: int = 5  # of the 9 zones of the 3x3 patch, the least for a normal (estimate)
    max_planarity: float = 0.05  # smallest / middle patch eigenvalue above this: not a plane (estimate)
    min_spread: float = 0.05  # middle / largest patch eigenvalue below this: a line, no normal (estimate)
    min_cos_incidence: float = 0.1  # |cos| of the ray-normal angle below this: grazing, unusable (~84 deg)
    reject_edges: bool = True  # a target zone beside a depth jump is unusable (its footprint straddles two surfaces)
    gate_m: float = 0.25  # m, largest predicted-vs-target depth difference of a pair (> one frame's motion)
    gate_rel: float = 0.05  # fraction of depth added to gate_m (estimate)
    huber_m: float = 0.01  # m, Huber threshold of the point-to-plane residual (~2 sigma of flight ToF noise at 1 m)
    huber_rel: float = 0.01  # fraction of depth added to huber_m (flight noise 0.5 % of depth, 1-sigma)
    residual_sigma_m: float = 0.01  # m, residual scale that converts the priors into point-equivalents (estimate)
    translation_prior_m: float = 0.05  # m, 1-sigma prior on dp about its prior (zero): ~0.75 m/s over one frame
    rotation_prior_rad: float = 0.1  # rad, 1-sigma prior on dphi about zero in mode a (~1.5 rad/s over a frame)
    degenerate_min_points: float = 3.0  # marginal information of an axis below this many aligned points: degenerate

    def __post_init__(self) -> None:
        def positive(name: str, allow_zero: bool = False) -> float:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not math.isfinite(v):
                raise ValueError(f"IcpConfig.{name}={v!r} must be a finite number")
            if v < 0 or (v == 0 and not allow_zero):
                raise ValueError(f"IcpConfig.{name}={v} must be {'>= 0' if allow_zero else '> 0'}")
            return float(v)

        if not 0.0 < positive("fov_deg") < 180.0:
            raise ValueError(f"IcpConfig.fov_deg={self.fov_deg} must be in (0, 180) deg")
        positive("mount_offset_m", allow_zero=True)
        if not 0.0 <= positive("min_mm", allow_zero=True) < positive("max_mm"):
            raise ValueError(f"IcpConfig min_mm={self.min_mm}, max_mm={self.max_mm}: need 0 <= min_mm < max_mm")
        if isinstance(self.iterations, bool) or not isinstance(self.iterations, (int, np.integer)) or self.iterations < 1:
            raise ValueError(f"IcpConfig.iterations={self.iterations!r} must be an integer >= 1")
        if isinstance(self.min_neighbours, bool) or not isinstance(self.min_neighbours, (int, np.integer)) \
                or not 3 <= self.min_neighbours <= 9:
            raise ValueError(f"IcpConfig.min_neighbours={self.min_neighbours!r} must be an integer in [3, 9]")
        for name in ("continuity_m", "gate_m", "huber_m", "residual_sigma_m", "translation_prior_m",
                     "rotation_prior_rad"):
            positive(name)
        for name in ("continuity_rel", "gate_rel", "huber_rel", "degenerate_min_points"):
            positive(name, allow_zero=True)
        for name in ("max_planarity", "min_spread", "min_cos_incidence"):
            if not 0.0 <= positive(name, allow_zero=True) < 1.0:
                raise ValueError(f"IcpConfig.{name}={getattr(self, name)} must be in [0, 1)")
        if not isinstance(self.reject_edges, bool):
            raise ValueError(f"IcpConfig.reject_edges={self.reject_edges!r} must be True or False")

    @property
    def focal(self) -> float:
        """fx = fy = 4 / tan(FoV / 2) [zones] (docs/design.md section 4)."""
        return focal(self.fov_deg)


def zone_rays(config: IcpConfig = IcpConfig()) -> np.ndarray:
    """Zone-centre rays (6, 8, 8, 3) in the body frame, scaled to unit boresight component: depth d along b gives
    the point o_v + d * ray."""
    a, e = zone_coordinates(config.fov_deg)
    return (BORESIGHT[:, None, None, :] + a[None, None, :, None] * IMAGE_RIGHT[:, None, None, :]
            + e[None, :, None, None] * IMAGE_UP[:, None, None, :])


def sensor_origins(config: IcpConfig = IcpConfig()) -> np.ndarray:
    """Sensor origins (6, 3) in the body frame [m]."""
    return config.mount_offset_m * BORESIGHT


def back_project(range_mm: np.ndarray, status: np.ndarray, config: IcpConfig = IcpConfig()
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Body-frame points of the valid zones.

    range_mm, status: (..., 6, 8, 8). Returns (points (..., 6, 8, 8, 3) [m], depth (..., 6, 8, 8) [m], valid
    (..., 6, 8, 8) bool: status 0 or 10 and min_mm <= depth <= max_mm); invalid zones' points are NaN."""
    range_mm = np.asarray(range_mm)
    status = np.asarray(status)
    if range_mm.shape[-3:] != (NUM_VIEWS, GRID, GRID) or status.shape != range_mm.shape:
        raise ValueError(f"range_mm {range_mm.shape} and status {status.shape} must both be (..., 6, 8, 8)")
    d_mm = range_mm.astype(np.float64)
    valid = np.isin(status, VALID_STATUS) & (d_mm >= config.min_mm) & (d_mm <= config.max_mm)
    depth = np.where(valid, 1e-3 * d_mm, np.nan)
    pts = sensor_origins(config)[:, None, None, :] + depth[..., None] * zone_rays(config)
    return pts, depth, valid


def _neighbourhood(a: np.ndarray) -> np.ndarray:
    """The 3x3 grid neighbourhood of every zone, (8, 8, 9, ...) from (8, 8, ...) (zone axes first); NaN outside the
    grid."""
    padded = np.pad(a, [(1, 1), (1, 1)] + [(0, 0)] * (a.ndim - 2), constant_values=np.nan)
    return np.stack([padded[1 + di:1 + di + GRID, 1 + dj:1 + dj + GRID] for di in (-1, 0, 1) for dj in (-1, 0, 1)],
                    axis=2)


def surface_normals(points: np.ndarray, depth: np.ndarray, valid: np.ndarray, config: IcpConfig = IcpConfig()
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals (..., 6, 8, 8, 3) from each zone's depth-continuous 3x3 neighbours, oriented towards the sensor,
    and the mask (..., 6, 8, 8) of zones whose normal is usable (see the module docstring)."""
    lead = points.shape[:-4]
    # Zone axes first so the neighbourhood shifts act on them: (8, 8, ..., 6, 3).
    p = np.moveaxis(points.reshape(-1, NUM_VIEWS, GRID, GRID, 3), (2, 3), (0, 1))
    d = np.moveaxis(depth.reshape(-1, NUM_VIEWS, GRID, GRID), (2, 3), (0, 1))
    nb_p = _neighbourhood(p)  # (8, 8, 9, N, 6, 3)
    nb_d = _neighbourhood(d)  # (8, 8, 9, N, 6)
    with np.errstate(invalid="ignore"):
        near = np.abs(nb_d - d[:, :, None]) <= config.continuity_m + config.continuity_rel * d[:, :, None]
    near &= np.isfinite(nb_d)
    jump = (np.isfinite(nb_d) & ~near).any(axis=2)  # a valid neighbour on another surface
    count = near.sum(axis=2)
    x = np.where(near[..., None], nb_p, 0.0)
    mean = x.sum(axis=2) / np.maximum(count, 1)[..., None]
    dev = np.where(near[..., None], x - mean[:, :, None], 0.0)
    cov = np.empty(mean.shape + (3,))
    for i in range(3):
        for j in range(i, 3):
            cov[..., i, j] = cov[..., j, i] = (dev[..., i] * dev[..., j]).sum(axis=2)
    cov /= np.maximum(count, 1)[..., None, None]
    evals, evecs = np.linalg.eigh(cov)  # ascending
    normal = evecs[..., :, 0]
    ray = np.moveaxis(zone_rays(config), (1, 2), (0, 1))[:, :, None]  # (8, 8, 1, 6, 3)
    ray_u = ray / np.linalg.norm(ray, axis=-1, keepdims=True)
    cos_inc = (normal * ray_u).sum(axis=-1)
    normal = np.where(cos_inc[..., None] > 0, -normal, normal)
    with np.errstate(invalid="ignore", divide="ignore"):
        ok = (np.isfinite(d) & (count >= config.min_neighbours)
              & (evals[..., 0] <= config.max_planarity * evals[..., 1])
              & (evals[..., 1] >= config.min_spread * evals[..., 2])
              & (np.abs(cos_inc) >= config.min_cos_incidence))
    if config.reject_edges:
        ok &= ~jump
    normal = np.moveaxis(normal, (0, 1), (2, 3)).reshape(*lead, NUM_VIEWS, GRID, GRID, 3)
    ok = np.moveaxis(ok, (0, 1), (2, 3)).reshape(*lead, NUM_VIEWS, GRID, GRID)
    return normal, ok & valid


def _rot(phi: np.ndarray) -> np.ndarray:
    return quat_to_matrix(rotvec_to_quat(phi))


@dataclass
class _Pairs:
    """Associated pairs of one Gauss-Newton iteration, (K, 6, 64) arrays."""

    use: np.ndarray
    q: np.ndarray
    rx: np.ndarray
    n: np.ndarray
    r: np.ndarray
    w: np.ndarray
    counts: dict = field(default_factory=dict)


def _associate(src: np.ndarray, src_ok: np.ndarray, rot: np.ndarray, trans: np.ndarray, tgt: np.ndarray,
               config: IcpConfig) -> _Pairs:
    """Project frame t's points (K, 6, 64, 3), moved by (rot, trans), into frame t-1's grid of the same view and pair
    them with its zones; ``tgt`` (K, 6, 64, 9) packs each target zone's point, normal, depth, usable-normal and valid
    flags."""
    k = src.shape[0]
    rx = (src.reshape(k, -1, 3) @ np.swapaxes(rot, 1, 2)).reshape(src.shape)  # (K, 6, 64, 3)
    q = rx + trans[:, None, None, :]
    local = (q - sensor_origins(config)[None, :, None, :]) @ VIEW_AXES_T[None]  # (b, r, u) components
    z = local[..., 0]
    c = (GRID - 1) / 2.0
    with np.errstate(invalid="ignore", divide="ignore"):
        jj = np.rint(local[..., 1] / z * config.focal + c)
        ii = np.rint(c - local[..., 2] / z * config.focal)
        in_grid = src_ok & (z > 0) & (jj >= 0) & (jj < GRID) & (ii >= 0) & (ii < GRID)
    zone = np.where(in_grid, ii * GRID + jj, 0).astype(np.intp)
    t = np.take_along_axis(tgt, zone.reshape(k, NUM_VIEWS, -1)[..., None], axis=2)  # (K, 6, 64, 9)
    y, n, d_t = t[..., 0:3], t[..., 3:6], t[..., 6]
    t_valid = in_grid & (t[..., 8] > 0)
    t_ok = t_valid & (t[..., 7] > 0)
    gated = t_ok & (np.abs(z - d_t) <= config.gate_m + config.gate_rel * d_t)
    r = np.where(gated, (n * (q - y)).sum(axis=-1), 0.0)
    scale = config.huber_m + config.huber_rel * d_t
    w = np.where(gated, np.minimum(1.0, scale / np.maximum(np.abs(r), 1e-12)), 0.0)
    g3 = gated[..., None]
    counts = {"source": src_ok.sum(axis=(1, 2)), "in_grid": in_grid.sum(axis=(1, 2)),
              "target_valid": t_valid.sum(axis=(1, 2)), "target_normal": t_ok.sum(axis=(1, 2)),
              "paired": gated.sum(axis=(1, 2)), "paired_per_view": gated.sum(axis=2)}
    return _Pairs(use=gated, q=q, rx=np.where(g3, rx, 0.0), n=np.where(g3, n, 0.0), r=r, w=w, counts=counts)


def icp_increments(range_mm: np.ndarray, status: np.ndarray, rot_prior: np.ndarray | None = None,
                   config: IcpConfig = IcpConfig()) -> tuple[np.ndarray, np.ndarray, dict]:
    """Frame-to-frame ToF odometry of one flight by point-to-plane ICP (module docstring).

    Args:
        range_mm: (T, 6, 8, 8) ToF depths [mm] (uint16 as stored, or any numeric dtype); status: (T, 6, 8, 8) codes.
        rot_prior: None (mode a: 6-DoF, rotation estimated with a zero-mean prior) or (T-1, 3) body-frame rotation
            increments delta_phi_t = log(R_{t-1}^T R_t) [rad] taken as known (mode b: translation only), e.g. the
            true ones or the gyro's (estimator.streaming.gyro_delta_phi).
        config: the ICP settings.

    Returns:
        delta_p (T-1, 3) [m] and delta_phi (T-1, 3) [rad], the body-frame increments of estimator.data.relative_motion
        for t = 1..T-1, and ``info``: ``degenerate`` (T-1, 3) bool per body axis (more than half of it, squared, in
        the unconstrained translation directions), ``info_points`` (T-1, 3) the
        marginal information of each translation axis in point-equivalents, ``weak_directions`` (T-1,) the number
        of translation eigen-directions below ``degenerate_min_points`` and ``weak_projector`` (T-1, 3, 3) the
        projector onto them, ``pairs`` (T-1,) and
        ``pairs_per_view`` (T-1, 6) associated pairs of the last iteration, ``source_valid`` (T-1,) valid zones of
        frame t, ``funnel`` (dict of (T-1,) counts: source, in_grid, target_valid, target_normal, paired),
        ``valid_fraction`` (T, 6) valid-zone share per view, ``normal_fraction`` (T, 6) share of zones with a usable
        normal.
    """
    range_mm = np.asarray(range_mm)
    status = np.asarray(status)
    if range_mm.ndim != 4 or range_mm.shape[1:] != (NUM_VIEWS, GRID, GRID) or status.shape != range_mm.shape:
        raise ValueError(f"range_mm {range_mm.shape} and status {status.shape} must both be (T, 6, 8, 8)")
    if range_mm.shape[0] < 2:
        raise ValueError(f"icp_increments needs at least 2 frames, got T={range_mm.shape[0]}")
    return _solve(_frame_geometry(range_mm, status, config), rot_prior, config)


def _frame_geometry(range_mm: np.ndarray, status: np.ndarray, config: IcpConfig) -> dict:
    """Points, depths, normals and masks of a flight's frames (computed once, shared by the modes)."""
    pts, depth, valid = back_project(range_mm, status, config)
    normal, normal_ok = surface_normals(pts, depth, valid, config)
    return {"pts": pts, "depth": depth, "valid": valid, "normal": normal, "normal_ok": normal_ok}


def _weak_prior(info: np.ndarray, base: float, config: IcpConfig) -> np.ndarray:
    """Prior information (K, 3, 3) [point-equivalents]: ``base`` along well-constrained eigen-directions of ``info``
    (K, 3, 3), a clamp of CLAMP_POINTS along those with less than ``degenerate_min_points`` (held at the prior)."""
    evals, evecs = np.linalg.eigh(info)
    p = np.where(evals < config.degenerate_min_points, CLAMP_POINTS, base)
    return (evecs * p[:, None, :]) @ np.swapaxes(evecs, 1, 2)


def _schur(h: np.ndarray, keep: slice, drop: slice, drop_prior: np.ndarray) -> np.ndarray:
    """Information of the ``keep`` block of (K, 6, 6) ``h`` with the ``drop`` block (plus its prior) eliminated."""
    h_dd = h[:, drop, drop] + drop_prior
    return h[:, keep, keep] - h[:, keep, drop] @ np.linalg.solve(h_dd, h[:, drop, keep])


def _solve(geom: dict, rot_prior: np.ndarray | None, config: IcpConfig) -> tuple[np.ndarray, np.ndarray, dict]:
    """Gauss-Newton over all frame pairs of a flight at once (see :func:`icp_increments`)."""
    pts, depth, valid, normal, normal_ok = (geom[key] for key in ("pts", "depth", "valid", "normal", "normal_ok"))
    k = pts.shape[0] - 1
    six_dof = rot_prior is None
    if not six_dof:
        rot_prior = np.asarray(rot_prior, dtype=np.float64)
        if rot_prior.shape != (k, 3) or not np.isfinite(rot_prior).all():
            raise ValueError(f"rot_prior must be (T-1, 3) = ({k}, 3) finite rotation vectors [rad], got {rot_prior.shape}")
    src = np.nan_to_num(pts[1:].reshape(k, NUM_VIEWS, GRID * GRID, 3))
    src_ok = valid[1:].reshape(k, NUM_VIEWS, GRID * GRID)
    tgt = np.concatenate([np.nan_to_num(pts[:-1]), np.nan_to_num(normal[:-1]), np.nan_to_num(depth[:-1])[..., None],
                          normal_ok[:-1, ..., None], valid[:-1, ..., None]], axis=-1).reshape(k, NUM_VIEWS, GRID * GRID, 9)

    rot = np.broadcast_to(np.eye(3), (k, 3, 3)).copy() if six_dof else _rot(rot_prior)
    trans = np.zeros((k, 3))
    phi = np.zeros((k, 3))
    # Priors in point-equivalents: a parameter with prior sigma s weighs as (residual_sigma / s)^2 aligned points.
    t_base = (config.residual_sigma_m / config.translation_prior_m) ** 2
    r_base = (config.residual_sigma_m / config.rotation_prior_rad) ** 2 * LEVER_M**-2
    rr, tt = slice(0, 3), slice(3, 6)
    eye = np.eye(3)

    def normal_equations(pairs: _Pairs) -> tuple[np.ndarray, np.ndarray]:
        jac = np.concatenate([np.cross(pairs.rx, pairs.n), pairs.n], axis=-1).reshape(k, -1, 6)
        wj = pairs.w.reshape(k, -1, 1) * jac
        return np.swapaxes(wj, 1, 2) @ jac, (np.swapaxes(wj, 1, 2) @ pairs.r.reshape(k, -1, 1))[..., 0]

    for _ in range(config.iterations):
        pairs = _associate(src, src_ok, rot, trans, tgt, config)
        h, g = normal_equations(pairs)
        if six_dof:
            p_t = _weak_prior(_schur(h, tt, rr, r_base * eye), t_base, config)
            p_r = _weak_prior(_schur(h, rr, tt, p_t), r_base, config)
            h = h.copy()
            h[:, rr, rr] += p_r
            h[:, tt, tt] += p_t
            g = g + np.concatenate([(p_r @ phi[..., None])[..., 0], (p_t @ trans[..., None])[..., 0]], axis=1)
            step = -np.linalg.solve(h, g[..., None])[..., 0]
            rot = _rot(step[:, :3]) @ rot
            phi = quat_to_rotvec(matrix_to_quat(rot))
            trans = trans + step[:, 3:]
        else:
            p_t = _weak_prior(h[:, tt, tt], t_base, config)
            step = -np.linalg.solve(h[:, tt, tt] + p_t, (g[:, tt] + (p_t @ trans[..., None])[..., 0])[..., None])[..., 0]
            trans = trans + step
    pairs = _associate(src, src_ok, rot, trans, tgt, config)
    h, _ = normal_equations(pairs)
    h_tt = _schur(h, tt, rr, r_base * eye) if six_dof else h[:, tt, tt]
    info_points = 1.0 / np.diagonal(np.linalg.inv(h_tt + 1e-9 * eye), axis1=1, axis2=2)
    evals, evecs = np.linalg.eigh(h_tt)
    weak = evals < config.degenerate_min_points
    weak_projector = (evecs * weak[:, None, :]) @ np.swapaxes(evecs, 1, 2)
    delta_phi = phi if six_dof else rot_prior.copy()
    info = {
        "degenerate": np.diagonal(weak_projector, axis1=1, axis2=2) > 0.5,
        "info_points": info_points,
        "weak_directions": weak.sum(axis=1),
        "weak_projector": weak_projector,
        "pairs": pairs.counts["paired"],
        "pairs_per_view": pairs.counts["paired_per_view"],
        "source_valid": pairs.counts["source"],
        "funnel": {key: pairs.counts[key] for key in ("source", "in_grid", "target_valid", "target_normal", "paired")},
        "valid_fraction": valid.mean(axis=(-2, -1)),
        "normal_fraction": normal_ok.mean(axis=(-2, -1)),
    }
    return trans, delta_phi, info


# ----------------------------------------------------------------------------------------------
# Evaluation on recorded flights: the project's segments, Eq. 1 and metrics.

MODES = ("tof", "true_rot", "gyro")  # mode a; mode b with the true rotation; mode b with the gyro's


def _mode_prior(seq: FlightSequence, mode: str) -> np.ndarray | None:
    if mode == "tof":
        return None
    if mode == "true_rot":
        return seq.targets()[1]
    if mode == "gyro":
        return gyro_delta_phi(seq.imu[1:] - np.asarray(seq.imu_offset, dtype=np.float64))
    raise ValueError(f"ICP mode {mode!r}; expected one of {MODES}")


def _axis_stats(pred: np.ndarray, true: np.ndarray) -> dict:
    err = pred - true
    sst = ((true - true.mean(axis=0)) ** 2).sum(axis=0)
    corr = [float(np.corrcoef(pred[:, a], true[:, a])[0, 1]) if pred[:, a].std() > 0 else float("nan") for a in range(3)]
    return {"rms": np.sqrt((err**2).mean(axis=0)).tolist(), "true_rms": np.sqrt((true**2).mean(axis=0)).tolist(),
            "corr": corr, "r2": (1.0 - (err**2).sum(axis=0) / sst).tolist(), "frames": int(len(true))}


def evaluate_icp(seqs: list[FlightSequence], modes: tuple[str, ...] = MODES, config: IcpConfig = IcpConfig()) -> dict:
    """ICP odometry of each flight in every mode, scored per body axis on the per-frame increments and by the
    open-loop metrics of the 4-7 m segments (estimator.data.segment_bounds; Eq. 1 from each segment's true initial
    pose, estimator.pose.integrate; estimator.metrics.trajectory_metrics and aggregate).

    Returns, per mode: ``frames`` (per-axis ``rms`` [m], ``true_rms`` [m], ``corr``, ``r2`` of the body-frame
    translation increments, all frames and per scene under ``by_scene``), ``segments`` (``aggregate`` and
    ``by_scene``), ``degenerate_pct`` per axis, and ``limits`` (valid, normal and pairing shares, and the
    increment RMS error of degenerate and constrained frames per axis, and ``ate_filled``: the segment ATE with the
    increments' unconstrained components taken from the truth, a diagnostic of how much of the ATE the degenerate
    frames cause)."""
    for mode in modes:
        if mode not in MODES:
            raise ValueError(f"ICP mode {mode!r}; expected one of {MODES}")
    out: dict = {}
    geoms = [_frame_geometry(seq.range_mm, seq.status, config) for seq in seqs]
    for mode in modes:
        rows: list[dict] = []
        per_seg: list[dict] = []
        for seq, geom in zip(seqs, geoms):
            dp, dphi, info = _solve(geom, _mode_prior(seq, mode), config)
            true_dp, _ = seq.targets()
            rows.append({"scene": seq.scene, "dp": dp, "true": true_dp, "info": info})
            rot_gt = seq.rot
            # Diagnostic: the unconstrained directions' components replaced by the truth.
            filled = dp + (info["weak_projector"] @ (true_dp - dp)[..., None])[..., 0]
            for a, b in segment_bounds(seq.pos):
                pos_est, rot_est = integrate(dp[a:b], dphi[a:b], seq.pos[a], rot_gt[a])
                m = trajectory_metrics(pos_est, rot_est, seq.pos[a:b + 1], rot_gt[a:b + 1])
                pos_fill, _ = integrate(filled[a:b], dphi[a:b], seq.pos[a], rot_gt[a])
                m.update(scene=seq.scene, trajectory=seq.trajectory, ate_filled=ate_p(pos_fill, seq.pos[a:b + 1]))
                per_seg.append(m)

        def frames_of(sel: list[dict]) -> dict:
            return _axis_stats(np.concatenate([r["dp"] for r in sel]), np.concatenate([r["true"] for r in sel]))

        scenes = sorted({r["scene"] for r in rows})
        deg = np.concatenate([r["info"]["degenerate"] for r in rows])
        err = np.concatenate([r["dp"] - r["true"] for r in rows])
        funnel = {key: float(np.concatenate([r["info"]["funnel"][key] for r in rows]).sum()) for key in
                  ("source", "in_grid", "target_valid", "target_normal", "paired")}
        limits = {
            "valid_fraction_per_view": np.concatenate([r["info"]["valid_fraction"] for r in rows]).mean(axis=0).tolist(),
            "normal_fraction_per_view": np.concatenate([r["info"]["normal_fraction"] for r in rows]).mean(axis=0).tolist(),
            "pairs_per_view": np.concatenate([r["info"]["pairs_per_view"] for r in rows]).mean(axis=0).tolist(),
            "funnel_share": {key: v / max(funnel["source"], 1.0) for key, v in funnel.items()},
            "rms_degenerate": [float(np.sqrt((err[deg[:, a], a] ** 2).mean())) if deg[:, a].any() else float("nan")
                               for a in range(3)],
            "rms_constrained": [float(np.sqrt((err[~deg[:, a], a] ** 2).mean())) if (~deg[:, a]).any() else float("nan")
                                for a in range(3)],
            "ate_filled": float(np.mean([m["ate_filled"] for m in per_seg])),
            "ate_filled_by_scene": {sc: float(np.mean([m["ate_filled"] for m in per_seg if m["scene"] == sc]))
                                    for sc in scenes},
            "weak_directions_pct": [float(100.0 * np.mean(np.concatenate([r["info"]["weak_directions"] for r in rows]) == n))
                                    for n in range(4)],
            "degenerate_pct_by_scene": {s: (100.0 * np.concatenate([r["info"]["degenerate"] for r in rows
                                                                     if r["scene"] == s]).mean(axis=0)).tolist()
                                        for s in scenes},
        }
        out[mode] = {
            "frames": frames_of(rows) | {"by_scene": {s: frames_of([r for r in rows if r["scene"] == s]) for s in scenes}},
            "segments": {"aggregate": aggregate(per_seg),
                         "by_scene": {s: aggregate([m for m in per_seg if m["scene"] == s]) for s in scenes}},
            "degenerate_pct": (100.0 * deg.mean(axis=0)).tolist(),
            "limits": limits,
        }
    return out


def format_report(result: dict) -> str:
    """The :func:`evaluate_icp` result as text tables (per mode: per-axis figures overall and per scene)."""
    lines = []
    for mode, r in result.items():
        f, seg = r["frames"], r["segments"]
        lines.append(f"== mode {mode}: {f['frames']} frames, {seg['aggregate']['num_sequences']} segments")
        lines.append(f"{'scene':<14}{'rms x':>8}{'rms y':>8}{'rms z':>8} mm |{'corr x':>7}{'corr y':>7}{'corr z':>7} |"
                     f"{'R2 x':>6}{'R2 y':>6}{'R2 z':>6} |{'ATE m':>7}{'EDR %':>7}{'fail%':>6} |{'deg% x':>7}{'y':>5}{'z':>5}")
        for name, fr, sg, dg in [("all", f, seg["aggregate"], r["degenerate_pct"])] + [
                (s, f["by_scene"][s], seg["by_scene"][s], r["limits"]["degenerate_pct_by_scene"][s]) for s in f["by_scene"]]:
            lines.append(f"{name:<14}" + "".join(f"{1e3 * v:8.1f}" for v in fr["rms"]) + "    |"
                         + "".join(f"{v:7.2f}" for v in fr["corr"]) + " |" + "".join(f"{v:6.2f}" for v in fr["r2"])
                         + f" |{sg['ate_p']:7.3f}{sg['edr_pct']:7.1f}{sg['failure_rate_pct']:6.0f} |"
                         + "".join(f"{v:7.1f}" if i == 0 else f"{v:5.1f}" for i, v in enumerate(dg)))
        lim = r["limits"]
        lines.append("  true increment rms [mm]: " + " ".join(f"{1e3 * v:.1f}" for v in f["true_rms"]))
        lines.append("  rms error degenerate / constrained frames [mm]: " + " ".join(
            f"{a}: {1e3 * d:.1f}/{1e3 * c:.1f}" for a, d, c in zip("xyz", lim["rms_degenerate"], lim["rms_constrained"])))
        lines.append("  ATE [m] with the unconstrained directions' increments from the truth: all "
                     f"{lim['ate_filled']:.3f}; " + " ".join(f"{sc} {v:.3f}" for sc, v in lim["ate_filled_by_scene"].items()))
        lines.append("  frames with 0/1/2/3 unconstrained translation directions [%]: "
                     + " ".join(f"{v:.1f}" for v in lim["weak_directions_pct"]))
        lines.append("  valid share per view: " + " ".join(f"{n} {v:.2f}" for n, v in zip(VIEW_NAMES, lim["valid_fraction_per_view"])))
        lines.append("  usable-normal share per view: " + " ".join(f"{n} {v:.2f}" for n, v in zip(VIEW_NAMES, lim["normal_fraction_per_view"])))
        lines.append("  pairs per frame per view: " + " ".join(f"{n} {v:.1f}" for n, v in zip(VIEW_NAMES, lim["pairs_per_view"])))
        lines.append("  association funnel (share of valid source zones): " + " ".join(
            f"{k} {v:.2f}" for k, v in lim["funnel_share"].items()))
    return "\n".join(lines)
