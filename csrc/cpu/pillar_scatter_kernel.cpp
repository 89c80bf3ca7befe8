// pillar_scatter on the CPU: a sequential pass picks each cell's row (the last one wins, as on
// the GPU), then the canvas is written plane by plane; the backward gathers plane by plane
// (canvas_scatter.h).
#include <ATen/Dispatch.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/full.h>
#include <torch/library.h>

#include "../pillar_scatter.h"
#include "canvas_scatter.h"
#include "runtime.h"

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
  // The canvas (64 x 512 x 512 floats: 64 MiB) from pooled zero pages: at::zeros of fresh memory
  // costs a page fault per 4 KiB and a fill pass, most of the op's time (runtime.h).
  at::Tensor canvas = cpu::pooled_zero_tensor({batch_size, f, ny, nx}, features.options());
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
  const int32_t* rows = cell_rows.const_data_ptr<int32_t>();
  const int32_t* c = coors.const_data_ptr<int32_t>();
  std::vector<int64_t> winner_cell(num_pillars);  // the row's cell when the row owns it, else -1
  for (int64_t r = 0; r < num_pillars; ++r) {
    const int64_t cell = canvas_cell(c + r * columns, columns, batch_size, ny, nx);
    winner_cell[r] = cell >= 0 && rows[cell] == r ? cell : -1;
  }
  at::Tensor out = at::empty({num_pillars, f}, grad.options());
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, grad.scalar_type(), "pillar_scatter_backward_cpu", [&] {
    cpu::gather_rows(grad.const_data_ptr<scalar_t>(), winner_cell.data(), num_pillars, batch_size, f, plane,
                     out.mutable_data_ptr<scalar_t>());
  });
  return out;
}

}  // namespace

TORCH_LIBRARY_IMPL(livip3d, CPU, m) {
  m.impl("pillar_scatter", &pillar_scatter_cpu);
  m.impl("_pillar_scatter_backward", &pillar_scatter_backward_cpu);
}

}  // namespace livip3d
