// pillar_encode on the CPU: the first-come assignment, then each voxel decorated point by point
// and reduced through the PFN, then the pillars scattered into the canvas plane by plane.
#include <torch/library.h>

#include <cstring>

#include "../pillar_encode.h"
#include "canvas_scatter.h"
#include "runtime.h"
#include "voxel_assign.h"

namespace livip3d {
namespace {

// 16 output channels as 4 SIMD vectors (the gcc/clang vector extension): gcc does not vectorize
// the PFN's accumulation loop by itself.
constexpr int kVectors = 4;
constexpr int64_t kBlock = 16;
template <typename T>
struct Block {
  typedef T Vec __attribute__((vector_size(4 * sizeof(T))));
  Vec v[kVectors];
};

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
    // Weights transposed to (width, F), F padded to whole blocks: the inner loop then runs over a
    // block of output channels held in registers; each channel still sums its features in f
    // order, as pfn_channel does.
    const int64_t padded_channels = (out_channels + kBlock - 1) / kBlock * kBlock;
    std::vector<acc_t> wt(width * padded_channels, acc_t(0)), b(padded_channels, acc_t(0));
    std::vector<acc_t> padded_value(padded_channels, acc_t(0));
    const scalar_t* w = weight.const_data_ptr<scalar_t>();
    for (int64_t o = 0; o < out_channels; ++o) {
      b[o] = static_cast<acc_t>(bias.const_data_ptr<scalar_t>()[o]);
      for (int64_t f = 0; f < width; ++f) wt[f * padded_channels + o] = static_cast<acc_t>(w[o * width + f]);
      padded_value[o] = pfn_padded_value<acc_t>(static_cast<int>(width), [&](int f) { return w[o * width + f]; }, b[o]);
    }
    const scalar_t* p = points.const_data_ptr<scalar_t>();
    std::vector<scalar_t> pillars(a.num_rows * out_channels);
    at::parallel_for(0, a.num_rows, 64, [&](int64_t begin, int64_t end) {
      std::vector<acc_t> feature(width), best(padded_channels);
      for (int64_t r = begin; r < end; ++r) {
        const int count = a.row_count[r];
        const int32_t* slots = a.slot_point.data() + r * max_points;
        auto slot = [&](int k) { return p + static_cast<int64_t>(slots[k]) * channels; };
        acc_t mean[3];
        voxel_mean<acc_t>(slot, count, mean);
        const int64_t cell = a.row_cell[r];  // one z cell: the cell is y * nx + x
        const acc_t cx = grid.centre(0, cell % nx), cy = grid.centre(1, cell / nx);
        for (int64_t o = 0; o < padded_channels; ++o) best[o] = pfn_start(padded_value[o], count < max_points);
        for (int k = 0; k < count; ++k) {
          decorate_point<acc_t>(slot(k), static_cast<int>(channels), mean, cx, cy, extra, cz,
                                [&](int ch, acc_t value) { feature[ch] = value; });
          for (int64_t o0 = 0; o0 < padded_channels; o0 += kBlock) {
            Block<acc_t> y, best_block, w;
            std::memcpy(&y, b.data() + o0, sizeof(y));
            for (int64_t f = 0; f < width; ++f) {
              std::memcpy(&w, wt.data() + f * padded_channels + o0, sizeof(w));
              const acc_t x = feature[f];
              for (int j = 0; j < kVectors; ++j) y.v[j] += w.v[j] * x;
            }
            std::memcpy(&best_block, best.data() + o0, sizeof(best_block));
            // pfn_max, lane-wise: NaN wins (y != y), as torch.amax and torch.relu propagate it.
            for (int j = 0; j < kVectors; ++j) {
              best_block.v[j] = ((y.v[j] > best_block.v[j]) | (y.v[j] != y.v[j])) ? y.v[j] : best_block.v[j];
            }
            std::memcpy(best.data() + o0, &best_block, sizeof(best_block));
          }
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
