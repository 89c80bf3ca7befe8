// bev_sample: the unfused per-head bilinear border sampling of a BEV map (docs/design.md §10: the
// sampling step of §9, for models with other attention forms). Shared checks; the math is common/bev_math.h's.
#pragma once

#include <ATen/core/Tensor.h>

#include "bev_map.h"

namespace livip3d {

// value (B, E, H, W) floating, grid (B, Nq, num_heads, P, 2) of its dtype and device, E divisible
// by num_heads; each error names the argument at fault.
void check_bev_sample(const at::Tensor& value, const at::Tensor& grid, int64_t num_heads);

// The forward checks plus grad (B, Nq, num_heads, P, D) in the dtype of value.
void check_bev_sample_backward(const at::Tensor& grad, const at::Tensor& value, const at::Tensor& grid,
                               int64_t num_heads);

}  // namespace livip3d
