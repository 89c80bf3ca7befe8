// bev_sample on the CPU. Forward: parallel over (b, q), a head's D channels per sample. Backward:
// parallel over the (b, h) heads, which own disjoint channels of value, so the value scatter needs
// no atomics and its summation order (query, then point order) does not depend on the thread count.
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>
#include <ATen/ops/empty.h>
#include <torch/library.h>

#include "../bev_sample.h"
#include "../common/bev_math.h"
#include "runtime.h"

namespace livip3d {
namespace {

// How many samples ahead the backward prefetches (a few: each asks for ~16 lines).
constexpr int64_t kAhead = 4;

// Prefetches the lines of n contiguous channels starting at p (write intent for a gradient). The
// BEV attention kernels' prefetch helpers (bev_deformable_attention/prefetch.h) live in the
// namespace of each instruction-set build, which this translation unit is not part of.
template <typename T>
inline void prefetch_channels(const T* p, int64_t n, bool write) {
  const uintptr_t last = reinterpret_cast<uintptr_t>(p + n - 1);
  for (uintptr_t a = reinterpret_cast<uintptr_t>(p) & ~uintptr_t(63); a <= last; a += 64) {
    if (write) {
      __builtin_prefetch(reinterpret_cast<const char*>(a), 1);
    } else {
      __builtin_prefetch(reinterpret_cast<const char*>(a));
    }
  }
}

at::Tensor bev_sample_cpu(const at::Tensor& value_in, const at::Tensor& grid_in, int64_t num_heads) {
  check_bev_sample(value_in, grid_in, num_heads);
  const at::Tensor value = bev_map_layout(value_in), grid = grid_in.contiguous();
  const int64_t batch = value.size(0), height = value.size(2), width = value.size(3);
  const int64_t head_dim = value.size(1) / num_heads, num_query = grid.size(1), num_points = grid.size(3);
  at::Tensor out = at::empty({batch, num_query, num_heads, num_points, head_dim}, value.options());
  const MapStrides m = map_strides(value);
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, value.scalar_type(), "bev_sample_cpu", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    const scalar_t* pv = value.const_data_ptr<scalar_t>();
    const scalar_t* pg = grid.const_data_ptr<scalar_t>();
    scalar_t* po = out.mutable_data_ptr<scalar_t>();
    at::parallel_for(0, batch * num_query, 16, [&](int64_t begin, int64_t end) {
      for (int64_t bq = begin; bq < end; ++bq) {
        const int64_t b = bq / num_query;
        const auto corners = [&](int64_t sample) {
          return bev::bilinear_border(static_cast<acc_t>(pg[sample * 2]), static_cast<acc_t>(pg[sample * 2 + 1]),
                                      height, width, m.row, m.col);
        };
        for (int64_t hp = 0; hp < num_heads * num_points; ++hp) {
          const int64_t h = hp / num_points, sample = bq * num_heads * num_points + hp;
          const bev::Bilinear<acc_t> bil = corners(sample);
          const scalar_t* vh = pv + b * m.batch + h * head_dim * m.channel;
          if (m.channel == 1 && hp + kAhead < num_heads * num_points) {  // as in the backward
            const int64_t ahead = hp + kAhead;
            const bev::Bilinear<acc_t> next = corners(sample + kAhead);
            const scalar_t* vnext = pv + b * m.batch + (ahead / num_points) * head_dim;
            for (int c = 0; c < 4; ++c) {
              if (next.valid[c]) prefetch_channels(vnext + next.offset[c], head_dim, false);
            }
          }
          scalar_t* o = po + sample * head_dim;
          for (int64_t d = 0; d < head_dim; ++d) o[d] = static_cast<scalar_t>(bev::sample_channel(bil, vh + d * m.channel));
        }
      }
    });
  });
  return out;
}

