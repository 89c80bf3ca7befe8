// Autograd of pillar_scatter (docs/design.md §5): the backward op gathers the cells' winning
// rows; it is differentiable in turn (its adjoint is the scatter again), so double backward works.
#include "autograd.h"

namespace livip3d::autograd {

// Named, not anonymous: the build compiles the autograd files as one unity file.
namespace pillar_scatter_impl {

using Outputs = std::tuple<at::Tensor, at::Tensor>;

const auto& scatter_op() {
  static auto op = typed_op<Outputs(const at::Tensor&, const at::Tensor&, int64_t, int64_t, int64_t)>("pillar_scatter");
  return op;
}

const auto& gather_op() {
  static auto op = typed_op<at::Tensor(const at::Tensor&, const at::Tensor&, const at::Tensor&, int64_t)>(
      "_pillar_scatter_backward");
  return op;
}

class PillarScatter : public torch::autograd::Function<PillarScatter> {
 public:
  static variable_list forward(AutogradContext* ctx, const at::Tensor& features, const at::Tensor& coors, int64_t ny,
                               int64_t nx, int64_t batch_size) {
    at::AutoDispatchBelowADInplaceOrView below;
    auto [canvas, cell_rows] = scatter_op().call(features, coors, ny, nx, batch_size);
    ctx->save_for_backward({coors, cell_rows});
    ctx->saved_data["num_pillars"] = features.size(0);
    ctx->mark_non_differentiable({cell_rows});
    return {canvas, cell_rows};
  }

  static variable_list backward(AutogradContext* ctx, variable_list grads) {
    const variable_list saved = ctx->get_saved_variables();
    const int64_t num_pillars = ctx->saved_data["num_pillars"].toInt();
    // Differentiable again when a graph of this backward is recorded (_pillar_scatter_backward's
    // autograd below).
    at::Tensor grad = call_in_backward([&] { return gather_op().call(grads[0], saved[0], saved[1], num_pillars); });
    return {grad, at::Tensor(), at::Tensor(), at::Tensor(), at::Tensor()};
  }
};

// The backward op's own autograd: the backward is a gather of the cells' winners, its adjoint the
// scatter of those rows into a canvas.
class PillarScatterBackward : public torch::autograd::Function<PillarScatterBackward> {
 public:
  static variable_list forward(AutogradContext* ctx, const at::Tensor& grad_canvas, const at::Tensor& coors,
                               const at::Tensor& cell_rows, int64_t num_pillars) {
    at::AutoDispatchBelowADInplaceOrView below;
    at::Tensor grad_features = gather_op().call(grad_canvas, coors, cell_rows, num_pillars);
    ctx->save_for_backward({coors, cell_rows});
    return {grad_features};
  }

  static variable_list backward(AutogradContext* ctx, variable_list grads) {
    const variable_list saved = ctx->get_saved_variables();
    const at::Tensor &coors = saved[0], &cell_rows = saved[1];
    const int64_t batch_size = cell_rows.size(0), ny = cell_rows.size(1), nx = cell_rows.size(2);
    at::Tensor canvas =
        call_in_backward([&] { return std::get<0>(scatter_op().call(grads[0], coors, ny, nx, batch_size)); });
    return {canvas, at::Tensor(), at::Tensor(), at::Tensor()};
  }
};

Outputs pillar_scatter_autograd(const at::Tensor& features, const at::Tensor& coors, int64_t ny, int64_t nx,
                                int64_t batch_size) {
  const variable_list out = PillarScatter::apply(features, coors, ny, nx, batch_size);
  return {out[0], out[1]};
}

at::Tensor pillar_scatter_backward_autograd(const at::Tensor& grad_canvas, const at::Tensor& coors,
                                            const at::Tensor& cell_rows, int64_t num_pillars) {
  return PillarScatterBackward::apply(grad_canvas, coors, cell_rows, num_pillars)[0];
}

}  // namespace pillar_scatter_impl

TORCH_LIBRARY_IMPL(livip3d, Autograd, m) {
  m.impl("pillar_scatter", &pillar_scatter_impl::pillar_scatter_autograd);
  m.impl("_pillar_scatter_backward", &pillar_scatter_impl::pillar_scatter_backward_autograd);
}

}  // namespace livip3d::autograd
