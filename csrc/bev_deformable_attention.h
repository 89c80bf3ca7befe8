// bev_deformable_attention: deformable BEV sampling with offset-attention aggregation (docs/design.md §9).
// Shared checks both backends use; the math lives in common/bev_math.h.
#pragma once

#include <ATen/core/Tensor.h>

#include "bev_map.h"

namespace livip3d {

// Checks the forward arguments (shapes, one dtype and device for every tensor, num_heads,
// offset_scale, temperature), each error naming the argument at fault.
void check_bev_deformable_attention(const at::Tensor& value, const at::Tensor& reference_xy,
                                    const at::Tensor& offsets, const at::Tensor& query, const at::Tensor& w1,
                                    const at::Tensor& b1, const at::Tensor& w2, const at::Tensor& b2,
                                    int64_t num_heads, double offset_scale, double temperature);

// The forward checks plus grad_centre and grad_context of shape (B, Nq, E) in the dtype of value.
void check_bev_deformable_attention_backward(const at::Tensor& grad_centre, const at::Tensor& grad_context,
                                             const at::Tensor& value, const at::Tensor& reference_xy,
                                             const at::Tensor& offsets, const at::Tensor& query,
                                             const at::Tensor& w1, const at::Tensor& b1, const at::Tensor& w2,
                                             const at::Tensor& b2, int64_t num_heads, double offset_scale,
                                             double temperature);

}  // namespace livip3d
