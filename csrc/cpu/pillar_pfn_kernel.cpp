// pillar_pfn on the CPU: voxels in parallel, each decorated slot by slot (common/pillar_math.h)
// and reduced through the folded PFN (folded_pfn.h), as pillar_encode does after its voxelization.
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>

#include "../pillar_pfn.h"
#include "folded_pfn.h"

namespace livip3d {
namespace {

at::Tensor pillar_pfn_cpu(const at::Tensor& voxels_in, const at::Tensor& num_points_in, const at::Tensor& coors_in,
                          at::ArrayRef<double> voxel_size, at::ArrayRef<double> point_cloud_range,
                          const at::Tensor& weight_in, const at::Tensor& bias_in, bool with_center_z,
                          bool with_distance) {
  const GridSpec spec = check_pillar_pfn(voxels_in, num_points_in, coors_in, voxel_size, point_cloud_range,
                                         weight_in, bias_in, with_center_z, with_distance);
  const at::Tensor voxels = voxels_in.contiguous();
  const at::Tensor num_points = num_points_in.contiguous();
  const at::Tensor coors = coors_in.contiguous();
  const at::Tensor weight = weight_in.contiguous();
  const at::Tensor bias = bias_in.contiguous();
  const int64_t m = voxels.size(0), max_points = voxels.size(1), channels = voxels.size(2);
  const int64_t width = decorated_width(channels, with_center_z, with_distance);
  const int64_t out_channels = weight.size(0), coor_columns = coors.size(1);
  at::Tensor out = at::empty({m, out_channels}, voxels.options());
  if (out.numel() == 0) return out;
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, voxels.scalar_type(), "pillar_pfn_cpu", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    const auto grid = spec.as<acc_t>();
    const auto extra = make_decorations<acc_t>(spec, with_center_z, with_distance);
    const cpu::FoldedPfn<acc_t> pfn(weight.const_data_ptr<scalar_t>(), bias.const_data_ptr<scalar_t>(), out_channels,
                                    width);
    const scalar_t* v = voxels.const_data_ptr<scalar_t>();
    const int32_t* n = num_points.const_data_ptr<int32_t>();
    const int32_t* c = coors.const_data_ptr<int32_t>();
    scalar_t* o = out.mutable_data_ptr<scalar_t>();
    at::parallel_for(0, m, 64, [&](int64_t begin, int64_t end) {
      std::vector<acc_t> feature(width), best = pfn.make_best();
      for (int64_t r = begin; r < end; ++r) {
        const scalar_t* voxel = v + r * max_points * channels;
        const int count = static_cast<int>(std::min<int64_t>(std::max(n[r], 0), max_points));
        acc_t mean[3];
        voxel_mean<acc_t>([&](int k) { return voxel + k * channels; }, count, mean);
        const int32_t* coor = c + r * coor_columns;  // (.., z, y, x)
        const acc_t cx = grid.centre(0, coor[coor_columns - 1]), cy = grid.centre(1, coor[coor_columns - 2]);
        const acc_t cz = extra.centre(coor[coor_columns - 3]);
        pfn.start(best.data(), count < max_points);
        for (int k = 0; k < count; ++k) {
          decorate_point<acc_t>(voxel + k * channels, static_cast<int>(channels), mean, cx, cy, extra, cz,
                                [&](int ch, acc_t value) { feature[ch] = value; });
          pfn.add(feature.data(), best.data());
        }
        for (int64_t f = 0; f < out_channels; ++f) o[r * out_channels + f] = static_cast<scalar_t>(best[f]);
      }
    });
  });
  return out;
}

}  // namespace

TORCH_LIBRARY_IMPL(livip3d, CPU, m) { m.impl("pillar_pfn", &pillar_pfn_cpu); }

}  // namespace livip3d
