// Autograd of multi_camera_gather (docs/design.md §8): gradients to every feature level and to
// reference_points (lidar2img and image_size are constants); the backward op has no double
// backward.
#include "autograd.h"

#include <vector>

namespace livip3d::autograd {

// Named, not anonymous: the build compiles the autograd files as one unity file.
namespace multi_camera_gather_impl {

using Outputs = std::tuple<at::Tensor, at::Tensor>;
using Grads = std::tuple<std::vector<at::Tensor>, at::Tensor>;

class MultiCameraGather : public torch::autograd::Function<MultiCameraGather> {
 public:
  static variable_list forward(AutogradContext* ctx, at::TensorList feats, const at::Tensor& reference_points,
                               const at::Tensor& lidar2img, std::vector<double> pc_range,
                               const at::Tensor& image_size, double eps) {
    static auto op = typed_op<Outputs(at::TensorList, const at::Tensor&, const at::Tensor&, at::ArrayRef<double>,
                                      const at::Tensor&, double)>("multi_camera_gather");
    at::AutoDispatchBelowADInplaceOrView below;
    auto [sampled, mask] = op.call(feats, reference_points, lidar2img, pc_range, image_size, eps);
    variable_list saved(feats.begin(), feats.end());
    saved.insert(saved.end(), {reference_points, lidar2img, image_size});
    ctx->save_for_backward(saved);
    ctx->saved_data["levels"] = static_cast<int64_t>(feats.size());
    ctx->saved_data["pc_range"] = c10::IValue(pc_range);
    ctx->saved_data["eps"] = eps;
    ctx->mark_non_differentiable({mask});
    return {sampled, mask};
  }

  static variable_list backward(AutogradContext* ctx, variable_list grads) {
    static auto op = typed_op<Grads(const at::Tensor&, at::TensorList, const at::Tensor&, const at::Tensor&,
                                    at::ArrayRef<double>, const at::Tensor&, double)>("_multi_camera_gather_backward");
    const variable_list saved = ctx->get_saved_variables();
    const int64_t levels = ctx->saved_data["levels"].toInt();
    const std::vector<at::Tensor> feats(saved.begin(), saved.begin() + levels);
    const at::Tensor &reference_points = saved[levels], &lidar2img = saved[levels + 1], &image_size = saved[levels + 2];
    const std::vector<double> pc_range = ctx->saved_data["pc_range"].toDoubleVector();
    const double eps = ctx->saved_data["eps"].toDouble();
    auto [grad_feats, grad_ref] = call_in_backward(
        [&] { return op.call(grads[0], feats, reference_points, lidar2img, pc_range, image_size, eps); });
    variable_list result(grad_feats.begin(), grad_feats.end());
    // reference_points, lidar2img (constant), then pc_range, image_size, eps.
    result.insert(result.end(), {grad_ref, at::Tensor(), at::Tensor(), at::Tensor(), at::Tensor()});
    return result;
  }
};

Outputs multi_camera_gather_autograd(at::TensorList feats, const at::Tensor& reference_points,
                                     const at::Tensor& lidar2img, at::ArrayRef<double> pc_range,
                                     const at::Tensor& image_size, double eps) {
  const variable_list out =
      MultiCameraGather::apply(feats, reference_points, lidar2img, pc_range.vec(), image_size, eps);
  return {out[0], out[1]};
}

}  // namespace multi_camera_gather_impl

TORCH_LIBRARY_IMPL(livip3d, Autograd, m) {
  m.impl("multi_camera_gather", &multi_camera_gather_impl::multi_camera_gather_autograd);
  m.impl("_multi_camera_gather_backward", no_double_backward("multi_camera_gather"));
}

}  // namespace livip3d::autograd
