"""TIO-Former (paper Sec. III): reliability-aware ToF encoding, IMU-guided directional fusion and a Streaming
Causal Transformer with bounded memory, mapping per-frame inputs to body-frame increments (delta_p, delta_phi).

Per frame t (inputs from `estimator.preprocess`):
    e_t^(i) = f_D(X_t^(i)) + e_view^(i)                              Eq. 4, weight-shared 2-D CNN over 6 grids
    F_t = Tr_view([e_t^(1..6)])                                       Eq. 4, one cross-view Transformer layer
    h_t^I = f_I(imu_t)                                                3-layer 1-D CNN over the 8x6 window
    alpha_t^(i) = softmax_i(q_t . k_t^(i) / sqrt(d_head))             Eq. 5, per head
    z_t = LN(q_t + MHA(q_t, K_t, V_t))                                Eq. 5 (IMU-guided fusion)
    y_t = SCT(z_<=t)  (memory.py, Eq. 6-7);  (delta_p, delta_phi) = head(y_t)

Two forms: `forward` over whole sequences (training) and `step` with a fixed-size state (streaming); they
agree within float rounding (tests/test_model.py).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

import torch
from torch import nn

from .constants import GRAVITY_MPS2
from . import range_flow
from .preprocess import X_CHANNELS
from .memory import FeedForward, GRUMemory, MemorySpec, MemoryState, StreamingCausalTransformer

FUSIONS = ("cross_attention", "concat", "mean_pool")
INPUTS = ("tof_imu", "imu_only", "tof_only")
RANGE_INPUTS = ("single", "pair", "pair_gated")
# How the IMU window reaches f_I: as measured, or with the offsets of the flight's first window (taken at
# rest, docs/design.md section 7) removed, estimator.imu_calibration.imu_rest_offset.
IMU_CALIBRATIONS = ("none", "at_rest")
VIEW_VALUES = ("shared", "per_view")
# Geometric evidence: none (the paper's model); "range_flow", the range-flow solve of the frame pair and its
# information (estimator.range_flow) added to the fused token through a small MLP; "range_flow_gated", that token
# and the solve's translation blended into the head's, per body axis, by a learned gate (TIOFormer._head).
GEOMETRIES = ("none", "range_flow", "range_flow_gated")
# The range-flow gate starts as the information-weighted blend g = I / (I + GATE_PRIOR_POINTS) per axis, I the
# solve's information in point-equivalents (range_flow.INFO_REF_M): the head's own estimate counts as that many
# zones. 1.5 is the post-hoc blend's best (1 and 2 alike) on the flight collection's validation flights for a
# TIO-Former with the range-flow token: val ATE 0.393 m unblended -> 0.231 m; the MLP learns the correction to it.
GATE_PRIOR_POINTS = 1.5
# Channels of X_t = [D~_{t-1}, D~_t, gated diff] (Eq. 3) each range representation feeds f_D (paper Table:
# "Single frame D_t", "Metric pair [D_{t-1}, D_t]", and the full 3-channel input).
RANGE_CHANNELS = {"single": (1,), "pair": (0, 1), "pair_gated": (0, 1, 2)}


@dataclass(frozen=True)
class TIOFormerConfig:
    """TIO-Former hyper-parameters; the defaults are the paper's model (~1.1 M parameters, KV8+FIFO4)."""

    fusion: str = "cross_attention"  # cross_attention (Eq. 5) | concat (MLP over [h_I, f_1..f_6]) | mean_pool
    memory: str = "kv8_fifo4"  # see estimator.memory: kv{C}_fifo{S}[_avg], fifo_avg, kv{W}, gru, none
    inputs: str = "tof_imu"  # tof_imu | imu_only | tof_only
    range_input: str = "pair_gated"  # single | pair | pair_gated (Eq. 3)
    imu_calibration: str = "none"  # none | at_rest: subtract the IMU offsets read at rest at the flight's start
    # Cross-attention values: "shared" is Eq. 5's one W_V for every view; "per_view" gives each view its own.
    # The view encoder is weight-shared, so a range change reads alike in every view's token, and a shared
    # W_V maps opposite views' changes (moving forward shortens the front range and lengthens the back one)
    # onto opposite vectors that the attention-weighted sum cancels; per-view values keep each view's
    # motion in its own direction of z.
    view_values: str = "shared"
    # The paper's f_D reads each 8x8 grid on its own; the motion its depth changes imply needs every view's
    # geometry at once (a wall seen by the front view fixes x, the floor z, an oblique surface two axes). With
    # "range_flow" the fused token z_t also receives an MLP of the frame pair's least-squares range-flow solve
    # (estimator.range_flow): a per-frame geometric measurement the Transformer fuses with the IMU and its memory.
    # The token reaches the translation only through the layer-normalised Transformer and the head, which pass a
    # millimetre-precise value poorly; "range_flow_gated" also gives the solve's translation a direct path to
    # the output, dp = dp_head + g (dp_rf - dp_head), per body axis g = I / (I + 1.5 exp(-m)), I the solve's
    # information and m = MLP([y_t, features]) (GATE_PRIOR_POINTS).
    geometry: str = "none"
    views: tuple[int, ...] = (0, 1, 2, 3, 4, 5)  # view indices used (docs/design.md section 4 order), for ablations
    view_transformer: bool = True  # the cross-view Transformer layer of Eq. 4
    d_model: int = 128  # token width d_f
    # f_D conv widths (8x8 -> 8x8 -> 4x4 -> 2x2); the paper gives none. (16, 32, 64) scores as (32, 64, 128) does on
    # held-out flight data (MODEL_CARD.md) with a quarter of the encoder's weights, which every step reads from
    # memory (the estimator env's cost, `tio-gym bench`).
    cnn_channels: tuple[int, int, int] = (16, 32, 64)
    imu_channels: tuple[int, int, int] = (64, 128, 128)  # f_I conv widths (8 -> 8 -> 4 -> 2 samples)
    view_heads: int = 4
    view_ff: int = 256
    fusion_heads: int = 4
    temporal_layers: int = 3
    temporal_heads: int = 4
    temporal_ff: int = 384
    chunk_size: int = 4  # G, frames pooled into one FIFO summary (paper: 4)
    summary_hidden: int = 128  # phi_m hidden width
    gru_layers: int = 2  # the paper's GRU2
    head_hidden: int = 128
    dropout: float = 0.0
    # Fixed input/output scalings (buffers, saved with the model). Ranges stay in metres (paper Sec. III-A);
    # the gated difference is ~1 cm per frame at 0.25 m/s, so it is multiplied by a fixed gain to reach the
    # range channels' order of magnitude at initialisation (a constant, the metric scale is kept).
    diff_gain: float = 10.0  # dimensionless gain on the Eq. 3 difference channel
    imu_gyro_scale_rad_s: float = 1.0  # rad/s, typical body rate of the paper's flights
    imu_acc_scale_m_s2: float = 2.0  # m/s^2, typical tilt/manoeuvre specific force after removing +g on z
    delta_p_scale_m: float = 0.05  # m per frame: 0.75 m/s at 15 Hz; head outputs are O(1) times this
    delta_phi_scale_rad: float = 0.05  # rad per frame: 0.75 rad/s at 15 Hz

    def __post_init__(self):
        def choice(name, allowed):
            if getattr(self, name) not in allowed:
                raise ValueError(f"TIOFormerConfig.{name}={getattr(self, name)!r}; expected one of {allowed}")

        choice("fusion", FUSIONS)
        choice("inputs", INPUTS)
        choice("range_input", RANGE_INPUTS)
        choice("imu_calibration", IMU_CALIBRATIONS)
        choice("view_values", VIEW_VALUES)
        choice("geometry", GEOMETRIES)
        if self.geometry != "none" and self.inputs == "imu_only":
            raise ValueError(f"TIOFormerConfig.geometry={self.geometry!r} needs ToF input; inputs='imu_only' has none")
        for name in ("views", "cnn_channels", "imu_channels"):
            object.__setattr__(self, name, tuple(int(v) for v in getattr(self, name)))
        if not self.views or len(set(self.views)) != len(self.views) or not all(0 <= v < 6 for v in self.views):
            raise ValueError(f"TIOFormerConfig.views={self.views}; expected distinct indices in [0, 5], at least one")
        if len(self.cnn_channels) != 3 or len(self.imu_channels) != 3:
            raise ValueError("TIOFormerConfig.cnn_channels and imu_channels need exactly 3 widths")
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, int) and not isinstance(v, bool) and f.name not in ("views",) and v < 1:
                raise ValueError(f"TIOFormerConfig.{f.name}={v}; expected >= 1")
            if isinstance(v, tuple) and f.name != "views" and min(v) < 1:
                raise ValueError(f"TIOFormerConfig.{f.name}={v}; expected widths >= 1")
        for name in ("view_heads", "fusion_heads", "temporal_heads"):
            if self.d_model % getattr(self, name):
                raise ValueError(f"TIOFormerConfig.{name}={getattr(self, name)} must divide d_model={self.d_model}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"TIOFormerConfig.dropout={self.dropout}; expected in [0, 1)")
        for name in ("diff_gain", "imu_gyro_scale_rad_s", "imu_acc_scale_m_s2", "delta_p_scale_m",
                     "delta_phi_scale_rad"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"TIOFormerConfig.{name}={getattr(self, name)}; expected a finite value > 0")
        self.memory_spec  # validates the memory name

    @property
    def memory_spec(self) -> MemorySpec:
        return MemorySpec.parse(self.memory, self.chunk_size)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "TIOFormerConfig":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown TIOFormerConfig fields {unknown}")
        return cls(**d)


class SelfAttention(nn.Module):
    """Plain multi-head self-attention over a small token set (the six views)."""

    def __init__(self, d_model: int, heads: int):
        super().__init__()
        self.heads, self.d_head = heads, d_model // heads
        self.qkv = nn.Linear(d_model, 3 * d_model)
        self.proj = nn.Linear(d_model, d_model)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, v, d = x.shape
        q, k, val = (z.reshape(n, v, self.heads, self.d_head).transpose(1, 2) for z in self.qkv(x).chunk(3, -1))
        a = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(self.d_head), dim=-1)
        return self.proj((a @ val).transpose(1, 2).reshape(n, v, d))


