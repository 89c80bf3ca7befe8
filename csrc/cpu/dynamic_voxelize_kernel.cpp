// dynamic_voxelize on the CPU: each point's cell, independently, in parallel (docs/design.md §3.1).
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>
#include <ATen/ops/empty.h>
#include <torch/library.h>

#include "../dynamic_voxelize.h"

namespace livip3d {
namespace {

at::Tensor dynamic_voxelize_cpu(const at::Tensor& points, at::ArrayRef<double> voxel_size,
                                at::ArrayRef<double> point_cloud_range) {
  const GridSpec spec = check_dynamic_voxelize(points, voxel_size, point_cloud_range);
  const int64_t n = points.size(0);
  at::Tensor coors = at::empty({n, 3}, points.options().dtype(at::kInt));
  if (n == 0) return coors;
  // Read through the strides: only x, y, z of each row are needed, so a view is never copied.
  const int64_t row_stride = points.stride(0), channel_stride = points.stride(1);
  int32_t* out = coors.mutable_data_ptr<int32_t>();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, points.scalar_type(), "dynamic_voxelize_cpu", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    const auto grid = spec.as<acc_t>();
    const scalar_t* p = points.const_data_ptr<scalar_t>();
    at::parallel_for(0, n, 4096, [&](int64_t begin, int64_t end) {
      for (int64_t i = begin; i < end; ++i) {
        const scalar_t* q = p + i * row_stride;
        grid.write_zyx(static_cast<acc_t>(q[0]), static_cast<acc_t>(q[channel_stride]),
                       static_cast<acc_t>(q[2 * channel_stride]), out + 3 * i);
      }
    });
  });
  return coors;
}

}  // namespace

TORCH_LIBRARY_IMPL(livip3d, CPU, m) { m.impl("dynamic_voxelize", &dynamic_voxelize_cpu); }

}  // namespace livip3d
