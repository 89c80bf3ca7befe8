// pillar_features on the CPU: voxels in parallel, the math from common/pillar_math.h.
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>
#include <ATen/ops/zeros.h>
#include <torch/library.h>

#include "../pillar_features.h"

namespace livip3d {
namespace {

at::Tensor pillar_features_cpu(const at::Tensor& voxels_in, const at::Tensor& num_points_in,
                               const at::Tensor& coors_in, at::ArrayRef<double> voxel_size,
                               at::ArrayRef<double> point_cloud_range, bool with_center_z,
                               bool with_distance) {
  const GridSpec spec =
      check_pillar_features(voxels_in, num_points_in, coors_in, voxel_size, point_cloud_range);
  const at::Tensor voxels = voxels_in.contiguous();
  const at::Tensor num_points = num_points_in.contiguous();
  const at::Tensor coors = coors_in.contiguous();
  const int64_t m = voxels.size(0), max_points = voxels.size(1), channels = voxels.size(2);
  const int64_t out_channels = decorated_width(channels, with_center_z, with_distance);
  const int64_t coor_columns = coors.size(1);
  at::Tensor out = at::zeros({m, max_points, out_channels}, voxels.options());
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, voxels.scalar_type(), "pillar_features_cpu", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    const auto grid = spec.as<acc_t>();
    const auto extra = make_decorations<acc_t>(spec, with_center_z, with_distance);
    const scalar_t* v = voxels.const_data_ptr<scalar_t>();
    const int32_t* n = num_points.const_data_ptr<int32_t>();
    const int32_t* c = coors.const_data_ptr<int32_t>();
    scalar_t* o = out.mutable_data_ptr<scalar_t>();
    at::parallel_for(0, m, 64, [&](int64_t begin, int64_t end) {
      for (int64_t r = begin; r < end; ++r) {
        const scalar_t* voxel = v + r * max_points * channels;
        const int count = static_cast<int>(std::min<int64_t>(std::max(n[r], 0), max_points));
        acc_t mean[3];
        voxel_mean<acc_t>([&](int k) { return voxel + k * channels; }, count, mean);
        const acc_t cx = grid.centre(0, c[r * coor_columns + coor_columns - 1]);
        const acc_t cy = grid.centre(1, c[r * coor_columns + coor_columns - 2]);
        const acc_t cz = extra.centre(c[r * coor_columns + coor_columns - 3]);
        for (int k = 0; k < count; ++k) {
          scalar_t* dst = o + (r * max_points + k) * out_channels;
          decorate_point<acc_t>(voxel + k * channels, static_cast<int>(channels), mean, cx, cy, extra, cz,
                                [&](int ch, acc_t value) { dst[ch] = static_cast<scalar_t>(value); });
        }
      }
    });
  });
  return out;
}

}  // namespace

TORCH_LIBRARY_IMPL(livip3d, CPU, m) { m.impl("pillar_features", &pillar_features_cpu); }

}  // namespace livip3d