class ViewTransformer(nn.Module):
    """Tr_view of Eq. 4: one pre-LN Transformer layer over the view tokens."""

    def __init__(self, d_model: int, heads: int, ff: int, dropout: float):
        super().__init__()
        self.ln1, self.ln2 = nn.LayerNorm(d_model), nn.LayerNorm(d_model)
        self.attn = SelfAttention(d_model, heads)
        self.ff = FeedForward(d_model, ff, dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.ln1(x))
        return x + self.ff(self.ln2(x))


class ViewEncoder(nn.Module):
    """f_D: weight-shared 2-D CNN on each (channels, 8, 8) grid -> pooled d_model feature."""

    def __init__(self, in_ch: int, ch: tuple[int, int, int], d_model: int):
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(in_ch, ch[0], 3, padding=1), nn.GELU(),
            nn.Conv2d(ch[0], ch[1], 3, stride=2, padding=1), nn.GELU(),
            nn.Conv2d(ch[1], ch[2], 3, stride=2, padding=1), nn.GELU(),
        )
        self.out = nn.Sequential(nn.Linear(ch[2], d_model), nn.LayerNorm(d_model))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.out(self.net(x).mean(dim=(-2, -1)))


class GeometryEncoder(nn.Module):
    """MLP of the range-flow features (estimator.range_flow.range_flow_features) -> a d_model residual of z_t,
    with the features and the solve's translation [m] for the gated head."""

    def __init__(self, cfg: TIOFormerConfig):
        super().__init__()
        self.scales = (cfg.delta_p_scale_m, cfg.delta_phi_scale_rad)
        used = torch.zeros(6, 1, 1, 1)
        used[list(cfg.views)] = 1.0  # a view ablation hides the other views from the geometry too
        self.register_buffer("view_used", used, persistent=False)
        self.all_views = len(cfg.views) == 6
        self.net = nn.Sequential(nn.Linear(range_flow.NUM_FEATURES, cfg.head_hidden), nn.GELU(),
                                 nn.Linear(cfg.head_hidden, cfg.d_model))

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """(N, NUM_FEATURES) range-flow features of x (N, 6, 4, 8, 8) over the views the model uses."""
        if not self.all_views:
            x = torch.cat([x[:, :, :3], x[:, :, 3:] * self.view_used], dim=2)  # gate 0: the view is not used
        return range_flow.range_flow_features(x, *self.scales)

    def forward(self, x: torch.Tensor, feats: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """x: (N, 6, 4, 8, 8) model input -> token (N, d_model), features (N, NUM_FEATURES), delta_p (N, 3) [m].
        feats: the features of x when computed outside (estimator.preprocess_kernel), else computed here."""
        if feats is None:
            feats = self.features(x)
        return self.net(feats), feats, feats[:, :3] * self.scales[0]


class ImuEncoder(nn.Module):
    """f_I: 3-layer 1-D CNN over the 8-sample window (following AI-IO) -> h_I (d_model)."""

    def __init__(self, ch: tuple[int, int, int], d_model: int):
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv1d(6, ch[0], 3, padding=1), nn.GELU(),
            nn.Conv1d(ch[0], ch[1], 3, stride=2, padding=1), nn.GELU(),
            nn.Conv1d(ch[1], ch[2], 3, stride=2, padding=1), nn.GELU(),
        )
        self.out = nn.Sequential(nn.Linear(2 * ch[2], d_model), nn.LayerNorm(d_model))

    def forward(self, imu: torch.Tensor) -> torch.Tensor:
        return self.out(self.net(imu.transpose(1, 2)).flatten(1))  # (N, 8, 6) -> (N, d)