std::tuple<at::Tensor, at::Tensor> bev_sample_backward_cpu(const at::Tensor& grad_in, const at::Tensor& value_in,
                                                           const at::Tensor& grid_in, int64_t num_heads) {
  check_bev_sample_backward(grad_in, value_in, grid_in, num_heads);
  const at::Tensor value = bev_map_layout(value_in), grid = grid_in.contiguous(), grad = grad_in.contiguous();
  const int64_t batch = value.size(0), height = value.size(2), width = value.size(3);
  const int64_t head_dim = value.size(1) / num_heads, num_query = grid.size(1), num_points = grid.size(3);
  const MapStrides m = map_strides(value);
  const auto dtype = value.scalar_type();
  at::Tensor grad_value, grad_grid;
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, dtype, "bev_sample_backward_cpu", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    const auto acc_opts = value.options().dtype(c10::CppTypeToScalarType<acc_t>::value);
    at::Tensor gv = cpu::zeros_like_map(value, acc_opts);  // pooled zero pages, the strides of value
    TORCH_INTERNAL_ASSERT(gv.strides() == value.strides());
    at::Tensor gg = at::empty(grid.sizes(), acc_opts);
    const scalar_t* pv = value.const_data_ptr<scalar_t>();
    const scalar_t* pg = grid.const_data_ptr<scalar_t>();
    const scalar_t* pgrad = grad.const_data_ptr<scalar_t>();
    acc_t* pgv = gv.mutable_data_ptr<acc_t>();
    acc_t* pgg = gg.mutable_data_ptr<acc_t>();
    at::parallel_for(0, batch * num_heads, 1, [&](int64_t begin, int64_t end) {
      for (int64_t task = begin; task < end; ++task) {
        const int64_t b = task / num_heads, h = task % num_heads;
        const scalar_t* vh = pv + b * m.batch + h * head_dim * m.channel;
        acc_t* gvh = pgv + b * m.batch + h * head_dim * m.channel;
        const auto sample_of = [&](int64_t i) {  // the task's i-th sample, i = q * num_points + p
          return ((b * num_query + i / num_points) * num_heads + h) * num_points + i % num_points;
        };
        const auto corners = [&](int64_t sample) {
          return bev::bilinear_border(static_cast<acc_t>(pg[sample * 2]), static_cast<acc_t>(pg[sample * 2 + 1]),
                                      height, width, m.row, m.col);
        };
        for (int64_t i = 0; i < num_query * num_points; ++i) {
          const int64_t sample = sample_of(i);
          const bev::Bilinear<acc_t> bil = corners(sample);
          if (m.channel == 1 && i + kAhead < num_query * num_points) {
            // The scatter is bound by memory latency (random cells of a 64 MiB map): ask for the
            // lines of the sample kAhead on, its value lines and (with write intent) its gradient's.
            const bev::Bilinear<acc_t> next = corners(sample_of(i + kAhead));
            for (int c = 0; c < 4; ++c) {
              if (!next.valid[c]) continue;
              prefetch_channels(vh + next.offset[c], head_dim, false);
              prefetch_channels(gvh + next.offset[c], head_dim, true);
            }
          }
          const scalar_t* g = pgrad + sample * head_dim;
          // The value scatter corner by corner: on a channels-last map a corner's D channels are
          // contiguous, a loop the compiler vectorizes. Each element gets the same adds in the
          // same order as channel by channel (the corners of one sample are distinct cells).
          for (int c = 0; c < 4; ++c) {
            if (!bil.valid[c]) continue;
            acc_t* gp = gvh + bil.offset[c];
            const acc_t w = bil.weight[c];
            if (m.channel == 1) {
              for (int64_t d = 0; d < head_dim; ++d) gp[d] += w * static_cast<acc_t>(g[d]);
            } else {
              for (int64_t d = 0; d < head_dim; ++d) gp[d * m.channel] += w * static_cast<acc_t>(g[d]);
            }
          }
          acc_t gix = acc_t(0), giy = acc_t(0);
          for (int64_t d = 0; d < head_dim; ++d) {
            bev::sample_channel_pixel_grad(bil, vh + d * m.channel, static_cast<acc_t>(g[d]), &gix, &giy);
          }
          pgg[sample * 2] = gix * bil.ax.grad_mult;
          pgg[sample * 2 + 1] = giy * bil.ay.grad_mult;
        }
      }
    });
    grad_value = gv.to(dtype);
    grad_grid = gg.to(dtype);
  });
  return {grad_value, grad_grid};
}

}  // namespace

TORCH_LIBRARY_IMPL(livip3d, CPU, m) {
  m.impl("bev_sample", &bev_sample_cpu);
  m.impl("_bev_sample_backward", &bev_sample_backward_cpu);
}

}  // namespace livip3d
