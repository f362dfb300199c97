"""Open-loop evaluation on the 4-7 m test segments (paper, Experiments A.1 and A.3).

Each test flight is cut into segments of 4-7 m (:func:`estimator.data.segment_bounds`). An estimator
predicts the increments of a whole segment at once (the model's whole-sequence form; strapdown from
the segment's true initial velocity), the increments are integrated (Eq. 1) from the segment's true
initial pose, and ATE_p, RPE_p, RPE_R and EDR are computed against the truth without alignment; ATE_p
also after the rigid alignment of evo's ``--align`` (estimator.metrics.ate_p_aligned).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from estimator import preprocess
from estimator.constants import FRAME_DT_S, GRAVITY_MPS2
from estimator.data import FlightSequence, segment_sequences
from estimator.metrics import aggregate, conditional_agreement, increment_agreement, trajectory_metrics
from estimator.imu_calibration import model_imu
from estimator.model import TIOFormer
from estimator.pose import integrate
from estimator.rotations import matrix_to_quat
from estimator.strapdown import strapdown
from estimator.streaming import ROTATIONS, gyro_delta_phi

Degrade = Callable[[np.ndarray, np.ndarray, np.random.Generator], tuple[np.ndarray, np.ndarray]]
# Non-learned references: IMU strapdown dead reckoning, and "zero_motion" (the pose held at the start:
# the score of an estimator that has learnt no motion at all).
ESTIMATORS = ("strapdown", "zero_motion")
AGREEMENT_HORIZONS = (1, 15)  # frames: one ToF frame and one second (estimator.metrics.increment_agreement)
# Views whose boresight lies along body x, y, z (docs/design.md section 4: front/back, right/left, down/up).
AXIS_VIEWS = ((0, 2), (1, 4), (3, 5))
# Conditions of the one-second agreement (estimator.metrics.conditional_agreement): name -> (per-frame
# quantity, lo, hi). "views": per axis, the larger valid-zone share (status 0 or 10) of the two views along
# it; "yaw": the true yaw rate magnitude [rad/s]. Bounds are ours, chosen to split the test flights into
# clearly seen / barely seen and straight / turning stretches.
CONDITIONS = {
    "views < 50 %": ("views", 0.0, 0.5),
    "views >= 80 %": ("views", 0.8, 1.0 + 1e-9),
    "yaw < 0.05 rad/s": ("yaw", 0.0, 0.05),
    "yaw >= 0.2 rad/s": ("yaw", 0.2, np.inf),
}
CONDITION_HORIZON = 15  # frames (one second)
# Inference-time probes of what a trained model draws on (ablate_inputs): one modality's information removed.
INPUT_ABLATIONS = ("imu_at_rest", "tof_static")


def ablate_inputs(x: torch.Tensor, imu: torch.Tensor, mode: str) -> tuple[torch.Tensor, torch.Tensor]:
    """The model inputs with one modality's information removed; x (..., 6, 4, 8, 8) (Eq. 3), imu (..., 8, 6).

    ``imu_at_rest``: every IMU sample reads rest (gyro 0, specific force +g on body z), the ToF unchanged.
    ``tof_static``: the scene is still seen but never moves (D_{t-1} := D_t, the gated difference 0), the
    IMU unchanged. Returns new tensors (the inputs are not modified)."""
    if mode == "imu_at_rest":
        rest = torch.zeros_like(imu)
        rest[..., 5] = GRAVITY_MPS2
        return x, rest
    if mode == "tof_static":
        still = x.clone()
        still[..., 0, :, :] = x[..., 1, :, :]
        still[..., 2, :, :] = 0.0
        return still, imu
    raise ValueError(f"input ablation {mode!r}; expected one of {INPUT_ABLATIONS}")


@torch.no_grad()
def model_outputs(
    model: TIOFormer, seq: FlightSequence, degrade: Degrade | None = None, rng: np.random.Generator | None = None,
    ablate: str | None = None,
) -> dict[str, np.ndarray | None]:
    """The model's whole-flight outputs as float64 numpy: ``delta_p`` (T-1, 3) [m], ``delta_phi`` (T-1, 3)
    [rad] and ``view_attn`` (T-1, heads, V) of the IMU-guided fusion (None for the other fusions).

    ``degrade(range_m, A, rng) -> (range_m, A)`` (e.g. ``estimator.augment.pixel_loss`` bound to a
    ratio and mode) is applied to the (T, 6, 8, 8) arrays after the reliability mask, before imputation.
    ``ablate`` (one of INPUT_ABLATIONS) removes one modality's information from the model inputs
    (:func:`ablate_inputs`). A model with ``imu_calibration="at_rest"`` takes the IMU windows less the
    flight's ``seq.imu_offset``.
    """
    range_m, a = preprocess.raw_to_metric(seq.range_mm, seq.status)
    if degrade is not None:
        if rng is None:
            raise ValueError("a degradation needs a numpy Generator (rng)")
        r_np, a_np = degrade(range_m.numpy(), a.numpy(), rng)
        range_m, a = torch.as_tensor(r_np, dtype=torch.float32), torch.as_tensor(a_np, dtype=torch.float32)
    dtype = next(model.parameters()).dtype
    device = next(model.parameters()).device
    range_m, a = range_m[None].to(device, dtype), a[None].to(device, dtype)
    x = preprocess.preprocess_sequence(range_m, a)
    imu = torch.as_tensor(seq.imu[1:], dtype=dtype, device=device)[None]
    imu = model_imu(imu, torch.as_tensor(seq.imu_offset, dtype=dtype, device=device)[None], model.config.imu_calibration)
    if ablate is not None:
        x, imu = ablate_inputs(x, imu, ablate)
    was_training = model.training
    model.eval()
    out = model(x, imu, preprocess.view_validity(a[:, 1:]))
    model.train(was_training)
    attn = out.get("view_attn")
    return {"delta_p": out["delta_p"][0].double().cpu().numpy(), "delta_phi": out["delta_phi"][0].double().cpu().numpy(),
            "view_attn": None if attn is None else attn[0].double().cpu().numpy()}


def predict_increments(
    model: TIOFormer, seq: FlightSequence, degrade: Degrade | None = None, rng: np.random.Generator | None = None,
    ablate: str | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Model increments (delta_p (T-1, 3) [m], delta_phi (T-1, 3) [rad]) float64 of a whole flight
    (:func:`model_outputs` without the attention)."""
    out = model_outputs(model, seq, degrade, rng, ablate)
    return out["delta_p"], out["delta_phi"]


