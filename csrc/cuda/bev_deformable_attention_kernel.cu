// bev_deformable_attention on the GPU, the host side: argument checks, layouts, the choice of
// kernels and the launches. One warp per (b, q, h) task; the P x D samples live in shared memory
// only.
//
// Value is read through its strides: with a channels-last map a head's D channels at one pixel are
// one coalesced 4 * D byte read (and the value-gradient scatter one coalesced atomic burst), with a
// contiguous (B, E, H, W) map every lane touches its own cache line.
//
// Backward: persistent warps recompute the forward of their tasks and backpropagate. The value
// gradient is scattered with atomics (so its bits depend on the order the warps run in, like
// grid_sample's backward); the MLP weight gradients are summed per warp in shared memory, per block
// in warp order and over blocks in block order by a second kernel, so they are deterministic; the
// reference_xy gradient is written per head and summed over heads in head order.
//
// The kernels, by role (bev_deformable_attention/): shape.cuh (sizes, shared-memory layout),
// device.cuh (device helpers), generic.cuh (the kernels for every shape), fast.cuh (the fast path:
// head_dim == 32, hidden <= 32, P <= 4, float accumulation; the tiny config, D = 8, never takes it),
// launch.cuh (which kernels a call takes, launch shapes, the launch cache).
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/cuda/CUDAContext.h>
#include <c10/cuda/CUDAGuard.h>
#include <torch/library.h>

#include <algorithm>
#include <tuple>

#include "../bev_deformable_attention.h"
#include "bev_deformable_attention/launch.cuh"
#include "cuda_helpers.cuh"

