"""The detection decoder (docs/design.md §12.4): post-norm layers of self-attention -> norm -> QGDF -> norm -> FFN
-> norm, iterative refinement of the reference points, classification and box heads per layer.

Box code (DETR3D): 10 numbers per query, (cx, cy, w, l, cz, h, sin, cos, vx, vy) with cx, cy, cz in
[0, 1] over the point-cloud range, w, l, h as log metres, yaw as (sin, cos), vx, vy in m/s.
"""
from __future__ import annotations

import functools

from typing import Sequence

import torch
from torch import nn

from .qgdf import QGDF, inverse_sigmoid

__all__ = ["DecoderLayer", "Decoder", "decode_boxes", "encode_boxes", "centre_code", "size_code", "BOX_CODE_SIZE"]

BOX_CODE_SIZE = 10


def centre_code(code: torch.Tensor) -> torch.Tensor:
    """(..., 3) the normalized centre (cx, cy, cz) of a (..., 10) box code. Slices, not a list
    index: a list index is copied to the GPU first, a host sync."""
    return torch.cat([code[..., 0:2], code[..., 4:5]], dim=-1)


def size_code(code: torch.Tensor) -> torch.Tensor:
    """(..., 3) the log sizes (w, l, h) of a (..., 10) box code."""
    return torch.cat([code[..., 2:4], code[..., 5:6]], dim=-1)


def scale_axes(x: torch.Tensor, scale: Sequence[float], shift: Sequence[float]) -> torch.Tensor:
    """x[..., i] * scale[i] + shift[i] for the 3 axes, with Python-number scales (a tensor made
    from them would be a host-to-device copy, a host sync)."""
    return torch.stack([x[..., i] * scale[i] + shift[i] for i in range(3)], dim=-1)


def decode_boxes(code: torch.Tensor, pc_range: Sequence[float]) -> torch.Tensor:
    """(..., 10) box code -> (..., 9) boxes x, y, z, w, l, h, yaw, vx, vy (m, rad, m/s), the layout of
    `livip3d.data.Frame.boxes`."""
    low = [float(v) for v in pc_range[:3]]
    extent = [float(pc_range[i + 3]) - low[i] for i in range(3)]
    centre = scale_axes(centre_code(code), extent, low)
    size = size_code(code).clamp(max=6).exp()
    yaw = torch.atan2(code[..., 6], code[..., 7])
    return torch.cat([centre, size, yaw[..., None], code[..., 8:10]], dim=-1)


