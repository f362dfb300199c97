"""Reliability-aware ToF preprocessing of TIO-Former (paper Sec. III-B, Eq. 2-3), in torch, batched.

One step function, `preprocess_step`, serves both the streaming estimator and training:
`preprocess_sequence` loops it over time, so the two forms agree exactly.

Pipeline per frame t and per 8x8 grid (view):

1. Reliability (Eq. 2): A_t = 1[0.015 <= d <= 4.0 m] * {1 if s == 0, 0.5 if s == 10, 0 otherwise}.
2. Causal imputation -> filled grid D~_t. The paper fills invalid pixels "using valid spatial neighbours
   and preceding measurements" and excludes status-10 pixels as donors; the exact rule used here:
   - a pixel with A > 0 keeps its measured range;
   - an invalid pixel (A == 0) takes the mean range of its valid 8-neighbours in the same grid whose
     A == 1 (status 0; status-10 pixels, A == 0.5, are not donors);
   - if it has no such neighbour, it keeps its previous filled value D~_{t-1} (causal: earlier frames only);
   - if there is no previous frame (the first frame of a sequence or after a reset), it takes the mean of
     the grid's A == 1 pixels, or 0 m when the grid has none.
   Imputed pixels keep A = 0, so the network can tell imputed values from observations.
3. Bilateral gated difference and input (Eq. 3):
   X_t = [D~_{t-1}, D~_t, A_{t-1} * A_t * (D~_t - D~_{t-1}), A_{t-1} * A_t], shape (..., 6, 4, 8, 8), metres.
   The first three channels are Eq. 3's; the fourth, the gate itself, tells a zone seen twice at the same range
   (difference 0, gate > 0) from one not seen (gate 0): the learned view encoder reads the first three
   (TIOFormerConfig.range_input), the range-flow geometry (estimator.range_flow) all four.

Ranges stay in metres (d = 1e-3 d_mm) without normalisation, as the paper keeps the metric scale.
The training helper applies its augmentation masks to (range_m, A) before calling these functions (zeroing
range and A of dropped pixels), so they take (range_m, A); `raw_to_metric` makes those from the sensor's
uint16 millimetres and status codes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

RANGE_MIN_M = 0.015  # m, lower mask bound of Eq. 2 (paper; VL53L5CX-class minimum range)
RANGE_MAX_M = 4.0  # m, upper mask bound of Eq. 2 (paper; sensor's maximum range)
STATUS_VALID = 0  # verified valid return (paper's status convention, docs/design.md section 4)
STATUS_NEW = 10  # valid but newly acquired target (not valid in the previous frame)
STATUS_NO_TARGET = 255  # no target; range reads 0
WEIGHT_NEW = 0.5  # reliability weight of a status-10 pixel (Eq. 2)
MM_TO_M = 1e-3  # d = 1e-3 d_mm (paper Sec. III-A)
NUM_VIEWS = 6
GRID = 8
X_CHANNELS = 4  # channels of the model input X_t (step 3 above)

_GRID_SHAPE = (NUM_VIEWS, GRID, GRID)


@dataclass
class ImputeState:
    """Causal preprocessing state: the previous frame's filled grid and reliability.

    prev_filled: (B, 6, 8, 8) metres; prev_A: (B, 6, 8, 8) in {0, 0.5, 1};
    has_prev: (B,) bool, False for an env whose previous frame is unknown (just reset): such an env's
    next frame uses the first-frame imputation rule and yields no model input.
    """

    prev_filled: torch.Tensor
    prev_A: torch.Tensor
    has_prev: torch.Tensor

    def where(self, keep_new: torch.Tensor, old: "ImputeState") -> "ImputeState":
        """Per env: this state where keep_new (B,) is True, else `old`'s (as MemoryState.where)."""
        grid = keep_new.reshape(-1, 1, 1, 1)
        return ImputeState(torch.where(grid, self.prev_filled, old.prev_filled),
                           torch.where(grid, self.prev_A, old.prev_A), torch.where(keep_new, self.has_prev, old.has_prev))


# Name used in the shared contract (/tmp/tio_spec.md); same class.
ImputationState = ImputeState


