"""The open-loop metrics of docs/design.md section 10, numpy float64.

- ATE_p: RMSE of the position error of the trajectory integrated from the initial pose, no alignment [m].
- ATE_p aligned: the same RMSE after the rigid motion (rotation and translation, no scale) that minimises
  it (Umeyama 1991, "Least-squares estimation of transformation parameters between two point patterns";
  the alignment of evo's `evo_ape --align`) [m]. Trajectory benchmarks commonly report this form; the
  paper's Table I ATE:EDR proportions (0.26-0.40 of the endpoint error for every method, where an
  unaligned open-loop drift from a true start gives about 0.75) match it, not the unaligned one.
- RPE_p, RPE_R: RMSE over frames of the one-frame (66.7 ms) relative translation error norm [m] and
  relative rotation angle [deg]; with body-frame increments the translation error of
  ``(dT_gt)^-1 dT_est`` has norm ``||delta_p_est - delta_p_gt||``.
- EDR: ``||p_T - p_T_gt|| / L_gt * 100`` [%], L_gt the true path length; a flight fails when EDR > 20 %.

The trajectories they score come from the increments by Eq. 1 (estimator.pose).
"""

from __future__ import annotations

import numpy as np

from estimator.rotations import rotation_angle

FAILURE_EDR_PCT = 20.0  # paper, Fig. 5/6: failure rate = share of flights with EDR > 20 %
METRIC_KEYS = ("ate_p", "ate_p_aligned", "rpe_p", "rpe_r_deg", "edr_pct")


def path_length(pos: np.ndarray) -> float:
    """Length [m] of a (T, 3) path."""
    return float(np.linalg.norm(np.diff(np.asarray(pos, dtype=np.float64), axis=0), axis=-1).sum())


def ate_p(pos_est: np.ndarray, pos_gt: np.ndarray) -> float:
    """Position ATE [m]: RMSE of ||p_est - p_gt|| over frames, no alignment."""
    err = np.asarray(pos_est, dtype=np.float64) - np.asarray(pos_gt, dtype=np.float64)
    return float(np.sqrt(np.mean(np.sum(err**2, axis=-1))))


