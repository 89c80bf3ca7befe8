// pillar_encode on the CPU: the first-come assignment, then each voxel decorated point by point
// and reduced through the PFN, then the pillars scattered into the canvas plane by plane.
#include <torch/library.h>

#include "../pillar_encode.h"
#include "canvas_scatter.h"
#include "folded_pfn.h"
#include "runtime.h"
#include "voxel_assign.h"

namespace livip3d {
namespace {

at::Tensor pillar_encode_cpu(const at::Tensor& points_in, c10::SymIntArrayRef sample_sizes,
                             at::ArrayRef<double> voxel_size, at::ArrayRef<double> point_cloud_range,
                             int64_t max_points, int64_t max_voxels, const at::Tensor& weight_in,
                             const at::Tensor& bias_in, bool with_center_z, bool with_distance) {
  const auto problem = check_pillar_encode(points_in, sample_sizes, voxel_size, point_cloud_range,
                                           max_points, max_voxels, weight_in, bias_in, with_center_z,
                                           with_distance);
  const at::Tensor points = points_in.contiguous();
  const at::Tensor weight = weight_in.contiguous();
  const at::Tensor bias = bias_in.contiguous();
  const auto a = cpu::assign_voxels(points, problem);
  const int64_t channels = points.size(1), out_channels = weight.size(0);
  const int64_t width = decorated_width(channels, with_center_z, with_distance);
  const int64_t nx = problem.grid.dims[0], ny = problem.grid.dims[1], plane = nx * ny;
  // From pooled zero pages, as pillar_scatter's canvas (runtime.h): no page fault per 4 KiB.
  at::Tensor canvas = cpu::pooled_zero_tensor({problem.num_samples(), out_channels, ny, nx}, points.options());
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, points.scalar_type(), "pillar_encode_cpu", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    const auto grid = problem.grid.as<acc_t>();
    const auto extra = make_decorations<acc_t>(problem.grid, with_center_z, with_distance);
    const acc_t cz = extra.centre(0);  // a pillar grid: every voxel is in z cell 0
    const cpu::FoldedPfn<acc_t> pfn(weight.const_data_ptr<scalar_t>(), bias.const_data_ptr<scalar_t>(), out_channels,
                                    width);
    const scalar_t* p = points.const_data_ptr<scalar_t>();
    std::vector<scalar_t> pillars(a.num_rows * out_channels);
    at::parallel_for(0, a.num_rows, 64, [&](int64_t begin, int64_t end) {
      std::vector<acc_t> feature(width), best = pfn.make_best();
      for (int64_t r = begin; r < end; ++r) {
        const int count = a.row_count[r];
        const int32_t* slots = a.slot_point.data() + r * max_points;
        auto slot = [&](int k) { return p + static_cast<int64_t>(slots[k]) * channels; };
        acc_t mean[3];
        voxel_mean<acc_t>(slot, count, mean);
        const int64_t cell = a.row_cell[r];  // one z cell: the cell is y * nx + x
        const acc_t cx = grid.centre(0, cell % nx), cy = grid.centre(1, cell / nx);
        pfn.start(best.data(), count < max_points);
        for (int k = 0; k < count; ++k) {
          decorate_point<acc_t>(slot(k), static_cast<int>(channels), mean, cx, cy, extra, cz,
                                [&](int ch, acc_t value) { feature[ch] = value; });
          pfn.add(feature.data(), best.data());
        }
        for (int64_t o = 0; o < out_channels; ++o) pillars[r * out_channels + o] = static_cast<scalar_t>(best[o]);
      }
    });
    std::vector<int64_t> cell(a.num_rows);
    for (int64_t r = 0; r < a.num_rows; ++r) cell[r] = a.row_sample[r] * plane + a.row_cell[r];
    cpu::scatter_rows(pillars.data(), cell.data(), a.num_rows, problem.num_samples(), out_channels, plane,
                      canvas.mutable_data_ptr<scalar_t>());
  });
  return canvas;
}

}  // namespace

TORCH_LIBRARY_IMPL(livip3d, CPU, m) { m.impl("pillar_encode", &pillar_encode_cpu); }

}  // namespace livip3d