def _check_grid(name: str, t: torch.Tensor, lead: int | None = None) -> None:
    if not isinstance(t, torch.Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if tuple(t.shape[-3:]) != _GRID_SHAPE or (lead is not None and t.dim() != lead + 3):
        want = "(" + ", ".join(["B", "T"][: (lead or 1)]) + ", 6, 8, 8)"
        raise ValueError(f"{name} must have shape {want}, got {tuple(t.shape)}")


def raw_to_metric(range_mm, status) -> tuple[torch.Tensor, torch.Tensor]:
    """(range_m float32, A float32) from raw ranges [mm] (uint16 or float) and status codes, any leading shape.

    Non-finite ranges (possible only in float input) count as no target: A = 0 and range 0 m.
    """
    range_mm = torch.as_tensor(np.asarray(range_mm) if not isinstance(range_mm, torch.Tensor) else range_mm)
    status = torch.as_tensor(np.asarray(status) if not isinstance(status, torch.Tensor) else status)
    if range_mm.shape != status.shape:
        raise ValueError(f"range_mm shape {tuple(range_mm.shape)} != status shape {tuple(status.shape)}")
    return metric_reliability(range_mm.to(torch.float32), status)


def metric_reliability(range_mm: torch.Tensor, status: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """`raw_to_metric` on tensors without conversion or checks (traced into the streaming graphs):
    range_mm float [mm], status codes (integer or float; a non-finite code is no target), same shape.
    A non-finite range reads 0 m, which the window of Eq. 2 excludes (A = 0)."""
    r = torch.where(torch.isfinite(range_mm), range_mm, torch.zeros_like(range_mm)) * MM_TO_M
    return r, reliability(r, status)


def reliability(range_m: torch.Tensor, status: torch.Tensor) -> torch.Tensor:
    """Reliability mask A (Eq. 2), same shape and float dtype as range_m [m]; status: integer codes, or floats
    holding them (compared as they are: a NaN code is no code, A = 0)."""
    if not isinstance(range_m, torch.Tensor) or not isinstance(status, torch.Tensor):
        raise ValueError("reliability expects torch tensors for range_m and status")
    if range_m.shape != status.shape:
        raise ValueError(f"range_m shape {tuple(range_m.shape)} != status shape {tuple(status.shape)}")
    dtype = range_m.dtype if range_m.is_floating_point() else torch.float32
    in_window = (range_m >= RANGE_MIN_M) & (range_m <= RANGE_MAX_M)  # False for NaN
    w = torch.where(status == STATUS_VALID, 1.0, torch.where(status == STATUS_NEW, WEIGHT_NEW, 0.0)).to(dtype)
    return w * in_window.to(dtype)


def _box3(x: torch.Tensor) -> torch.Tensor:
    """3x3 box sums over the last two axes with zero padding (separable shifted adds: on 8x8 grids this
    costs a fraction of a conv2d call, and counts stay exact integers)."""
    xp = F.pad(x, (1, 1, 1, 1))
    rows = xp[..., :-2, :] + xp[..., 1:-1, :] + xp[..., 2:, :]
    return rows[..., :-2] + rows[..., 1:-1] + rows[..., 2:]


def impute(
    range_m: torch.Tensor,
    A: torch.Tensor,
    prev_filled: torch.Tensor | None,
    has_prev: torch.Tensor | None = None,
) -> torch.Tensor:
    """Causally imputed grids D~_t (B, 6, 8, 8) [m] by the rule in the module docstring.

    range_m, A: (B, 6, 8, 8). prev_filled: (B, 6, 8, 8) or None (no previous frame for any env).
    has_prev: optional (B,) bool choosing per env between prev_filled and the first-frame rule.
    """
    _check_grid("range_m", range_m, 1)
    _check_grid("A", A, 1)
    b = range_m.shape[0]
    valid = A > 0
    donor = A == 1.0  # status-0 pixels only (status 10 has A = 0.5)
    r_valid = torch.where(valid, range_m, torch.zeros_like(range_m))
    r_donor = torch.where(donor, range_m, torch.zeros_like(range_m))
    donor_f = donor.to(range_m.dtype)

    # 3x3 box sums of donor ranges and donor counts; the centre is never a donor for an invalid pixel.
    sums = _box3(torch.stack([r_donor, donor_f], dim=2))
    nb_sum, nb_cnt = sums[:, :, 0], sums[:, :, 1]
    nb_mean = nb_sum / nb_cnt.clamp_min(1.0)

    # First-frame fallback: the grid's mean over A == 1 pixels, 0 m if there are none.
    g_cnt = donor_f.sum(dim=(-2, -1), keepdim=True)
    g_mean = r_donor.sum(dim=(-2, -1), keepdim=True) / g_cnt.clamp_min(1.0)
    first = g_mean.expand_as(range_m)
    if prev_filled is None:
        fallback = first
    else:
        _check_grid("prev_filled", prev_filled, 1)
        if has_prev is None:
            fallback = prev_filled
        else:
            fallback = torch.where(has_prev.reshape(b, 1, 1, 1), prev_filled, first)
    imputed = torch.where(nb_cnt > 0, nb_mean, fallback)
    return torch.where(valid, r_valid, imputed)


def gated_input(
    prev_filled: torch.Tensor, filled: torch.Tensor, prev_A: torch.Tensor, A: torch.Tensor
) -> torch.Tensor:
    """Eq. 3 and its gate: X_t = [D~_{t-1}, D~_t, A_{t-1} A_t (D~_t - D~_{t-1}), A_{t-1} A_t], shape
    (..., 6, 4, 8, 8) [m, m, m, -]."""
    gate = prev_A * A
    return torch.stack([prev_filled, filled, gate * (filled - prev_filled), gate], dim=-3)


def init_state(batch: int, dtype=torch.float32, device=None) -> ImputeState:
    """An empty preprocessing state (no previous frame) for `batch` envs."""
    z = torch.zeros(batch, *_GRID_SHAPE, dtype=dtype, device=device)
    return ImputeState(z, z.clone(), torch.zeros(batch, dtype=torch.bool, device=device))


def preprocess_step(
    range_m: torch.Tensor, A: torch.Tensor, state: ImputeState | None
) -> tuple[torch.Tensor | None, ImputeState]:
    """One causal preprocessing step.

    range_m, A: (B, 6, 8, 8) [m], reliability. state: the previous step's state, or None for the first frame.
    Returns (X (B, 6, 4, 8, 8), new_state); X is None when state is None (the first frame only fills the
    previous frame). With a state whose has_prev is False for some envs, X is returned for all envs but
    those envs' rows are meaningless (their previous frame is unknown) and the caller must ignore them.
    """
    _check_grid("range_m", range_m, 1)
    _check_grid("A", A, 1)
    if state is None:
        filled = impute(range_m, A, None)
        b = range_m.shape[0]
        return None, ImputeState(filled, A, torch.ones(b, dtype=torch.bool, device=range_m.device))
    filled = impute(range_m, A, state.prev_filled, state.has_prev)
    x = gated_input(state.prev_filled, filled, state.prev_A, A)
    return x, ImputeState(filled, A, torch.ones_like(state.has_prev))


def preprocess_sequence(range_m: torch.Tensor, A: torch.Tensor) -> torch.Tensor:
    """X (B, T-1, 6, 4, 8, 8) from range_m, A (B, T, 6, 8, 8), by looping `preprocess_step` over T.

    X[:, k] is the model input of frame k + 1 (built from frames k and k + 1).
    """
    _check_grid("range_m", range_m, 2)
    _check_grid("A", A, 2)
    if range_m.shape != A.shape:
        raise ValueError(f"range_m shape {tuple(range_m.shape)} != A shape {tuple(A.shape)}")
    t_len = range_m.shape[1]
    if t_len < 2:
        raise ValueError(f"preprocess_sequence needs T >= 2 frames, got T = {t_len}")
    state = None
    xs = []
    for t in range(t_len):
        x, state = preprocess_step(range_m[:, t], A[:, t], state)
        if x is not None:
            xs.append(x)
    return torch.stack(xs, dim=1)


def view_validity(A: torch.Tensor) -> torch.Tensor:
    """(..., 6) bool: views with at least one valid pixel (A > 0) in A (..., 6, 8, 8); the view mask of the
    mean_pool fusion ablation (pass view_validity(A[:, 1:]) with preprocess_sequence's X)."""
    return (A > 0).flatten(-2).any(-1)


def preprocess_raw_sequence(range_mm, status) -> tuple[torch.Tensor, torch.Tensor]:
    """(X (B, T-1, 6, 4, 8, 8), A (B, T, 6, 8, 8)) from raw (B, T, 6, 8, 8) or (T, 6, 8, 8) mm + status."""
    range_m, A = raw_to_metric(range_mm, status)
    if range_m.dim() == 4:
        range_m, A = range_m.unsqueeze(0), A.unsqueeze(0)
    return preprocess_sequence(range_m, A), A