@functools.lru_cache(maxsize=64)
def range_corner_extent(pc_range: tuple[float, ...], dtype: torch.dtype,
                         device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """The range's low corner (3,) and extent (3,) in `dtype` on `device`, made once per range,
    dtype and device (a host-to-device copy per call would be a host sync per call on a GPU). The
    extent is taken in `dtype`, as the difference of the two rounded corners."""
    low = torch.tensor(pc_range[:3], dtype=dtype)
    return low.to(device), (torch.tensor(pc_range[3:], dtype=dtype) - low).to(device)


def encode_boxes(boxes: torch.Tensor, pc_range: Sequence[float]) -> torch.Tensor:
    """(..., 9) boxes (x, y, z, w, l, h, yaw, vx, vy) -> (..., 10) box code; the inverse of
    `decode_boxes` (sizes clamped to >= 1 cm before the log)."""
    low, extent = range_corner_extent(tuple(float(v) for v in pc_range), boxes.dtype, boxes.device)
    centre = (boxes[..., 0:3] - low) / extent
    size = boxes[..., 3:6].clamp(min=1e-2).log()
    yaw = boxes[..., 6]
    return torch.stack([centre[..., 0], centre[..., 1], size[..., 0], size[..., 1], centre[..., 2], size[..., 2],
                        yaw.sin(), yaw.cos(), boxes[..., 7], boxes[..., 8]], dim=-1)


class DecoderLayer(nn.Module):
    """One post-norm decoder layer: self-attention (Hh heads) -> add & norm -> QGDF -> norm ->
    FFN (E -> ffn_dims -> E, dropout) -> add & norm.

    Forward: query, query_pos (Nq, B, E); reference_points (B, Nq, 3) in [0, 1]; ``sensors``: the
    QGDF keyword inputs (mlvl_feats, lidar2img, image_size, bev); attn_mask: optional (Nq, Nq)
    bool, True = may not attend. Returns (query (Nq, B, E), gates (B, Nq, 2)).
    """

    def __init__(self, qgdf: QGDF, num_heads: int = 8, ffn_dims: int = 512, dropout: float = 0.1) -> None:
        super().__init__()
        e = qgdf.embed_dims
        self.self_attn = nn.MultiheadAttention(e, num_heads, dropout=dropout)
        self.cross_attn = qgdf
        self.ffn = nn.Sequential(nn.Linear(e, ffn_dims), nn.ReLU(inplace=True), nn.Dropout(dropout),
                                 nn.Linear(ffn_dims, e), nn.Dropout(dropout))
        self.norms = nn.ModuleList(nn.LayerNorm(e) for _ in range(3))
        self.dropout = nn.Dropout(dropout)

    def forward(self, query, query_pos, reference_points, sensors: dict, attn_mask=None):
        qk = query + query_pos
        attended = self.self_attn(qk, qk, query, attn_mask=attn_mask, need_weights=False)[0]
        query = self.norms[0](query + self.dropout(attended))
        query, gates = self.cross_attn(query, query_pos, reference_points, **sensors)
        query = self.norms[1](query)
        query = self.norms[2](query + self.ffn(query))
        return query, gates


class Decoder(nn.Module):
    """`num_layers` decoder layers with iterative box refinement and per-layer heads.

    Each layer's regression head predicts a box code whose centre (cx, cy, cz) is a correction of
    the layer's reference point in inverse-sigmoid space; the refined point, detached, is the next
    layer's reference point (DETR3D ``with_box_refine``).

    Args:
        qgdf: the cross-attention block of the first layer; the others are its replicas
            (`QGDF.replicate`: the same initial parameters, copied, and the same gate schedule
            and `OpSet`, shared).
        num_layers, num_heads, ffn_dims, dropout: of the layers; num_classes: classification outputs
            (sigmoid, no background class).

    Forward: query, query_pos (Nq, B, E); reference_points (B, Nq, 3) in [0, 1]; ``sensors`` as in
    `DecoderLayer`. Returns a dict of
        hidden (layers, B, Nq, E), cls_logits (layers, B, Nq, num_classes),
        box_code (layers, B, Nq, 10) (centres normalized, see `decode_boxes`),
        reference_points (B, Nq, 3) the last layer's refined points (detached),
        gates (layers, B, Nq, 2) the modality weights of each layer.
    """

    def __init__(self, qgdf: QGDF, num_layers: int = 6, num_heads: int = 8, ffn_dims: int = 512,
                 dropout: float = 0.1, num_classes: int = 7) -> None:
        super().__init__()
        e = qgdf.embed_dims
        self.layers = nn.ModuleList(DecoderLayer(qgdf if i == 0 else qgdf.replicate(), num_heads, ffn_dims, dropout)
                                    for i in range(num_layers))
        self.cls_branches = nn.ModuleList(
            nn.Sequential(nn.Linear(e, e), nn.LayerNorm(e), nn.ReLU(inplace=True), nn.Linear(e, e), nn.LayerNorm(e),
                          nn.ReLU(inplace=True), nn.Linear(e, num_classes)) for _ in range(num_layers))
        self.reg_branches = nn.ModuleList(
            nn.Sequential(nn.Linear(e, e), nn.ReLU(inplace=True), nn.Linear(e, e), nn.ReLU(inplace=True),
                          nn.Linear(e, BOX_CODE_SIZE)) for _ in range(num_layers))
        prior = 0.01  # focal-loss prior: start with low confidences
        for branch in self.cls_branches:
            nn.init.constant_(branch[-1].bias, -float(torch.log(torch.tensor((1 - prior) / prior))))
        self.num_classes = num_classes

    def forward(self, query, query_pos, reference_points, sensors: dict, attn_mask=None) -> dict:
        hidden, cls_logits, box_codes, gates = [], [], [], []
        reference = reference_points
        for layer, cls_branch, reg_branch in zip(self.layers, self.cls_branches, self.reg_branches):
            query, layer_gates = layer(query, query_pos, reference, sensors, attn_mask)
            out = query.transpose(0, 1)  # (B, Nq, E)
            code = reg_branch(out)
            logit_ref = inverse_sigmoid(reference)
            centre = torch.sigmoid(centre_code(code) + logit_ref)
            code = torch.cat([centre[..., 0:2], code[..., 2:4], centre[..., 2:3], code[..., 5:]], dim=-1)
            reference = centre.detach()
            hidden.append(out)
            cls_logits.append(cls_branch(out))
            box_codes.append(code)
            gates.append(layer_gates)
        return dict(hidden=torch.stack(hidden), cls_logits=torch.stack(cls_logits), box_code=torch.stack(box_codes),
                    reference_points=reference, gates=torch.stack(gates))