namespace livip3d {
namespace cuda {
namespace bev_attention {
namespace {

std::tuple<at::Tensor, at::Tensor> bev_deformable_attention_cuda(
    const at::Tensor& value_in, const at::Tensor& ref_in, const at::Tensor& offsets_in, const at::Tensor& query_in,
    const at::Tensor& w1_in, const at::Tensor& b1_in, const at::Tensor& w2_in, const at::Tensor& b2_in,
    int64_t num_heads, double offset_scale, double temperature) {
  check_bev_deformable_attention(value_in, ref_in, offsets_in, query_in, w1_in, b1_in, w2_in, b2_in, num_heads,
                                 offset_scale, temperature);
  const c10::cuda::CUDAGuard guard(value_in.device());
  const at::Tensor value = bev_map_layout(value_in), ref = ref_in.contiguous(), offsets = offsets_in.contiguous(),
                   query = query_in.contiguous(), w1 = w1_in.contiguous(), b1 = b1_in.contiguous(),
                   w2 = w2_in.contiguous(), b2 = b2_in.contiguous();
  at::Tensor centre = at::empty(query.sizes(), query.options());
  at::Tensor context = at::empty(query.sizes(), query.options());
  if (query.numel() == 0) return {centre, context};
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, value.scalar_type(), "bev_deformable_attention_cuda", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    const BevShape<acc_t> s = shape_of<acc_t>(value, offsets, w1, num_heads, offset_scale, temperature);
    const auto stream = at::cuda::getCurrentCUDAStream();
    if (try_forward_fast<scalar_t>(s, value, ref, offsets, query, w1, b1, w2, b2, centre, context, stream)) return;
    const auto [warps, bytes] = launch_shape(s, false, "bev_deformable_attention");
    auto kernel = bev_attention_forward_kernel<scalar_t, acc_t>;
    allow_shared(kernel, bytes);
    const int64_t blocks = (s.tasks + warps - 1) / warps;
    TORCH_CHECK_VALUE(blocks < (int64_t(1) << 31), "bev_deformable_attention: too many queries for one launch");
    kernel<<<static_cast<unsigned int>(blocks), warps * 32, bytes, stream>>>(
        s, value.const_data_ptr<scalar_t>(), ref.const_data_ptr<scalar_t>(), offsets.const_data_ptr<scalar_t>(),
        query.const_data_ptr<scalar_t>(), w1.const_data_ptr<scalar_t>(), b1.const_data_ptr<scalar_t>(),
        w2.const_data_ptr<scalar_t>(), b2.const_data_ptr<scalar_t>(), centre.mutable_data_ptr<scalar_t>(),
        context.mutable_data_ptr<scalar_t>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return {centre, context};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor>
bev_deformable_attention_backward_cuda(const at::Tensor& grad_centre_in, const at::Tensor& grad_context_in,
                                       const at::Tensor& value_in, const at::Tensor& ref_in,
                                       const at::Tensor& offsets_in, const at::Tensor& query_in,
                                       const at::Tensor& w1_in, const at::Tensor& b1_in, const at::Tensor& w2_in,
                                       const at::Tensor& b2_in, int64_t num_heads, double offset_scale,
                                       double temperature) {
  check_bev_deformable_attention_backward(grad_centre_in, grad_context_in, value_in, ref_in, offsets_in, query_in,
                                          w1_in, b1_in, w2_in, b2_in, num_heads, offset_scale, temperature);
  alert_atomic_backward("livip3d.ops.bev_deformable_attention backward (CUDA)");
  const c10::cuda::CUDAGuard guard(value_in.device());
  const at::Tensor value = bev_map_layout(value_in), ref = ref_in.contiguous(), offsets = offsets_in.contiguous(),
                   query = query_in.contiguous(), w1 = w1_in.contiguous(), b1 = b1_in.contiguous(),
                   w2 = w2_in.contiguous(), b2 = b2_in.contiguous(), grad_centre = grad_centre_in.contiguous(),
                   grad_context = grad_context_in.contiguous();
  const auto dtype = value.scalar_type();
  at::Tensor grad_value, grad_ref, grad_offsets, grad_query, grad_w1, grad_b1, grad_w2, grad_b2;
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, dtype, "bev_deformable_attention_backward_cuda", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    const BevShape<acc_t> s = shape_of<acc_t>(value, offsets, w1, num_heads, offset_scale, temperature);
    const auto acc_opts = value.options().dtype(c10::CppTypeToScalarType<acc_t>::value);
    const int64_t hid = s.hidden, width1 = 2 * s.head_dim + 2, mlp_n = mlp_floats(s);
    at::Tensor gv = at::zeros_like(value, acc_opts);  // the strides of value (dense: preserved)
    TORCH_INTERNAL_ASSERT(gv.strides() == value.strides());
    at::Tensor gref_heads = at::empty({value.size(0), s.num_query, s.num_heads, 2}, acc_opts);
    at::Tensor goff = at::empty(offsets.sizes(), acc_opts);
    at::Tensor gq = at::empty(query.sizes(), acc_opts);
    // Written whole by finish_backward_kernel when there are tasks; no tasks: zero MLP gradients.
    at::Tensor total = s.tasks > 0 ? at::empty({mlp_n}, acc_opts) : at::zeros({mlp_n}, acc_opts);
    at::Tensor gref = at::empty({value.size(0), s.num_query, 2}, acc_opts);
    if (s.tasks > 0) {
      const auto stream = at::cuda::getCurrentCUDAStream();
      at::Tensor partials;
      auto launch = [&](auto kernel, int warps, int64_t bytes) {
        allow_shared(kernel, bytes);
        // Persistent blocks: as many as run at once, so the MLP partials stay few.
        const int64_t blocks = resident_blocks(kernel, warps * 32, bytes, (s.tasks + warps - 1) / warps);
        partials = at::empty({blocks, mlp_n}, acc_opts);
        kernel<<<static_cast<unsigned int>(blocks), warps * 32, bytes, stream>>>(
            s, grad_centre.const_data_ptr<scalar_t>(), grad_context.const_data_ptr<scalar_t>(),
            value.const_data_ptr<scalar_t>(), ref.const_data_ptr<scalar_t>(), offsets.const_data_ptr<scalar_t>(),
            query.const_data_ptr<scalar_t>(), w1.const_data_ptr<scalar_t>(), b1.const_data_ptr<scalar_t>(),
            w2.const_data_ptr<scalar_t>(), b2.const_data_ptr<scalar_t>(), gv.mutable_data_ptr<acc_t>(),
            gref_heads.mutable_data_ptr<acc_t>(), goff.mutable_data_ptr<acc_t>(), gq.mutable_data_ptr<acc_t>(),
            partials.mutable_data_ptr<acc_t>());
        C10_CUDA_KERNEL_LAUNCH_CHECK();
      };
      if (!try_backward_fast<scalar_t>(s, launch)) {
        const auto [warps, bytes] = launch_shape(s, true, "bev_deformable_attention backward");
        launch(bev_attention_backward_kernel<scalar_t, acc_t>, warps, bytes);
      }
      const int64_t ref_entries = gref.numel();
      finish_backward_kernel<acc_t><<<blocks_for(std::max(mlp_n * 32, ref_entries)), kThreads, 0, stream>>>(
          partials.const_data_ptr<acc_t>(), partials.size(0), mlp_n, width1, hid,
          gref_heads.const_data_ptr<acc_t>(), ref_entries, s.num_heads, total.mutable_data_ptr<acc_t>(),
          gref.mutable_data_ptr<acc_t>());
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    }
    grad_value = gv.to(dtype);
    grad_ref = gref.to(dtype);
    grad_offsets = goff.to(dtype);
    grad_query = gq.to(dtype);
    grad_w1 = total.narrow(0, 0, width1 * hid).view({hid, width1}).to(dtype);
    grad_b1 = total.narrow(0, width1 * hid, hid).to(dtype);
    grad_w2 = total.narrow(0, width1 * hid + hid, hid).view({1, hid}).to(dtype);
    grad_b2 = total.narrow(0, width1 * hid + 2 * hid, 1).to(dtype);
  });
  return {grad_value, grad_ref, grad_offsets, grad_query, grad_w1, grad_b1, grad_w2, grad_b2};
}

}  // namespace

TORCH_LIBRARY_IMPL(livip3d, CUDA, m) {
  m.impl("bev_deformable_attention", &bev_deformable_attention_cuda);
  m.impl("_bev_deformable_attention_backward", &bev_deformable_attention_backward_cuda);
}

}  // namespace bev_attention
}  // namespace cuda
}  // namespace livip3d
