"""QGDF: query-gated deformable camera-LiDAR fusion (docs/design.md §12.3), one cross-attention block of the decoder.

Per query: an image feature from op B (`multi_camera_sample`), a LiDAR feature from op C
(`bev_deformable_attention`) mixed by a centre/context gate, a per-query modality gate over the
two, a fuse MLP, a position encoding of the reference point and a residual.
"""
from __future__ import annotations

import copy
from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from .backend import OpSet, as_opset

__all__ = ["QGDF", "GateSchedule", "inverse_sigmoid"]


def inverse_sigmoid(x: torch.Tensor, eps: float = 1e-5) -> torch.Tensor:
    """log(x / (1 - x)) with x clamped to [0, 1] and both x and 1 - x to at least `eps`."""
    x = x.clamp(0, 1)
    return torch.log(x.clamp(min=eps) / (1 - x).clamp(min=eps))


class GateSchedule(nn.Module):
    """The modality gate's temperature and floor as a function of the training step, saved state.

    The public code keeps the step in a plain Python counter (lost on reload); here the step and
    the schedule are buffers, so they are in every ``state_dict``. Before ``switch_step`` the gate
    uses (``early_temperature``, ``early_floor``) = (4, 0.1), from then on (1, 0) (docs/design.md §12.3).
    The training loop sets the step (``set_step``); nothing advances it implicitly.
    """

    def __init__(self, early_temperature: float = 4.0, early_floor: float = 0.1, late_temperature: float = 1.0,
                 late_floor: float = 0.0, switch_step: int = 28000) -> None:
        super().__init__()
        if not (0 <= early_floor < 0.5 and 0 <= late_floor < 0.5):
            raise ValueError(f"gate floors must lie in [0, 0.5), got {early_floor}, {late_floor}")
        if not (early_temperature > 0 and late_temperature > 0):
            raise ValueError(f"gate temperatures must be > 0, got {early_temperature}, {late_temperature}")
        self.register_buffer("step", torch.zeros((), dtype=torch.int64))
        self.register_buffer("switch_step", torch.tensor(int(switch_step), dtype=torch.int64))
        self.register_buffer("temperatures", torch.tensor([early_temperature, late_temperature], dtype=torch.float64))
        self.register_buffer("floors", torch.tensor([early_floor, late_floor], dtype=torch.float64))

    def set_step(self, step: int) -> None:
        """Sets the training step the schedule reads (an int >= 0)."""
        self.step.fill_(int(step))

    def current(self) -> tuple[float, float]:
        """(temperature, floor) at the current step, as Python floats (reads the buffers: a host
        sync on a GPU; the forward pass uses `current_tensors`)."""
        late = int(self.step >= self.switch_step)
        return float(self.temperatures[late]), float(self.floors[late])

    def current_tensors(self, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
        """(temperature, floor) at the current step as 0-d tensors of `dtype` on the buffers'
        device, chosen without leaving the device (no host sync inside the decoder)."""
        late = self.step >= self.switch_step  # a 0-d bool tensor; indexing with it would sync
        return (torch.where(late, self.temperatures[1], self.temperatures[0]).to(dtype),
                torch.where(late, self.floors[1], self.floors[0]).to(dtype))


class QGDF(nn.Module):
    """Query-gated deformable fusion (docs/design.md §12.3).

    Args:
        embed_dims: E.
        num_cameras, num_levels: Ncam and L of the image features (logits: Ncam * L per query).
        pc_range: (x_min, y_min, z_min, x_max, y_max, z_max) m, the range reference points are
            normalized over; the BEV map covers its x (W) and y (H) extent.
        num_heads, num_points: Hh and P of op C; offset_scale (BEV cells), temperatures of op C and
            of the centre/context gate (1.5 each), centre_bias: the initial learned bias (0.25) on
            the centre logit of the centre/context gate. That gate is
            ``Linear(3E -> E/4), ReLU, Linear(E/4 -> 2)`` on [centre, context, q], softmax over
            (centre, context) at the centre temperature; the BEV map first goes through
            ``Conv2d(E, E, 1, bias=False) + GroupNorm(32, E)`` (docs/design.md §12.3, per layer).
        camera_weight_mode: op B's "softmax" (docs/design.md §7 default) or "sigmoid" (DETR3D).
        use_gating: False is the "no gating" ablation: both modalities weighted 0.5.
        use_offsets: False is the "no offsets" ablation: the LiDAR feature is the centre sample only.
        dropout: on the fused feature before the residual.
        gate_schedule: the modality gate's `GateSchedule` (default: a new one); `LiViP3D` passes
            the model's, which every decoder layer shares (`replicate`).
        backend: "fused", "reference" or an `OpSet` (`livip3d.models.backend`) to share, kept as
            ``self.ops``; ``self.ops.select`` switches it later.

    Forward:
        query, query_pos: (Nq, B, E).
        reference_points: (B, Nq, 3) in [0, 1] over pc_range.
        mlvl_feats: L tensors (B, Ncam, E, H_l, W_l) or None (no cameras: the image feature is 0).
        lidar2img: (B, Ncam, 4, 4) or None with mlvl_feats.
        image_size: (H, W) px or (B, Ncam, 2): the size pixel coordinates are normalized by.
        bev: (B, E, H, W) BEV map or None (no LiDAR: the LiDAR feature is 0).

    Returns:
        out: (Nq, B, E) = dropout(fuse([g0 * img, g1 * lidar])) + (query + query_pos) + pos(ref);
        gates: (B, Nq, 2) the modality weights (camera, LiDAR) of each query.
    """

    def __init__(self, embed_dims: int = 256, num_cameras: int = 6, num_levels: int = 4,
                 pc_range: Sequence[float] = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0), num_heads: int = 8,
                 num_points: int = 4, offset_scale: float = 1.5, attention_temperature: float = 1.5,
                 centre_temperature: float = 1.5, centre_bias: float = 0.25, attention_hidden: int = 32,
                 camera_weight_mode: str = "softmax", use_gating: bool = True, use_offsets: bool = True,
                 dropout: float = 0.1, gate_schedule: GateSchedule | None = None,
                 backend: str | OpSet = "fused") -> None:
        super().__init__()
        if embed_dims % num_heads:
            raise ValueError(f"embed_dims = {embed_dims} is not divisible by num_heads = {num_heads}")
        if embed_dims % 32 and embed_dims % 8:
            raise ValueError(f"embed_dims = {embed_dims} must be divisible by 8 (GroupNorm groups)")
        e = embed_dims
        head_dim = e // num_heads
        self.embed_dims, self.num_cameras, self.num_levels = e, num_cameras, num_levels
        self.pc_range = tuple(float(v) for v in pc_range)
        self.num_heads, self.num_points = num_heads, num_points
        self.offset_scale, self.attention_temperature = offset_scale, attention_temperature
        self.centre_temperature = centre_temperature
        self.camera_weight_mode = camera_weight_mode
        self.use_gating, self.use_offsets = use_gating, use_offsets
        self.ops = as_opset(backend)
        # image branch
        self.camera_logits = nn.Linear(e, num_cameras * num_levels)
        self.camera_out = nn.Sequential(nn.Linear(e, e), nn.LayerNorm(e))
        # LiDAR branch
        self.value_proj = nn.Sequential(nn.Conv2d(e, e, 1, bias=False), nn.GroupNorm(32 if e % 32 == 0 else 8, e))
        self.offsets = nn.Linear(e, num_heads * num_points * 2)
        self.attention_fc1 = nn.Linear(2 * head_dim + 2, attention_hidden)
        self.attention_fc2 = nn.Linear(attention_hidden, 1)
        self.centre_gate = nn.Sequential(nn.Linear(3 * e, e // 4), nn.ReLU(inplace=True), nn.Linear(e // 4, 2))
        self.centre_bias = nn.Parameter(torch.tensor(float(centre_bias)))
        self.lidar_out = nn.Sequential(nn.Linear(e, e), nn.LayerNorm(e))
        # modality gate, fuse, position
        self.modality_gate = nn.Sequential(nn.LayerNorm(3 * e), nn.Linear(3 * e, e), nn.ReLU(inplace=True),
                                           nn.Linear(e, 2))
        self.fuse = nn.Sequential(nn.LayerNorm(2 * e), nn.Linear(2 * e, e), nn.ReLU(inplace=True), nn.Linear(e, e))
        self.position = nn.Sequential(nn.Linear(3, e), nn.LayerNorm(e), nn.ReLU(inplace=True),
                                      nn.Linear(e, e), nn.LayerNorm(e), nn.ReLU(inplace=True))
        self.dropout = nn.Dropout(dropout)
        self.gate_schedule = gate_schedule if gate_schedule is not None else GateSchedule()
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Small offsets at start (points near the centre); modality gate bias [0, 0.2] (docs/design.md §12.3)."""
        nn.init.zeros_(self.offsets.weight)
        with torch.no_grad():
            angles = torch.arange(self.num_heads * self.num_points, dtype=torch.float32) * (2 * torch.pi /
                                                                                      (self.num_heads * self.num_points))
            self.offsets.bias.copy_(0.5 * torch.stack([angles.cos(), angles.sin()], -1).flatten())
            self.modality_gate[-1].bias.copy_(torch.tensor([0.0, 0.2]))
        nn.init.zeros_(self.camera_logits.weight)
        nn.init.zeros_(self.camera_logits.bias)

    def replicate(self) -> "QGDF":
        """A QGDF of the same configuration holding a copy of this one's parameters and sharing
        its `gate_schedule` and `ops` (one schedule, one backend for all of a decoder's layers).
        A deep copy: no random numbers are drawn."""
        shared = {id(self.gate_schedule): self.gate_schedule, id(self.ops): self.ops}
        return copy.deepcopy(self, shared)

    # -------------------------------------------------------------------------------- branches
    def image_feature(self, q: torch.Tensor, reference_points: torch.Tensor, mlvl_feats, lidar2img,
                      image_size) -> torch.Tensor:
        """(B, Nq, E) image feature of q (B, Nq, E); zeros when mlvl_feats is None."""
        if mlvl_feats is None:
            return q.new_zeros(q.shape)
        if len(mlvl_feats) != self.num_levels or mlvl_feats[0].shape[1] != self.num_cameras:
            raise ValueError(f"QGDF expects {self.num_levels} levels of {self.num_cameras} cameras, got "
                             f"{len(mlvl_feats)} levels of shape {tuple(mlvl_feats[0].shape)}")
        if lidar2img is None or tuple(lidar2img.shape) != (q.shape[0], self.num_cameras, 4, 4):
            raise ValueError(f"lidar2img must be (B, Ncam, 4, 4) = ({q.shape[0]}, {self.num_cameras}, 4, 4), got "
                             f"{None if lidar2img is None else tuple(lidar2img.shape)}")
        sampled, _ = self.ops.multi_camera_sample(
            mlvl_feats, reference_points, lidar2img.to(q.dtype), self.camera_logits(q), self.pc_range, image_size,
            self.camera_weight_mode)
        return self.camera_out(sampled)

    def lidar_feature(self, q: torch.Tensor, reference_points: torch.Tensor, bev) -> torch.Tensor:
        """(B, Nq, E) LiDAR feature of q (B, Nq, E); zeros when bev is None."""
        if bev is None:
            return q.new_zeros(q.shape)
        if bev.dim() != 4 or bev.shape[1] != self.embed_dims or bev.shape[0] != q.shape[0]:
            raise ValueError(f"bev must be (B, E, H, W) with B = {q.shape[0]}, E = {self.embed_dims}, got "
                             f"{tuple(bev.shape)}")
        value = self.project_value(bev)
        batch, num_query, _ = q.shape
        offsets = self.offsets(q).view(batch, num_query, self.num_heads, self.num_points, 2)
        centre, context = self.ops.bev_deformable_attention(
            value, reference_points[..., :2].contiguous(), offsets, q.contiguous(),
            self.attention_fc1.weight, self.attention_fc1.bias, self.attention_fc2.weight, self.attention_fc2.bias,
            self.num_heads, self.offset_scale, self.attention_temperature)
        if not self.use_offsets:
            return self.lidar_out(centre)
        logits = self.centre_gate(torch.cat([centre, context, q], dim=-1))
        logits = logits + torch.stack([self.centre_bias, torch.zeros_like(self.centre_bias)])
        weights = torch.softmax(logits / self.centre_temperature, dim=-1)
        return self.lidar_out(weights[..., :1] * centre + weights[..., 1:] * context)

    def project_value(self, bev: torch.Tensor) -> torch.Tensor:
        """``value_proj(bev)``: Conv2d(E, E, 1, bias=False) then GroupNorm, (B, E, H, W) -> (B, E, H, W).

        The reference backend runs the two modules. The fused backend computes the same function
        as one matmul over the pixels, the group statistics, and one per-channel multiply-add, and
        returns a channels-last map (what the fused sampling reads fastest): PyTorch's GroupNorm
        reduces each of the B * 32 groups in one thread block, which at B = 1 and a 256 x 256 map
        leaves most of a GPU idle. The parameters are the modules', so checkpoints do not change.
        Under autocast the matmul runs in the autocast dtype and the normalization in float32,
        as autocast runs GroupNorm.
        """
        if not self.ops.fused:
            return self.value_proj(bev)
        conv, norm = self.value_proj
        batch, channels, height, width = bev.shape
        pixels = bev.permute(0, 2, 3, 1).reshape(batch, height * width, channels)  # a view if channels-last
        projected = pixels @ conv.weight.reshape(channels, channels).t()  # (B, HW, E)
        if projected.dtype in (torch.float16, torch.bfloat16):
            projected = projected.float()
        groups = norm.num_groups
        var, mean = torch.var_mean(projected.view(batch, height * width, groups, channels // groups), dim=(1, 3),
                                   unbiased=False)  # (B, G)
        scale = norm.weight.to(projected.dtype).view(groups, -1) * torch.rsqrt(var + norm.eps)[..., None]
        shift = norm.bias.to(projected.dtype).view(groups, -1) - mean[..., None] * scale  # (B, G, E / G)
        out = torch.addcmul(shift.view(batch, 1, channels), projected, scale.view(batch, 1, channels))
        return out.view(batch, height, width, channels).permute(0, 3, 1, 2)

    def gate(self, img: torch.Tensor, lidar: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        """(B, Nq, 2) modality weights (camera, LiDAR), each in [floor, 1 - floor], summing to 1."""
        if not self.use_gating:
            return q.new_full((*q.shape[:2], 2), 0.5)
        temperature, floor = self.gate_schedule.current_tensors(q.dtype)
        logits = self.modality_gate(torch.cat([img, lidar, q.detach()], dim=-1)).clamp(-10, 10)
        return torch.softmax(logits / temperature, dim=-1) * (1 - 2 * floor) + floor

    def forward(self, query: torch.Tensor, query_pos: torch.Tensor, reference_points: torch.Tensor,
                mlvl_feats: Sequence[torch.Tensor] | None = None, lidar2img: torch.Tensor | None = None,
                image_size=None, bev: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        if query.dim() != 3 or query.shape[-1] != self.embed_dims or query_pos.shape != query.shape:
            raise ValueError(f"query and query_pos must be (Nq, B, {self.embed_dims}), got "
                             f"{tuple(query.shape)} and {tuple(query_pos.shape)}")
        q = (query + query_pos).transpose(0, 1)  # (B, Nq, E)
        if tuple(reference_points.shape) != (*q.shape[:2], 3):
            raise ValueError(f"reference_points must be (B, Nq, 3) = ({q.shape[0]}, {q.shape[1]}, 3), got "
                             f"{tuple(reference_points.shape)}")
        img = self.image_feature(q, reference_points, mlvl_feats, lidar2img, image_size)
        lidar = self.lidar_feature(q, reference_points, bev)
        gates = self.gate(img, lidar, q)
        fused = self.fuse(torch.cat([gates[..., :1] * img, gates[..., 1:] * lidar], dim=-1))
        pos = self.position(inverse_sigmoid(reference_points))
        out = self.dropout(fused) + q + pos
        return out.transpose(0, 1), gates
