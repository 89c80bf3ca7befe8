"""Pure-torch reference of bev_deformable_attention (docs/design.md §9): deformable BEV sampling
with offset-attention aggregation.

Written for clarity, not speed: every step is a plain torch call (``torch.tanh``, ``clamp``,
``F.grid_sample``, ``F.linear``, ``torch.softmax``), so torch autograd differentiates it with respect
to every tensor input, and the fused CUDA/CPU op is tested against it. Everything is computed in the
dtype of the inputs (all tensor arguments must share one floating dtype and one device; under
torch.autocast, in float32, as the fused ops).

Conventions (shared by every function here):

* ``value`` is the BEV map (B, E, H, W); its E channels are split into ``num_heads`` heads of
  D = E / num_heads channels each, head h owning channels h*D .. (h+1)*D - 1.
* Coordinates: ``reference_xy`` is in [0, 1] map units, x along W (columns), y along H (rows);
  sampling grids are in grid_sample's normalized coordinates [-1, 1] (x, y), with
  ``align_corners=False``: normalized g maps to the pixel coordinate ((g + 1) * size - 1) / 2, so
  -1 and 1 are the outer edges of the first and last pixels and pixel centres sit at
  (2 * i + 1) / size - 1.
* Sampling is bilinear with ``padding_mode='border'``: the pixel coordinate is clamped into
  [0, size - 1] before the four neighbours are blended (exactly ``F.grid_sample(..., mode='bilinear',
  padding_mode='border', align_corners=False)``).
* Offsets are the raw (pre-tanh) outputs (B, Nq, Hh, P, 2) of the offset Linear, last dim (x, y).
  The bounded offset in normalized units is delta = tanh(raw) * offset_scale * (2 / W, 2 / H): at
  most ``offset_scale`` BEV cells along each axis.
"""
from __future__ import annotations

import functools

import torch
import torch.nn.functional as F

from ..ops._common import tensor_arg
from ..ops._contracts import (check_attention_mlp, check_bev_deformable_attention, check_bev_sample,
                              check_offset_scale, check_temperature, check_tensor_like)

__all__ = [
    "GRID_CLAMP",
    "bev_attention_weights",
    "bev_deformable_attention",
    "bev_deformable_grid",
    "bev_sample",
]

#: Sampling grids (centre and offset points) are clamped to [-GRID_CLAMP, GRID_CLAMP].
GRID_CLAMP = 1.0 - 1e-4


# --------------------------------------------------------------------------------- validation
# The ops' checks are their contracts (livip3d/ops/_contracts.py), shared with the fused ops; the
# references convert num_heads, offset_scale and temperature as they always have (an int; float()).
def _check_tensor(tensor: object, name: str, dim: int, like: torch.Tensor | None = None,
                  like_name: str = "value") -> None:
    check_tensor_like(tensor_arg(tensor, name), name, dim, like, like_name)


def _check_int(number: object, name: str, minimum: int) -> int:
    if isinstance(number, bool) or not isinstance(number, int):
        raise TypeError(f"{name} must be an int, got {type(number).__name__}")
    if number < minimum:
        raise ValueError(f"{name} must be at least {minimum}, got {number}")
    return number


def _check_offset_scale(offset_scale: float) -> float:
    offset_scale = float(offset_scale)
    check_offset_scale(offset_scale)
    return offset_scale


def _check_temperature(temperature: float) -> float:
    temperature = float(temperature)
    check_temperature(temperature)
    return temperature