class Fusion(nn.Module):
    """IMU-guided directional fusion (Eq. 5) or the ablations concat / mean_pool; returns (z, alpha | None)."""

    def __init__(self, cfg: TIOFormerConfig):
        super().__init__()
        d, self.mode, self.inputs = cfg.d_model, cfg.fusion, cfg.inputs
        self.heads, self.d_head = cfg.fusion_heads, d // cfg.fusion_heads
        n_views = len(cfg.views)
        if cfg.inputs == "tof_only":
            self.query = nn.Parameter(torch.randn(d) * 0.02)  # learned query replacing h_I
        if cfg.inputs == "imu_only":
            return
        if self.mode == "cross_attention":
            self.w_q, self.w_k = nn.Linear(d, d), nn.Linear(d, d)
            if cfg.view_values == "shared":
                self.w_v = nn.Linear(d, d)
            else:  # one W_V and bias per view, initialised as nn.Linear is
                bound = 1.0 / math.sqrt(d)
                self.w_v_views = nn.Parameter(torch.empty(n_views, d, d).uniform_(-bound, bound))
                self.b_v_views = nn.Parameter(torch.empty(n_views, d).uniform_(-bound, bound))
            self.w_o = nn.Linear(d, d)
            self.ln = nn.LayerNorm(d)
        elif self.mode == "concat":
            n_in = n_views + (cfg.inputs == "tof_imu")
            self.mlp = nn.Sequential(nn.Linear(n_in * d, d), nn.GELU(), nn.Linear(d, d), nn.LayerNorm(d))
        else:
            self.w_q = nn.Linear(d, d)
            self.ln = nn.LayerNorm(d)

    def forward(self, h: torch.Tensor | None, f: torch.Tensor | None, view_valid: torch.Tensor | None):
        """h: (N, d) IMU feature or None; f: (N, V, d) view tokens or None; view_valid: (N, V) bool or None."""
        if f is None:
            return h, None
        n, v, d = f.shape
        if h is None:
            h = self.query.expand(n, d)
        if self.mode == "cross_attention":
            q = self.w_q(h)
            qh = q.reshape(n, self.heads, 1, self.d_head)
            kh = self.w_k(f).reshape(n, v, self.heads, self.d_head).transpose(1, 2)
            values = self.w_v(f) if hasattr(self, "w_v") else \
                torch.einsum("nvd,ved->nve", f, self.w_v_views) + self.b_v_views
            vh = values.reshape(n, v, self.heads, self.d_head).transpose(1, 2)
            alpha = torch.softmax((qh @ kh.transpose(-1, -2)).squeeze(2) / math.sqrt(self.d_head), dim=-1)  # Eq. 5
            mha = self.w_o((alpha.unsqueeze(2) @ vh).reshape(n, d))
            return self.ln(q + mha), alpha  # z_t = LN(q_t + MHA(q_t, K_t, V_t))
        if self.mode == "concat":
            parts = [f.reshape(n, v * d)] if self.inputs == "tof_only" else [h, f.reshape(n, v * d)]
            return self.mlp(torch.cat(parts, dim=-1)), None
        w = torch.ones(n, v, dtype=f.dtype, device=f.device) if view_valid is None else view_valid.to(f.dtype)
        mean = (f * w.unsqueeze(-1)).sum(1) / w.sum(1, keepdim=True).clamp_min(1.0)  # masked average pooling
        return self.ln(self.w_q(h) + mean), None


