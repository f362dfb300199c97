"""Direct depth odometry of one ToF frame pair from the range-flow constraint: the geometric evidence the
TIO-Former's optional geometry token (TIOFormerConfig.geometry) reads beside the learned view encoder.

A static point seen by zone (i, j) of a view moves in the body frame by dP = -dp - dphi x P between frames
(dp, dphi: the body increments of estimator.data.relative_motion). With the zone's normalised image coordinates
(a, e) = (P_r, P_u) / P_b (a along image right r, e along image up u, depth D = P_b along the boresight b), the
depth seen at the fixed zone changes by the range-flow constraint (Horn and Harris 1991; Spies, Jaehne and Barron
2002; used for range-camera odometry by Jaimez and Gonzalez-Jimenez, DIFODO, IEEE RA-L 2016):

    dD = dP_b - D_a da - D_e de,  da = (dP_r - a dP_b) / D,  de = (dP_u - e dP_b) / D
       = k . dP,  k = (1 + (a D_a + e D_e) / D) b - (D_a / D) r - (D_e / D) u

with D_a, D_e the depth gradients in normalised coordinates. Every zone valid in both frames (the gate A_{t-1} A_t
of Eq. 3 > 0) whose neighbours lie on the same surface gives one linear equation in (dp, dphi):
dD = -k . dp + (k x P) . dphi. The weighted least-squares solution with a Gaussian prior (two Huber re-weightings)
and the information it rests on are the features; in an exported graph the 6x6 solve is ONNX Runtime's
com.microsoft.Inverse (estimator.export).

Views follow docs/design.md section 4 (boresight and image up per view, FoV 45 deg, sensors 2 cm along their
boresight from the body origin), as estimator.tof_icp re-derives them.
"""

from __future__ import annotations

import functools

import torch
import torch.nn.functional as F

from .view_geometry import BORESIGHT, IMAGE_RIGHT, IMAGE_UP, MOUNT_OFFSET_M, NUM_VIEWS, focal, zone_coordinates

FOCAL = focal()  # zones per unit normalised coordinate, 4 / tan(22.5 deg) (docs/design.md section 4)
CONTINUITY_M = 0.12  # m, neighbours within this + CONTINUITY_REL * depth share a surface (chosen on the flight
# collection's validation flights: a zone's 8x8 footprint spans 0.1-0.4 m at 1-4 m, and a tilted or curved
# surface steps more than 8 cm between neighbours)
CONTINUITY_REL = 0.05  # fraction of depth (estimator.tof_icp.IcpConfig.continuity_rel)
MAX_STEP_M = 0.25  # m, largest depth change of one zone between frames read as motion (3.75 m/s over a 15 Hz frame)
SIGMA_M = 0.02  # m, constant part of a constraint's 1-sigma residual: the flight preset's repeatability,
# max(3 mm, 0.5 % of depth) (envs/realism.py), plus the linearised constraint's error over a zone's footprint
# (depth gradients from neighbours 0.1-0.4 m apart), which dominates; chosen on the flight collection's
# validation flights
SIGMA_REL = 0.005  # fraction of depth, the range-proportional part (the flight preset's 0.5 %)
HUBER_K = 1.0  # Huber threshold in sigmas of the residual (chosen on the flight collection's validation flights)
PRIOR_TRANSLATION_M = 0.05  # m, 1-sigma prior on dp about zero: ~0.75 m/s over one 15 Hz frame
PRIOR_ROTATION_RAD = 0.1  # rad, 1-sigma prior on dphi about zero: ~1.5 rad/s over one frame
INFO_REF_M = 0.01  # m, residual scale that turns information into point-equivalents (features are log1p of them)
HUBER_PASSES = 4  # re-weighted solves after the first (chosen with HUBER_K on the same validation flights)
_PRIOR_INFO = [[(PRIOR_TRANSLATION_M if i < 3 else PRIOR_ROTATION_RAD) ** -2 if i == j else 0.0 for j in range(6)]
               for i in range(6)]  # 1 / m^2 and 1 / rad^2 on the diagonal
NUM_FEATURES = 6 + 6 + NUM_VIEWS  # solution (dp, dphi) scaled, log1p info diagonal, share of used zones per view


@functools.lru_cache(maxsize=8)
def _geometry(dtype: torch.dtype, device) -> tuple[torch.Tensor, ...]:
    """Zone coordinates a (1, 1, 8), e (1, 8, 1), the views' axes b, r, u and sensor origins (6, 1, 1, 3) [m]."""
    a_j, e_i = zone_coordinates()
    a = torch.tensor(a_j, dtype=torch.float64).reshape(1, 1, -1)  # per column j
    e = torch.tensor(e_i, dtype=torch.float64).reshape(1, -1, 1)  # per row i
    b, r, u = (torch.tensor(m, dtype=torch.float64).reshape(NUM_VIEWS, 1, 1, 3) for m in (BORESIGHT, IMAGE_RIGHT, IMAGE_UP))
    origin = torch.tensor(MOUNT_OFFSET_M * BORESIGHT, dtype=torch.float64).reshape(NUM_VIEWS, 1, 1, 3)
    return tuple(t.to(dtype=dtype, device=device) for t in (a, e, b, r, u, origin))


@functools.lru_cache(maxsize=8)
def _prior(dtype: torch.dtype, device) -> torch.Tensor:
    """(6, 6) prior information, a constant of the graph."""
    return torch.tensor(_PRIOR_INFO, dtype=dtype, device=device)


