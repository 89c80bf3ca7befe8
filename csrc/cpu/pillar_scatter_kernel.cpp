// pillar_scatter on the CPU: a sequential pass picks each cell's row (the last one wins, as on
// the GPU), then the canvas is written plane by plane.
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <ATen/ops/full.h>
#include <ATen/ops/zeros.h>
#include <torch/library.h>

#include "../pillar_scatter.h"
#include "canvas_scatter.h"

namespace livip3d {
namespace {

std::tuple<at::Tensor, at::Tensor> pillar_scatter_cpu(const at::Tensor& features_in, const at::Tensor& coors_in,
                                                      int64_t ny, int64_t nx, int64_t batch_size) {
  check_pillar_scatter(features_in, coors_in, ny, nx, batch_size);
  const at::Tensor features = features_in.contiguous();
  const at::Tensor coors = coors_in.contiguous();
  const int64_t m = features.size(0), f = features.size(1);
  const int columns = static_cast<int>(coors.size(1));
  at::Tensor cell_rows = at::full({batch_size, ny, nx}, -1, coors.options());
  at::Tensor canvas = at::zeros({batch_size, f, ny, nx}, features.options());
  int32_t* rows = cell_rows.mutable_data_ptr<int32_t>();
  const int32_t* c = coors.const_data_ptr<int32_t>();
  for (int64_t r = 0; r < m; ++r) {
    const int64_t cell = canvas_cell(c + r * columns, columns, batch_size, ny, nx);
    if (cell >= 0) rows[cell] = static_cast<int32_t>(r);
  }
  std::vector<int64_t> winner_cell(m);  // the row's cell when the row owns it, else -1
  for (int64_t r = 0; r < m; ++r) {
    const int64_t cell = canvas_cell(c + r * columns, columns, batch_size, ny, nx);
    winner_cell[r] = cell >= 0 && rows[cell] == r ? cell : -1;
  }
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, features.scalar_type(), "pillar_scatter_cpu", [&] {
    cpu::scatter_rows(features.const_data_ptr<scalar_t>(), winner_cell.data(), m, batch_size, f, ny * nx,
                      canvas.mutable_data_ptr<scalar_t>());
  });
  return {canvas, cell_rows};
}

at::Tensor pillar_scatter_backward_cpu(const at::Tensor& grad_in, const at::Tensor& coors_in,
                                       const at::Tensor& cell_rows_in, int64_t num_pillars) {
  check_pillar_scatter_backward(grad_in, coors_in, cell_rows_in, num_pillars);
  const at::Tensor grad = grad_in.contiguous();
  const at::Tensor coors = coors_in.contiguous();
  const at::Tensor cell_rows = cell_rows_in.contiguous();
  const int64_t batch_size = grad.size(0), f = grad.size(1), ny = grad.size(2), nx = grad.size(3);
  const int64_t plane = ny * nx;
  const int columns = static_cast<int>(coors.size(1));
  at::Tensor out = at::zeros({num_pillars, f}, grad.options());
  const int32_t* rows = cell_rows.const_data_ptr<int32_t>();
  const int32_t* c = coors.const_data_ptr<int32_t>();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, grad.scalar_type(), "pillar_scatter_backward_cpu", [&] {
    const scalar_t* g = grad.const_data_ptr<scalar_t>();
    scalar_t* o = out.mutable_data_ptr<scalar_t>();
    at::parallel_for(0, num_pillars, 1024, [&](int64_t begin, int64_t end) {
      for (int64_t r = begin; r < end; ++r) {
        const int64_t cell = canvas_cell(c + r * columns, columns, batch_size, ny, nx);
        if (cell < 0 || rows[cell] != r) continue;
        const scalar_t* in = g + (cell / plane) * f * plane + cell % plane;
        for (int64_t k = 0; k < f; ++k) o[r * f + k] = in[k * plane];
      }
    });
  });
  return out;
}

}  // namespace

TORCH_LIBRARY_IMPL(livip3d, CPU, m) {
  m.impl("pillar_scatter", &pillar_scatter_cpu);
  m.impl("_pillar_scatter_backward", &pillar_scatter_backward_cpu);
}

}  // namespace livip3d