def rigid_alignment(pos_est: np.ndarray, pos_gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) of the rotation and translation minimising sum ||R p_est + t - p_gt||^2 over frames (Umeyama
    1991 without scale: SVD of the cross-covariance, its reflection removed). (T, 3) inputs."""
    a, b = np.asarray(pos_est, dtype=np.float64), np.asarray(pos_gt, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 2 or a.shape[1] != 3 or len(a) < 1:
        raise ValueError(f"rigid_alignment needs two (T, 3) position arrays of equal shape, got {a.shape}/{b.shape}")
    ma, mb = a.mean(axis=0), b.mean(axis=0)
    u, _, vt = np.linalg.svd((b - mb).T @ (a - ma))
    d = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    rot = u @ d @ vt
    return rot, mb - rot @ ma


def ate_p_aligned(pos_est: np.ndarray, pos_gt: np.ndarray) -> float:
    """Position ATE [m] after the rigid alignment of :func:`rigid_alignment` (evo's ``--align``)."""
    rot, t = rigid_alignment(pos_est, pos_gt)
    return ate_p(np.asarray(pos_est, dtype=np.float64) @ rot.T + t, pos_gt)


def rpe(
    pos_est: np.ndarray, rot_est: np.ndarray, pos_gt: np.ndarray, rot_gt: np.ndarray
) -> tuple[float, float]:
    """One-frame RPE: (RMSE of the relative translation error norm [m], RMSE of the relative rotation angle [deg])."""
    pos_est, rot_est = np.asarray(pos_est, np.float64), np.asarray(rot_est, np.float64)
    pos_gt, rot_gt = np.asarray(pos_gt, np.float64), np.asarray(rot_gt, np.float64)
    dp_est = np.einsum("tji,tj->ti", rot_est[:-1], np.diff(pos_est, axis=0))
    dp_gt = np.einsum("tji,tj->ti", rot_gt[:-1], np.diff(pos_gt, axis=0))
    dr_est = np.swapaxes(rot_est[:-1], -1, -2) @ rot_est[1:]
    dr_gt = np.swapaxes(rot_gt[:-1], -1, -2) @ rot_gt[1:]
    rpe_p = float(np.sqrt(np.mean(np.sum((dp_est - dp_gt) ** 2, axis=-1))))
    ang = rotation_angle(np.swapaxes(dr_gt, -1, -2) @ dr_est)
    return rpe_p, float(np.degrees(np.sqrt(np.mean(ang**2))))


def edr_pct(pos_est: np.ndarray, pos_gt: np.ndarray) -> float:
    """Endpoint drift rate [%]: ||p_T - p_T_gt|| / true path length * 100 (inf for a zero-length path)."""
    length = path_length(pos_gt)
    drift = float(np.linalg.norm(np.asarray(pos_est)[-1] - np.asarray(pos_gt)[-1]))
    return 100.0 * drift / length if length > 0 else float("inf")


def trajectory_metrics(
    pos_est: np.ndarray, rot_est: np.ndarray, pos_gt: np.ndarray, rot_gt: np.ndarray
) -> dict:
    """All metrics of one trajectory ((T, 3) positions, (T, 3, 3) rotations) as a dict.

    Keys: ate_p [m], ate_p_aligned [m], rpe_p [m], rpe_r_deg [deg], edr_pct [%], failed (EDR > 20 %), path_length_m,
    num_frames.
    """
    if np.shape(pos_est) != np.shape(pos_gt) or np.shape(rot_est) != np.shape(rot_gt) or len(pos_gt) < 2:
        raise ValueError(
            f"estimated and true trajectories must match with >= 2 frames, got {np.shape(pos_est)}/{np.shape(pos_gt)}"
        )
    rpe_p, rpe_r = rpe(pos_est, rot_est, pos_gt, rot_gt)
    edr = edr_pct(pos_est, pos_gt)
    return {
        "ate_p": ate_p(pos_est, pos_gt),
        "ate_p_aligned": ate_p_aligned(pos_est, pos_gt),
        "rpe_p": rpe_p,
        "rpe_r_deg": rpe_r,
        "edr_pct": edr,
        "failed": bool(edr > FAILURE_EDR_PCT),
        "path_length_m": path_length(pos_gt),
        "num_frames": int(len(pos_gt)),
    }


def aggregate(per_sequence: list[dict]) -> dict:
    """Mean (and std) of each metric over sequences, the failure rate [%] and the sequence count."""
    if not per_sequence:
        raise ValueError("aggregate needs at least one sequence's metrics")
    out: dict = {"num_sequences": len(per_sequence)}
    for key in METRIC_KEYS:
        vals = np.array([m[key] for m in per_sequence], dtype=np.float64)
        out[key] = float(vals.mean())
        out[key + "_std"] = float(vals.std())
    out["failure_rate_pct"] = 100.0 * float(np.mean([m["failed"] for m in per_sequence]))
    out["path_length_m"] = float(np.sum([m["path_length_m"] for m in per_sequence]))
    return out


def _window_sums(arrays: list[np.ndarray], horizon: int) -> list[np.ndarray]:
    """Each (T-1, k) array summed over its non-overlapping windows of ``horizon`` frames (the tail dropped)."""
    out = []
    for a in arrays:
        n = (len(a) // horizon) * horizon
        if n:
            a = np.asarray(a[:n], dtype=np.float64)
            out.append(a.reshape(-1, horizon, *a.shape[1:]).sum(axis=1))
    return out


def _axis_agreement(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """(Pearson correlation, slope through the origin) of predicted x on true y; NaN where undefined."""
    corr = float(np.corrcoef(x, y)[0, 1]) if len(x) > 1 and x.std() > 0 and y.std() > 0 else float("nan")
    slope = float(x @ y / (y @ y)) if y @ y > 0 else float("nan")
    return corr, slope


def _check_pairs(pred: list[np.ndarray], true: list[np.ndarray], horizon: int) -> None:
    if int(horizon) != horizon or horizon < 1:
        raise ValueError(f"horizon must be an integer >= 1 frame, got {horizon}")
    if len(pred) != len(true) or any(np.shape(p) != np.shape(t) for p, t in zip(pred, true)):
        raise ValueError("pred and true need one (T-1, 3) array per sequence, of equal shapes")


def increment_agreement(pred: list[np.ndarray], true: list[np.ndarray], horizon: int) -> dict:
    """Per-axis agreement of predicted and true body-frame translation increments, summed over
    non-overlapping windows of ``horizon`` frames within each sequence.

    pred, true: per sequence (T-1, 3) increments [m]. Returns ``corr`` (Pearson, per axis x, y, z; NaN for a
    constant prediction), ``slope`` (least-squares gain of prediction on truth through the origin: 1 is
    unbiased, below 1 shrinks the motion) and ``num_windows``.
    """
    _check_pairs(pred, true, horizon)
    sums_p, sums_t = _window_sums(pred, horizon), _window_sums(true, horizon)
    if not sums_p:
        raise ValueError(f"no sequence holds a window of {horizon} frames")
    sp, st = np.concatenate(sums_p), np.concatenate(sums_t)
    corr, slope = zip(*(_axis_agreement(sp[:, a], st[:, a]) for a in range(3)))
    return {"corr": list(corr), "slope": list(slope), "num_windows": int(len(sp))}


def conditional_agreement(pred: list[np.ndarray], true: list[np.ndarray], condition: list[np.ndarray],
                          lo: float, hi: float, horizon: int) -> dict:
    """:func:`increment_agreement` per axis over only the windows whose mean ``condition`` lies in [lo, hi).

    condition: per sequence (T-1, 3) per-frame values, one per axis (e.g. the valid-zone share of the views
    that see motion along that axis), averaged over each window. Returns per axis ``corr``, ``slope`` and
    ``num_windows`` (lists of 3; NaN for an axis with fewer than 2 windows in the bin).
    """
    _check_pairs(pred, true, horizon)
    if len(condition) != len(true) or any(np.shape(c) != np.shape(t) for c, t in zip(condition, true)):
        raise ValueError("condition needs one (T-1, 3) array per sequence, shaped like the increments")
    sums_p, sums_t = _window_sums(pred, horizon), _window_sums(true, horizon)
    if not sums_p:
        raise ValueError(f"no sequence holds a window of {horizon} frames")
    sp, st = np.concatenate(sums_p), np.concatenate(sums_t)
    cond = np.concatenate(_window_sums(condition, horizon)) / horizon
    corr, slope, count = [], [], []
    for a in range(3):
        m = (cond[:, a] >= lo) & (cond[:, a] < hi)
        c, s = _axis_agreement(sp[m, a], st[m, a]) if m.sum() >= 2 else (float("nan"), float("nan"))
        corr.append(c)
        slope.append(s)
        count.append(int(m.sum()))
    return {"corr": corr, "slope": slope, "num_windows": count}