def strapdown_increments(seq: FlightSequence) -> tuple[np.ndarray, np.ndarray]:
    """Strapdown increments of a flight from its true initial pose and velocity."""
    out = strapdown(seq.imu[1:], seq.pos[0], seq.quat[0], seq.vel[0])
    return out["delta_p"], out["delta_phi"]


def frame_conditions(status: np.ndarray, true_dphi: np.ndarray) -> dict[str, np.ndarray]:
    """Per-frame condition quantities of a flight's increments 1..T-1 from its status codes (T, 6, 8, 8) and
    true rotation increments (T-1, 3) [rad], each (T-1, 3) (one column per body axis): ``views`` (the larger
    valid-zone share of the two views along the axis) and ``yaw`` (the true yaw rate magnitude [rad/s], the
    same in every column)."""
    valid = np.isin(status[1:], (preprocess.STATUS_VALID, preprocess.STATUS_NEW)).mean(axis=(-2, -1))
    views = np.stack([valid[:, list(pair)].max(axis=1) for pair in AXIS_VIEWS], axis=1)
    yaw = np.abs(true_dphi[:, 2]) / FRAME_DT_S
    return {"views": views, "yaw": np.repeat(yaw[:, None], 3, axis=1)}


def evaluate(
    estimator: TIOFormer | str,
    test_seqs: list[FlightSequence],
    segment: bool = True,
    degrade: Degrade | None = None,
    seed: int = 0,
    name: str | None = None,
    keep_trajectories: bool = True,
    ablate: str | None = None,
    rotation: str = "model",
) -> dict:
    """Open-loop metrics of an estimator on test flights.

    Args:
        estimator: a TIOFormer, or ``"strapdown"`` for IMU dead reckoning.
        test_seqs: test flights.
        segment: cut the flights into 4-7 m segments (the paper's protocol); False evaluates whole flights.
        degrade: optional ToF degradation ``(range_m, A, rng) -> (range_m, A)`` (model only); segment k
            uses ``numpy.random.default_rng([seed, k])``.
        seed: seed of the degradation draws.
        name: the method's name in the table row (default: ``"TIO-Former"`` or the estimator string).
        keep_trajectories: include the estimated and true positions of each segment.
        ablate: optional input ablation of the model (one of INPUT_ABLATIONS, :func:`ablate_inputs`).
        rotation: ``"model"`` (the model's delta_phi) or ``"gyro"``: the attitude increments of the IMU windows
            less the flight's at-rest offsets (estimator.streaming.gyro_delta_phi), with the model's delta_p, as
            estimator.StreamingOdometry's ``rotation="gyro"`` (model only).

    Returns:
        dict with ``per_sequence`` (metrics dict per segment, with ``name``, ``scene``, ``trajectory``),
        ``aggregate`` (means over segments, failure rate), ``by_trajectory`` and ``by_scene`` (the same
        per group), ``row`` (the table row: method, ATE_p, RPE_p, RPE_R, EDR, failure rate, count),
        ``agreement`` (per horizon in AGREEMENT_HORIZONS, per-axis corr and slope of the predicted against the
        true body-frame increments: :func:`estimator.metrics.increment_agreement`),
        ``agreement_by_condition`` (the one-second agreement over only the windows of each CONDITIONS bin:
        :func:`estimator.metrics.conditional_agreement`), ``agreement_by_trajectory`` (the one-second
        agreement per trajectory kind) and,
        if kept, ``trajectories``: per segment ``name``, ``t`` (T,) frame times [s]
        (:meth:`FlightSequence.frame_times`), ``pos_est`` (T, 3), ``quat_est`` (T, 4), ``pos_gt`` (T, 3),
        ``quat_gt`` (T, 4) as float64 numpy arrays (quaternions x y z w; the estimate integrated from the
        segment's true initial pose, the positions whose ATE_p is ``per_sequence``'s).
    """
    if isinstance(estimator, str):
        if estimator not in ESTIMATORS:
            raise ValueError(f"estimator must be a TIOFormer or one of {ESTIMATORS}, got {estimator!r}")
        if degrade is not None or ablate is not None:
            raise ValueError("ToF degradations and input ablations apply to a model, not to the references")
    elif not isinstance(estimator, TIOFormer):
        raise ValueError(f"estimator must be a TIOFormer or one of {ESTIMATORS}, got {type(estimator).__name__}")
    if rotation not in ROTATIONS or (rotation == "gyro" and isinstance(estimator, str)):
        raise ValueError(f"rotation={rotation!r}: expected 'model', or 'gyro' for a model")
    if ablate is not None and ablate not in INPUT_ABLATIONS:
        raise ValueError(f"input ablation {ablate!r}; expected one of {INPUT_ABLATIONS}")
    segs = segment_sequences(test_seqs) if segment else list(test_seqs)
    if not segs:
        raise ValueError(f"no evaluation segment of 4-7 m in {len(test_seqs)} test flights")

    per_seq, trajs, pred_dp, true_dp, conds = [], [], [], [], []
    for k, seg in enumerate(segs):
        if isinstance(estimator, str):
            if estimator == "strapdown":
                dp, dphi = strapdown_increments(seg)
            else:
                dp = dphi = np.zeros((seg.num_frames - 1, 3))
        else:
            dp, dphi = predict_increments(estimator, seg, degrade, np.random.default_rng([seed, k]), ablate)
            if rotation == "gyro":
                dphi = gyro_delta_phi(seg.imu[1:] - np.asarray(seg.imu_offset, dtype=np.float64))
        rot_gt = seg.rot
        pred_dp.append(dp)
        target_dp, target_dphi = seg.targets()
        true_dp.append(target_dp)
        conds.append(frame_conditions(seg.status, target_dphi))
        pos_est, rot_est = integrate(dp, dphi, seg.pos[0], rot_gt[0])
        m = trajectory_metrics(pos_est, rot_est, seg.pos, rot_gt)
        m.update(name=seg.name, scene=seg.scene, trajectory=seg.trajectory)
        per_seq.append(m)
        if keep_trajectories:
            trajs.append({"name": seg.name, "t": seg.frame_times(), "pos_est": pos_est, "quat_est": matrix_to_quat(rot_est),
                          "pos_gt": seg.pos.copy(), "quat_gt": seg.quat.copy()})

    def groups(key: str) -> dict:
        return {g: aggregate([m for m in per_seq if m[key] == g]) for g in sorted({m[key] for m in per_seq})}

    agg = aggregate(per_seq)
    method = name or (estimator if isinstance(estimator, str) else "TIO-Former")
    row = {"method": method} | {k: agg[k] for k in ("ate_p", "ate_p_aligned", "rpe_p", "rpe_r_deg", "edr_pct",
                                                    "failure_rate_pct", "num_sequences")}
    agreement = {h: increment_agreement(pred_dp, true_dp, h) for h in AGREEMENT_HORIZONS}
    by_condition = {name: conditional_agreement(pred_dp, true_dp, [c[key] for c in conds], lo, hi, CONDITION_HORIZON)
                    for name, (key, lo, hi) in CONDITIONS.items()}
    kinds = [m["trajectory"] for m in per_seq]
    by_kind = {g: increment_agreement([p for p, k in zip(pred_dp, kinds) if k == g],
                                      [t for t, k in zip(true_dp, kinds) if k == g], CONDITION_HORIZON)
               for g in sorted(set(kinds)) if any(len(t) >= CONDITION_HORIZON for t, k in zip(true_dp, kinds) if k == g)}
    out = {"per_sequence": per_seq, "aggregate": agg, "by_trajectory": groups("trajectory"), "by_scene": groups("scene"),
           "row": row, "agreement": agreement, "agreement_by_condition": by_condition,
           "agreement_by_trajectory": by_kind}
    if keep_trajectories:
        out["trajectories"] = trajs
    return out