def _gradient(d: torch.Tensor, ok: torch.Tensor, dim: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Finite difference of d (..., 8, 8) along grid axis dim (-1 columns, -2 rows) per zone step, central where
    both neighbours are on the zone's surface, one-sided where one is; and whether any was."""
    pad = (1, 1, 0, 0) if dim == -1 else (0, 0, 1, 1)
    dp_, okp = F.pad(d, pad), F.pad(ok, pad)
    n = d.shape[dim]
    fwd = dp_.narrow(dim, 2, n)
    bwd = dp_.narrow(dim, 0, n)
    thr = CONTINUITY_M + CONTINUITY_REL * d
    ok_f = (okp.narrow(dim, 2, n) > 0) & (ok > 0) & ((fwd - d).abs() < thr)
    ok_b = (okp.narrow(dim, 0, n) > 0) & (ok > 0) & ((d - bwd).abs() < thr)
    central = 0.5 * (fwd - bwd)
    g = torch.where(ok_f & ok_b, central, torch.where(ok_f, fwd - d, torch.where(ok_b, d - bwd, torch.zeros_like(d))))
    return g, ok_f | ok_b


def _solve(h: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
    """x = h^-1 g for symmetric positive-definite h (N, 6, 6) and g (N, 6): one LAPACK call in PyTorch; in an
    exported graph the inverse (ONNX has no solve: estimator.export maps it to ONNX Runtime's contrib operator
    com.microsoft.Inverse) times g."""
    if torch.onnx.is_in_onnx_export():
        return (torch.linalg.inv(h) @ g.unsqueeze(-1)).squeeze(-1)
    return torch.linalg.solve(h, g)


def range_flow(x: torch.Tensor) -> dict[str, torch.Tensor]:
    """Range-flow solve of each frame pair.

    x: (N, 6, 4, 8, 8) model input of estimator.preprocess (D~_{t-1}, D~_t [m], gated difference, gate A_{t-1} A_t).
    Returns ``delta_p`` (N, 3) [m], ``delta_phi`` (N, 3) [rad] (prior-regularised; zero where nothing is seen),
    ``info`` (N, 6) the diagonal of the data information [1 / m^2, 1 / rad^2 per m^2 of residual] and ``used``
    (N, 6) the share of each view's zones in the solve.
    """
    a, e, b, r, u, origin = _geometry(x.dtype, x.device)
    prev, cur, gate = x[:, :, 0], x[:, :, 1], x[:, :, 3]
    both = (gate > 0).to(x.dtype)
    d = torch.where(both > 0, 0.5 * (prev + cur), torch.ones_like(cur))
    g_a, ok_a = _gradient(d, both, -1)
    g_e, ok_e = _gradient(d, both, -2)
    d_a = g_a * FOCAL  # a grows with the column
    d_e = -g_e * FOCAL  # e shrinks with the row
    dd = cur - prev
    kb = 1.0 + (a * d_a + e * d_e) / d
    k = kb.unsqueeze(-1) * b - (d_a / d).unsqueeze(-1) * r - (d_e / d).unsqueeze(-1) * u  # (N, 6, 8, 8, 3)
    ray = b + a.unsqueeze(-1) * r + e.unsqueeze(-1) * u
    p = origin + d.unsqueeze(-1) * ray
    jac = torch.cat([-k, torch.cross(k, p, dim=-1)], dim=-1)  # (N, 6, 8, 8, 6)
    sigma = SIGMA_M + SIGMA_REL * d
    use = both * (ok_a & ok_e).to(x.dtype) * (dd.abs() < MAX_STEP_M).to(x.dtype)
    w = use * gate / sigma**2
    n = x.shape[0]
    jf, wf, rf, sf = jac.reshape(n, -1, 6), w.reshape(n, -1), dd.reshape(n, -1), sigma.reshape(n, -1)
    prior_m = _prior(x.dtype, x.device)

    def weighted_solve(weight: torch.Tensor) -> torch.Tensor:
        wj = weight.unsqueeze(-1) * jf
        return _solve(wj.transpose(1, 2) @ jf + prior_m, (wj * rf.unsqueeze(-1)).sum(1))

    sol = weighted_solve(wf)
    for _ in range(HUBER_PASSES):  # Huber weights of the previous solution's residuals
        res = (rf - (jf * sol.unsqueeze(1)).sum(-1)).abs()
        sol = weighted_solve(wf * torch.where(res <= HUBER_K * sf, torch.ones_like(res), HUBER_K * sf / res.clamp_min(1e-9)))
    info = ((wf.unsqueeze(-1) * jf * jf).sum(1))
    return {"delta_p": sol[:, :3], "delta_phi": sol[:, 3:], "info": info,
            "used": use.flatten(2).mean(-1)}


def range_flow_features(x: torch.Tensor, delta_p_scale_m: float, delta_phi_scale_rad: float) -> torch.Tensor:
    """(N, NUM_FEATURES) network features of :func:`range_flow`: the solution over the model's output scales,
    log1p of the information diagonal in point-equivalents (residual scale INFO_REF_M; rotation through a 1 m
    lever) and the share of used zones per view."""
    out = range_flow(x)
    info_points = out["info"] * INFO_REF_M**2
    return torch.cat([out["delta_p"] / delta_p_scale_m, out["delta_phi"] / delta_phi_scale_rad,
                      torch.log1p(info_points), out["used"]], dim=-1)

