// pillar_encode on the CPU: the first-come assignment, then each voxel decorated point by point
// and reduced through the PFN, written straight into its canvas cell.
#include <torch/library.h>

#include "../pillar_encode.h"
#include "voxel_assign.h"

namespace livip3d {
namespace {

at::Tensor pillar_encode_cpu(const at::Tensor& points_in, c10::SymIntArrayRef sample_sizes,
                             at::ArrayRef<double> voxel_size, at::ArrayRef<double> point_cloud_range,
                             int64_t max_points, int64_t max_voxels, const at::Tensor& weight_in,
                             const at::Tensor& bias_in) {
  const auto problem = check_pillar_encode(points_in, sample_sizes, voxel_size, point_cloud_range,
                                           max_points, max_voxels, weight_in, bias_in);
  const at::Tensor points = points_in.contiguous();
  const at::Tensor weight = weight_in.contiguous();
  const at::Tensor bias = bias_in.contiguous();
  const auto a = cpu::assign_voxels(points, problem);
  const int64_t channels = points.size(1), width = channels + 5, out_channels = weight.size(0);
  const int64_t nx = problem.grid.dims[0], ny = problem.grid.dims[1], plane = nx * ny;
  at::Tensor canvas = at::zeros({problem.num_samples(), out_channels, ny, nx}, points.options());
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, points.scalar_type(), "pillar_encode_cpu", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    const auto grid = problem.grid.as<acc_t>();
    // Weights transposed to (width, F): the inner loop then runs over output channels, which the
    // compiler vectorizes; each channel still sums its features in f order, as pfn_channel does.
    std::vector<acc_t> wt(width * out_channels), b(out_channels);
    const scalar_t* w = weight.const_data_ptr<scalar_t>();
    for (int64_t o = 0; o < out_channels; ++o) {
      b[o] = static_cast<acc_t>(bias.const_data_ptr<scalar_t>()[o]);
      for (int64_t f = 0; f < width; ++f) wt[f * out_channels + o] = static_cast<acc_t>(w[o * width + f]);
    }
    const scalar_t* p = points.const_data_ptr<scalar_t>();
    scalar_t* out = canvas.mutable_data_ptr<scalar_t>();
    at::parallel_for(0, a.num_rows, 64, [&](int64_t begin, int64_t end) {
      std::vector<acc_t> feature(width), y(out_channels), best(out_channels);
      for (int64_t r = begin; r < end; ++r) {
        const int count = a.row_count[r];
        const int32_t* slots = a.slot_point.data() + r * max_points;
        auto slot = [&](int k) { return p + static_cast<int64_t>(slots[k]) * channels; };
        acc_t mean[3];
        voxel_mean<acc_t>(slot, count, mean);
        const int64_t cell = a.row_cell[r];  // one z cell: the cell is y * nx + x
        const acc_t cx = grid.centre(0, cell % nx), cy = grid.centre(1, cell / nx);
        for (int64_t o = 0; o < out_channels; ++o) best[o] = pfn_start(b[o], count < max_points);
        for (int k = 0; k < count; ++k) {
          decorate_point<acc_t>(slot(k), static_cast<int>(channels), mean, cx, cy,
                                [&](int ch, acc_t value) { feature[ch] = value; });
          std::copy(b.begin(), b.end(), y.begin());
          for (int64_t f = 0; f < width; ++f) {
            const acc_t x = feature[f];
            const acc_t* wf = wt.data() + f * out_channels;
            for (int64_t o = 0; o < out_channels; ++o) y[o] += wf[o] * x;
          }
          for (int64_t o = 0; o < out_channels; ++o) best[o] = y[o] > best[o] ? y[o] : best[o];
        }
        scalar_t* dst = out + a.row_sample[r] * out_channels * plane + cell;
        for (int64_t o = 0; o < out_channels; ++o) dst[o * plane] = static_cast<scalar_t>(best[o]);
      }
    });
  });
  return canvas;
}

}  // namespace

TORCH_LIBRARY_IMPL(livip3d, CPU, m) { m.impl("pillar_encode", &pillar_encode_cpu); }

}  // namespace livip3d