def _check_grid_inputs(reference_xy: torch.Tensor, offsets: torch.Tensor, like: torch.Tensor | None) -> None:
    _check_tensor(reference_xy, "reference_xy", 3, like)
    if like is None:
        _check_tensor(offsets, "offsets", 5, reference_xy, "reference_xy")
    else:
        _check_tensor(offsets, "offsets", 5, like)
    if reference_xy.shape[2] != 2:
        raise ValueError(f"reference_xy must be (B, Nq, 2), got shape {tuple(reference_xy.shape)}")
    if offsets.shape[4] != 2:
        raise ValueError(f"offsets must be (B, Nq, num_heads, P, 2) with last dim (x, y), "
                         f"got shape {tuple(offsets.shape)}")
    if offsets.shape[:2] != reference_xy.shape[:2]:
        raise ValueError(f"offsets (B, Nq) = {tuple(offsets.shape[:2])} does not match "
                         f"reference_xy (B, Nq) = {tuple(reference_xy.shape[:2])}")
    if offsets.shape[3] < 1:
        raise ValueError(f"offsets must have at least one point (P >= 1), got shape {tuple(offsets.shape)}")


# ---------------------------------------------------------------------------------- functions
def bev_deformable_grid(
    reference_xy: torch.Tensor,
    offsets: torch.Tensor,
    height: int,
    width: int,
    offset_scale: float = 1.5,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Sampling locations of the deformable BEV attention, in grid_sample's normalized coordinates.

    Args:
        reference_xy: (B, Nq, 2) reference points in [0, 1] map units, (x along W, y along H).
        offsets: (B, Nq, Hh, P, 2) raw (pre-tanh) offsets, last dim (x, y).
        height, width: H and W of the BEV map (cells).
        offset_scale: s, the largest offset in BEV cells (>= 0).

    Returns:
        centre_grid: (B, Nq, 2) ``clamp(2 * reference_xy - 1, -GRID_CLAMP, GRID_CLAMP)``.
        grid: (B, Nq, Hh, P, 2) ``clamp((2 * reference_xy - 1) + delta, -GRID_CLAMP, GRID_CLAMP)``.
        delta: (B, Nq, Hh, P, 2) ``tanh(offsets) * offset_scale * (2 / W, 2 / H)``, normalized units,
            not clamped (this is the delta the attention MLP sees).

    All in the dtype of the inputs. The formulas are evaluated literally in that order:
    ``(torch.tanh(offsets) * offset_scale) * per_axis`` where ``per_axis`` is the (2 / W, 2 / H)
    tensor in the input dtype, then ``centre + delta`` and the clamp.
    """
    _check_grid_inputs(reference_xy, offsets, None)
    height = _check_int(height, "height", 1)
    width = _check_int(width, "width", 1)
    offset_scale = _check_offset_scale(offset_scale)
    per_axis = torch.tensor([2.0 / width, 2.0 / height], dtype=offsets.dtype, device=offsets.device)
    delta = torch.tanh(offsets) * offset_scale * per_axis
    centre = 2 * reference_xy - 1  # (B, Nq, 2), unclamped
    grid = (centre[:, :, None, None, :] + delta).clamp(-GRID_CLAMP, GRID_CLAMP)
    centre_grid = centre.clamp(-GRID_CLAMP, GRID_CLAMP)
    return centre_grid, grid, delta


def _float32_under_autocast(fn):
    """The fused ops' autocast rule (livip3d/ops/_common.py, float32_under_autocast) for a
    reference: under torch.autocast for the inputs' device, bf16 / fp16 tensor arguments are cast
    to float32 (float64 stays) and the reference runs with autocast off, so a model on the
    reference backend computes these ops as the fused backend does."""
    def cast(x):
        if isinstance(x, torch.Tensor) and x.is_floating_point() and x.dtype != torch.float64:
            return x.float()
        return x

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        device = next((x.device for x in (*args, *kwargs.values()) if isinstance(x, torch.Tensor)), None)
        if device is None or not torch.is_autocast_enabled(device.type):
            return fn(*args, **kwargs)
        with torch.autocast(device.type, enabled=False):
            return fn(*map(cast, args), **{k: cast(v) for k, v in kwargs.items()})
    return wrapper


@_float32_under_autocast
def bev_sample(value: torch.Tensor, grid: torch.Tensor, num_heads: int) -> torch.Tensor:
    """Unfused per-head bilinear border sampling of the BEV map.

    Args:
        value: (B, E, H, W) BEV map; head h owns channels h*D .. (h+1)*D - 1, D = E / num_heads.
        grid: (B, Nq, num_heads, P, 2) sampling locations in normalized coordinates (x, y), [-1, 1]
            covering the map (values outside are allowed: border padding clamps them). Not clamped
            here; the caller clamps.
        num_heads: Hh, number of heads (E must be divisible by it).

    Returns:
        (B, Nq, num_heads, P, D): sample[b, q, h, p, d] = bilinear sample of channel h*D + d of
        value[b] at grid[b, q, h, p], ``padding_mode='border'``, ``align_corners=False``.

    Non-finite input: a NaN or -inf grid coordinate samples the first column (x) / row (y), +inf the
    last, as the border clamp of grid_sample's forward does; their grid gradient is zero (the
    clamp is active). NaN / inf in value propagate (IEEE arithmetic) into the samples whose four
    bilinear neighbours include that pixel.
    """
    value, grid = tensor_arg(value, "value"), tensor_arg(grid, "grid")
    head_dim = check_bev_sample(value, grid, _check_int(num_heads, "num_heads", 1))
    batch, channels, height, width = value.shape
    num_query, num_points = grid.shape[1], grid.shape[3]
    per_head_value = value.reshape(batch * num_heads, head_dim, height, width)
    # grid_sample's forward samples the first row / column at a NaN coordinate (as at -inf), but
    # its CPU backward indexes memory with it (a crash): a NaN coordinate becomes -2, which samples
    # the same border pixels, and gets the zero gradient of an active border clamp.
    grid = torch.where(torch.isnan(grid), torch.full_like(grid, -2.0), grid)
    per_head_grid = grid.permute(0, 2, 1, 3, 4).reshape(batch * num_heads, num_query, num_points, 2)
    sampled = F.grid_sample(per_head_value, per_head_grid, mode="bilinear", padding_mode="border",
                            align_corners=False)  # (B*Hh, D, Nq, P)
    return sampled.reshape(batch, num_heads, head_dim, num_query, num_points).permute(0, 3, 1, 4, 2)


def bev_attention_weights(
    samples: torch.Tensor,
    query: torch.Tensor,
    delta: torch.Tensor,
    w1: torch.Tensor,
    b1: torch.Tensor,
    w2: torch.Tensor,
    b2: torch.Tensor,
    temperature: float = 1.5,
) -> torch.Tensor:
    """Offset-attention weights over the P sampling points.

    Args:
        samples: (B, Nq, Hh, P, D) offset samples (``bev_sample`` output).
        query: (B, Nq, E), E = Hh * D; head h's query is query[..., h*D:(h+1)*D].
        delta: (B, Nq, Hh, P, 2) bounded offsets in normalized units (``bev_deformable_grid``).
        w1, b1: (hidden, 2D + 2), (hidden,): first Linear of the MLP (nn.Linear layout).
        w2, b2: (1, hidden), (1,): second Linear.
        temperature: T > 0.

    Returns:
        (B, Nq, Hh, P) weights = softmax over P of logit / T, where
        logit = w2 @ relu(w1 @ x + b1) + b2 and x = concat(sample (D), query head (D), delta (2)).
    """
    _check_tensor(samples, "samples", 5)
    _check_tensor(query, "query", 3, samples, "samples")
    _check_tensor(delta, "delta", 5, samples, "samples")
    batch, num_query, num_heads, num_points, head_dim = samples.shape
    if query.shape != (batch, num_query, num_heads * head_dim):
        raise ValueError(f"query must be (B, Nq, Hh * D) = ({batch}, {num_query}, {num_heads * head_dim}), "
                         f"got shape {tuple(query.shape)}")
    if delta.shape != (batch, num_query, num_heads, num_points, 2):
        raise ValueError(f"delta must be (B, Nq, Hh, P, 2) = ({batch}, {num_query}, {num_heads}, {num_points}, 2), "
                         f"got shape {tuple(delta.shape)}")
    check_attention_mlp(*(tensor_arg(t, name) for t, name in ((w1, "w1"), (b1, "b1"), (w2, "w2"), (b2, "b2"))),
                        head_dim, samples, "samples")
    temperature = _check_temperature(temperature)
    query_heads = query.reshape(batch, num_query, num_heads, 1, head_dim).expand(-1, -1, -1, num_points, -1)
    features = torch.cat([samples, query_heads, delta], dim=-1)  # (B, Nq, Hh, P, 2D + 2)
    hidden = torch.relu(F.linear(features, w1, b1))
    logits = F.linear(hidden, w2, b2).squeeze(-1)  # (B, Nq, Hh, P)
    return torch.softmax(logits / temperature, dim=-1)


@_float32_under_autocast
def bev_deformable_attention(
    value: torch.Tensor,
    reference_xy: torch.Tensor,
    offsets: torch.Tensor,
    query: torch.Tensor,
    w1: torch.Tensor,
    b1: torch.Tensor,
    w2: torch.Tensor,
    b2: torch.Tensor,
    num_heads: int = 8,
    offset_scale: float = 1.5,
    temperature: float = 1.5,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Deformable BEV sampling with offset-attention aggregation (docs/design.md §9), the reference.

    Args:
        value: (B, E, H, W) BEV value map, E = num_heads * D.
        reference_xy: (B, Nq, 2) reference points in [0, 1] map units, x along W, y along H.
        offsets: (B, Nq, num_heads, P, 2) raw (pre-tanh) offsets, last dim (x, y).
        query: (B, Nq, E) queries; head h uses channels h*D .. (h+1)*D - 1.
        w1, b1: (hidden, 2D + 2), (hidden,): first Linear of the attention MLP (shared by heads).
        w2, b2: (1, hidden), (1,): second Linear.
        num_heads: Hh (>= 1, divides E).
        offset_scale: s, the largest offset in BEV cells (>= 0).
        temperature: softmax temperature T (> 0).

    Returns:
        centre: (B, Nq, E) the sample at the clamped reference point, channel h*D + d.
        context: (B, Nq, E) sum over p of w[b, q, h, p] * sample[b, q, h, p, d], channel h*D + d,
            w = ``bev_attention_weights`` (softmax over the P offset points).

    Steps: ``bev_deformable_grid`` -> ``bev_sample`` of the centre (one point per head) and of the P
    offset points -> ``bev_attention_weights`` -> weighted sum. Differentiable with respect to every
    tensor input through torch autograd (border clamping and the grid clamp give zero gradient to
    locations outside the map, as grid_sample does).
    """
    tensors = [tensor_arg(t, name) for t, name in ((value, "value"), (reference_xy, "reference_xy"),
                                                  (offsets, "offsets"), (query, "query"), (w1, "w1"), (b1, "b1"),
                                                  (w2, "w2"), (b2, "b2"))]
    num_heads = _check_int(num_heads, "num_heads", 1)
    offset_scale, temperature = float(offset_scale), float(temperature)
    check_bev_deformable_attention(*tensors, num_heads, offset_scale, temperature)
    batch, channels, height, width = value.shape
    num_query = reference_xy.shape[1]

    centre_grid, grid, delta = bev_deformable_grid(reference_xy, offsets, height, width, offset_scale)
    centre_grid = centre_grid[:, :, None, None, :].expand(batch, num_query, num_heads, 1, 2)
    centre = bev_sample(value, centre_grid, num_heads)  # (B, Nq, Hh, 1, D)
    samples = bev_sample(value, grid, num_heads)  # (B, Nq, Hh, P, D)
    weights = bev_attention_weights(samples, query, delta, w1, b1, w2, b2, temperature)  # (B, Nq, Hh, P)
    context = (weights[..., None] * samples).sum(dim=3)  # (B, Nq, Hh, D)
    return centre.reshape(batch, num_query, channels), context.reshape(batch, num_query, channels)
