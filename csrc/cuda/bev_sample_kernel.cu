// bev_sample on the GPU: one warp per sample (b, q, h, p), lanes over the head's D channels (one
// coalesced read per neighbour with a channels-last map). The backward scatters into the value
// gradient with atomics (order-dependent bits, as grid_sample's backward) and reduces the grid
// gradient over the channels with warp shuffles.
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/cuda/CUDAContext.h>
#include <c10/cuda/CUDAGuard.h>
#include <torch/library.h>

#include "../bev_sample.h"
#include "../common/bev_math.h"
#include "cuda_helpers.cuh"

namespace livip3d {
namespace cuda {
namespace {

constexpr int kWarps = 8;

struct SampleShape {
  int64_t samples, per_batch, points_per_batch_head, num_points, num_heads, head_dim, height, width;
  MapStrides map;
};

SampleShape sample_shape(const at::Tensor& value, const at::Tensor& grid, int64_t num_heads) {
  SampleShape s;
  s.num_heads = num_heads;
  s.num_points = grid.size(3);
  s.head_dim = value.size(1) / num_heads;
  s.height = value.size(2);
  s.width = value.size(3);
  s.samples = grid.numel() / 2;
  s.per_batch = grid.size(1) * num_heads * s.num_points;  // samples per batch element
  s.map = map_strides(value);
  return s;
}

template <typename scalar_t, typename acc_t>
__device__ __forceinline__ bev::Bilinear<acc_t> locate(const SampleShape& s, const scalar_t* __restrict__ grid,
                                                       int64_t sample, int64_t* head_offset) {
  const int64_t b = sample / s.per_batch, h = (sample / s.num_points) % s.num_heads;
  *head_offset = b * s.map.batch + h * s.head_dim * s.map.channel;
  return bev::bilinear_border(static_cast<acc_t>(grid[sample * 2]), static_cast<acc_t>(grid[sample * 2 + 1]),
                              s.height, s.width, s.map.row, s.map.col);
}

template <typename scalar_t>
__global__ void __launch_bounds__(kWarps * 32)
    bev_sample_kernel(SampleShape s, const scalar_t* __restrict__ value, const scalar_t* __restrict__ grid,
                      scalar_t* __restrict__ out) {
  using acc_t = at::opmath_type<scalar_t>;
  const int lane = threadIdx.x % 32;
  for (int64_t sample = blockIdx.x * static_cast<int64_t>(kWarps) + threadIdx.x / 32; sample < s.samples;
       sample += static_cast<int64_t>(gridDim.x) * kWarps) {
    int64_t head;
    const bev::Bilinear<acc_t> bil = locate<scalar_t, acc_t>(s, grid, sample, &head);
    for (int64_t d = lane; d < s.head_dim; d += 32) {
      out[sample * s.head_dim + d] = static_cast<scalar_t>(bev::sample_channel(bil, value + head + d * s.map.channel));
    }
  }
}

template <typename scalar_t>
__global__ void __launch_bounds__(kWarps * 32)
    bev_sample_backward_kernel(SampleShape s, const scalar_t* __restrict__ grad, const scalar_t* __restrict__ value,
                               const scalar_t* __restrict__ grid, at::opmath_type<scalar_t>* __restrict__ grad_value,
                               at::opmath_type<scalar_t>* __restrict__ grad_grid) {
  using acc_t = at::opmath_type<scalar_t>;
  const int lane = threadIdx.x % 32;
  for (int64_t sample = blockIdx.x * static_cast<int64_t>(kWarps) + threadIdx.x / 32; sample < s.samples;
       sample += static_cast<int64_t>(gridDim.x) * kWarps) {
    int64_t head;
    const bev::Bilinear<acc_t> bil = locate<scalar_t, acc_t>(s, grid, sample, &head);
    acc_t gix = acc_t(0), giy = acc_t(0);
    for (int64_t d = lane; d < s.head_dim; d += 32) {
      const acc_t g = static_cast<acc_t>(grad[sample * s.head_dim + d]);
      acc_t* gp = grad_value + head + d * s.map.channel;
#pragma unroll
      for (int c = 0; c < 4; ++c) {
        if (bil.valid[c]) atomicAdd(gp + bil.offset[c], bil.weight[c] * g);
      }
      bev::sample_channel_pixel_grad(bil, value + head + d * s.map.channel, g, &gix, &giy);
    }
#pragma unroll
    for (int o = 16; o > 0; o >>= 1) {
      gix += __shfl_xor_sync(0xffffffffu, gix, o);
      giy += __shfl_xor_sync(0xffffffffu, giy, o);
    }
    if (lane == 0) {
      grad_grid[sample * 2] = gix * bil.ax.grad_mult;
      grad_grid[sample * 2 + 1] = giy * bil.ay.grad_mult;
    }
  }
}

unsigned int warp_blocks(int64_t samples) {
  return static_cast<unsigned int>(std::max<int64_t>(1, std::min<int64_t>((samples + kWarps - 1) / kWarps, 1 << 20)));
}

at::Tensor bev_sample_cuda(const at::Tensor& value_in, const at::Tensor& grid_in, int64_t num_heads) {
  check_bev_sample(value_in, grid_in, num_heads);
  const c10::cuda::CUDAGuard guard(value_in.device());
  const at::Tensor value = bev_map_layout(value_in), grid = grid_in.contiguous();
  const SampleShape s = sample_shape(value, grid, num_heads);
  at::Tensor out = at::empty({grid.size(0), grid.size(1), num_heads, s.num_points, s.head_dim}, value.options());
  if (out.numel() == 0) return out;
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, value.scalar_type(), "bev_sample_cuda", [&] {
    bev_sample_kernel<scalar_t><<<warp_blocks(s.samples), kWarps * 32, 0, at::cuda::getCurrentCUDAStream()>>>(
        s, value.const_data_ptr<scalar_t>(), grid.const_data_ptr<scalar_t>(), out.mutable_data_ptr<scalar_t>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return out;
}

std::tuple<at::Tensor, at::Tensor> bev_sample_backward_cuda(const at::Tensor& grad_in, const at::Tensor& value_in,
                                                            const at::Tensor& grid_in, int64_t num_heads) {
  check_bev_sample_backward(grad_in, value_in, grid_in, num_heads);
  alert_atomic_backward("livip3d.ops.bev_sample backward (CUDA)");
  const c10::cuda::CUDAGuard guard(value_in.device());
  const at::Tensor value = bev_map_layout(value_in), grid = grid_in.contiguous(), grad = grad_in.contiguous();
  const SampleShape s = sample_shape(value, grid, num_heads);
  const auto dtype = value.scalar_type();
  at::Tensor grad_value, grad_grid;
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, dtype, "bev_sample_backward_cuda", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    const auto acc_opts = value.options().dtype(c10::CppTypeToScalarType<acc_t>::value);
    at::Tensor gv = at::zeros_like(value, acc_opts);  // the strides of value (dense: preserved)
    TORCH_INTERNAL_ASSERT(gv.strides() == value.strides());
    at::Tensor gg = at::empty(grid.sizes(), acc_opts);
    if (s.samples > 0 && s.head_dim > 0) {
      bev_sample_backward_kernel<scalar_t>
          <<<warp_blocks(s.samples), kWarps * 32, 0, at::cuda::getCurrentCUDAStream()>>>(
              s, grad.const_data_ptr<scalar_t>(), value.const_data_ptr<scalar_t>(), grid.const_data_ptr<scalar_t>(),
              gv.mutable_data_ptr<acc_t>(), gg.mutable_data_ptr<acc_t>());
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    } else {
      gg.zero_();
    }
    grad_value = gv.to(dtype);
    grad_grid = gg.to(dtype);
  });
  return {grad_value, grad_grid};
}

}  // namespace

TORCH_LIBRARY_IMPL(livip3d, CUDA, m) {
  m.impl("bev_sample", &bev_sample_cuda);
  m.impl("_bev_sample_backward", &bev_sample_backward_cuda);
}

}  // namespace cuda
}  // namespace livip3d