class TIOFormer(nn.Module):
    """TIO-Former; `forward` over sequences, `step` for streaming with `init_state` / `reset_state`."""

    def __init__(self, config: TIOFormerConfig | None = None):
        super().__init__()
        cfg = self.config = config or TIOFormerConfig()
        d = cfg.d_model
        self.use_tof, self.use_imu = cfg.inputs != "imu_only", cfg.inputs != "tof_only"
        self.register_buffer("view_index", torch.tensor(cfg.views, dtype=torch.long), persistent=False)
        self.register_buffer("range_channels", torch.tensor(RANGE_CHANNELS[cfg.range_input]), persistent=False)
        gain = torch.tensor([1.0, 1.0, cfg.diff_gain])[self.range_channels]
        self.register_buffer("range_gain", gain.reshape(1, -1, 1, 1))
        self.register_buffer("imu_mean", torch.tensor([0.0, 0.0, 0.0, 0.0, 0.0, GRAVITY_MPS2]))
        s_g, s_a = cfg.imu_gyro_scale_rad_s, cfg.imu_acc_scale_m_s2
        self.register_buffer("imu_scale", torch.tensor([s_g, s_g, s_g, s_a, s_a, s_a]))
        s_p, s_r = cfg.delta_p_scale_m, cfg.delta_phi_scale_rad
        self.register_buffer("out_scale", torch.tensor([s_p, s_p, s_p, s_r, s_r, s_r]))
        if self.use_tof:
            self.view_encoder = ViewEncoder(len(RANGE_CHANNELS[cfg.range_input]), cfg.cnn_channels, d)
            self.view_embed = nn.Parameter(torch.randn(len(cfg.views), d) * 0.02)
            self.view_tr = ViewTransformer(d, cfg.view_heads, cfg.view_ff, cfg.dropout) if cfg.view_transformer else None
        if self.use_imu:
            self.imu_encoder = ImuEncoder(cfg.imu_channels, d)
        self.fusion = Fusion(cfg)
        self.geometry_encoder = GeometryEncoder(cfg) if cfg.geometry != "none" else None
        self.gate = None
        if cfg.geometry == "range_flow_gated":
            self.gate = nn.Sequential(nn.Linear(d + range_flow.NUM_FEATURES, cfg.head_hidden), nn.GELU(),
                                      nn.Linear(cfg.head_hidden, 3))
            nn.init.zeros_(self.gate[-1].weight)
            nn.init.zeros_(self.gate[-1].bias)
        spec = cfg.memory_spec
        if spec.kind == "gru":
            self.temporal = GRUMemory(d, cfg.gru_layers, cfg.dropout)
        else:
            self.temporal = StreamingCausalTransformer(
                d, cfg.temporal_heads, cfg.temporal_layers, cfg.temporal_ff, spec, cfg.summary_hidden, cfg.dropout
            )
        self.head = nn.Sequential(nn.Linear(d, cfg.head_hidden), nn.GELU(), nn.Linear(cfg.head_hidden, 6))

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def set_imu_normalization(self, mean, scale) -> None:
        """Replace the IMU normalisation (6,) mean and scale (gx, gy, gz [rad/s], ax, ay, az [m/s^2])."""
        mean, scale = torch.as_tensor(mean, dtype=torch.float32), torch.as_tensor(scale, dtype=torch.float32)
        if mean.shape != (6,) or scale.shape != (6,) or not torch.isfinite(mean).all() or not (scale > 0).all():
            raise ValueError("IMU normalisation needs finite mean (6,) and positive scale (6,)")
        self.imu_mean.copy_(mean)
        self.imu_scale.copy_(scale)

    # --- per-frame encoder (shared by both forms) ---------------------------------------------------
    def _encode(self, x: torch.Tensor, imu: torch.Tensor, view_valid: torch.Tensor | None,
                geometry: torch.Tensor | None = None):
        """x (N, 6, 4, 8, 8), imu (N, 8, 6) -> z (N, d), alpha (N, heads, V) | None, geo: (features, delta_p) of
        the range-flow solve for the gated head, or None. geometry: the range-flow features of x when computed
        outside the model (GeometryEncoder.features), else computed here."""
        n = imu.shape[0]
        h = self.imu_encoder((imu - self.imu_mean) / self.imu_scale) if self.use_imu else None
        f = None
        if self.use_tof:
            xv = x.index_select(1, self.view_index).index_select(2, self.range_channels) * self.range_gain
            v = xv.shape[1]
            e = self.view_encoder(xv.reshape(n * v, *xv.shape[2:])).reshape(n, v, -1) + self.view_embed  # Eq. 4
            f = self.view_tr(e) if self.view_tr is not None else e
            if view_valid is not None:
                view_valid = view_valid.index_select(1, self.view_index)
        z, alpha = self.fusion(h, f, view_valid)
        geo = None
        if self.geometry_encoder is not None:
            token, feats, rf_dp = self.geometry_encoder(x, geometry)
            z = z + token
            geo = (feats, rf_dp) if self.gate is not None else None
        return z, alpha, geo

    def _head(self, y: torch.Tensor, geo: tuple[torch.Tensor, torch.Tensor] | None) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.head(y) * self.out_scale
        dp, dphi = out[..., :3], out[..., 3:]
        if geo is not None:
            feats, rf_dp = (t.reshape(*y.shape[:-1], t.shape[-1]) for t in geo)
            info = torch.exp(feats[..., 6:9]) - 1.0  # translation information, point-equivalents (features: log1p)
            m = self.gate(torch.cat([y, feats], dim=-1)).clamp(-30.0, 30.0)
            g = info / (info + GATE_PRIOR_POINTS * torch.exp(-m))  # = sigmoid(log I - log prior + m)
            dp = dp + g * (rf_dp - dp)
        return dp, dphi

    def _check(self, x, imu, view_valid, lead: tuple[int, ...]):
        names = "(" + ", ".join("BT"[: len(lead)])
        for name, t, tail in (("x", x, (6, X_CHANNELS, 8, 8)), ("imu", imu, (8, 6))):
            if not isinstance(t, torch.Tensor):
                raise ValueError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
            if t.dim() != len(lead) + len(tail) or tuple(t.shape[len(lead):]) != tail:
                raise ValueError(f"{name} must have shape {names}, {', '.join(map(str, tail))}), got {tuple(t.shape)}")
            if not t.is_floating_point():
                raise ValueError(f"{name} must be a floating-point tensor, got {t.dtype}")
            if not bool(torch.isfinite(t).all()):
                raise ValueError(f"{name} contains NaN or inf")
        if x.shape[: len(lead)] != imu.shape[: len(lead)]:
            raise ValueError(f"x leading dims {tuple(x.shape[:len(lead)])} != imu leading dims {tuple(imu.shape[:len(lead)])}")
        if view_valid is not None and tuple(view_valid.shape) != tuple(x.shape[: len(lead)]) + (6,):
            raise ValueError(f"view_valid must have shape {names}, 6), got {tuple(view_valid.shape)}")
        dtype = self.out_scale.dtype
        return x.to(dtype), imu.to(dtype)

    # --- whole-sequence form ----------------------------------------------------------------------
    def forward(self, x: torch.Tensor, imu: torch.Tensor, view_valid: torch.Tensor | None = None) -> dict:
        """x (B, T, 6, 4, 8, 8) [m] (preprocess.preprocess_sequence), imu (B, T, 8, 6) (rad/s, m/s^2).

        view_valid: optional (B, T, 6) bool, views with any valid pixel (used by mean_pool fusion only).
        Returns dict(delta_p (B, T, 3) [m, body frame of t-1], delta_phi (B, T, 3) [rad],
        view_attn (B, T, heads, V) IMU-guided attention weights alpha, or None for other fusions).
        Every step t sees exactly the context the streaming cache would hold (memory.context_index).
        """
        x, imu = self._check(x, imu, view_valid, (0, 0))
        b, t_len = imu.shape[:2]
        vv = None if view_valid is None else view_valid.reshape(b * t_len, 6)
        z, alpha, geo = self._encode(x.reshape(b * t_len, *x.shape[2:]), imu.reshape(b * t_len, 8, 6), vv)
        y = self.temporal(z.reshape(b, t_len, -1))
        dp, dphi = self._head(y, geo)
        attn = None if alpha is None else alpha.reshape(b, t_len, *alpha.shape[1:])
        return {"delta_p": dp, "delta_phi": dphi, "view_attn": attn}

    # --- streaming form ---------------------------------------------------------------------------
    def init_state(self, batch: int) -> MemoryState:
        """Empty fixed-size memory for `batch` streams."""
        p = self.out_scale
        return self.temporal.init_state(batch, dtype=p.dtype, device=p.device)

    def reset_state(self, state: MemoryState, env_ids=None) -> MemoryState:
        """State with the memory of env_ids (all when None) emptied."""
        return state.reset(env_ids)

    def step(self, x_t: torch.Tensor, imu_t: torch.Tensor, state: MemoryState | None,
             view_valid: torch.Tensor | None = None) -> tuple[dict, MemoryState]:
        """One frame: x_t (B, 6, 4, 8, 8), imu_t (B, 8, 6), state (None = empty) -> (out, new_state).

        out: delta_p (B, 3), delta_phi (B, 3), view_attn (B, heads, V) or None; same values as `forward`.
        """
        x_t, imu_t = self._check(x_t, imu_t, view_valid, (0,))
        if state is None:
            state = self.init_state(imu_t.shape[0])
        dp, dphi, alpha, state = self._step(x_t, imu_t, state, view_valid)
        return {"delta_p": dp, "delta_phi": dphi, "view_attn": alpha}, state

    def _step(self, x_t, imu_t, state: MemoryState, view_valid=None, geometry=None):
        """Unchecked streaming step (also traced by export.py); geometry as in `_encode`."""
        z, alpha, geo = self._encode(x_t, imu_t, view_valid, geometry)
        y, state = self.temporal.step(z, state)
        dp, dphi = self._head(y, geo)
        return dp, dphi, alpha, state
