// Autograd of multi_camera_sample (docs/design.md §7): gradients to every feature level,
// reference_points and logits (lidar2img and image_size are constants); the backward op has no
// double backward.
#include "autograd.h"

#include <string>
#include <vector>

namespace livip3d::autograd {

// Named, not anonymous: the build compiles the autograd files as one unity file.
namespace multi_camera_sample_impl {

using Outputs = std::tuple<at::Tensor, at::Tensor>;
using Grads = std::tuple<std::vector<at::Tensor>, at::Tensor, at::Tensor>;

class MultiCameraSample : public torch::autograd::Function<MultiCameraSample> {
 public:
  static variable_list forward(AutogradContext* ctx, at::TensorList feats, const at::Tensor& reference_points,
                               const at::Tensor& lidar2img, const at::Tensor& logits, std::vector<double> pc_range,
                               const at::Tensor& image_size, std::string weight_mode, double eps) {
    static auto op = typed_op<Outputs(at::TensorList, const at::Tensor&, const at::Tensor&, const at::Tensor&,
                                      at::ArrayRef<double>, const at::Tensor&, c10::string_view, double)>(
        "multi_camera_sample");
    at::AutoDispatchBelowADInplaceOrView below;
    auto [out, mask] = op.call(feats, reference_points, lidar2img, logits, pc_range, image_size, weight_mode, eps);
    variable_list saved(feats.begin(), feats.end());
    saved.insert(saved.end(), {reference_points, lidar2img, logits, image_size});
    ctx->save_for_backward(saved);
    ctx->saved_data["levels"] = static_cast<int64_t>(feats.size());
    ctx->saved_data["pc_range"] = c10::IValue(pc_range);
    ctx->saved_data["weight_mode"] = weight_mode;
    ctx->saved_data["eps"] = eps;
    ctx->mark_non_differentiable({mask});
    return {out, mask};
  }

  static variable_list backward(AutogradContext* ctx, variable_list grads) {
    static auto op = typed_op<Grads(const at::Tensor&, at::TensorList, const at::Tensor&, const at::Tensor&,
                                    const at::Tensor&, at::ArrayRef<double>, const at::Tensor&, c10::string_view,
                                    double)>("_multi_camera_sample_backward");
    const variable_list saved = ctx->get_saved_variables();
    const int64_t levels = ctx->saved_data["levels"].toInt();
    const std::vector<at::Tensor> feats(saved.begin(), saved.begin() + levels);
    const at::Tensor &reference_points = saved[levels], &lidar2img = saved[levels + 1], &logits = saved[levels + 2],
                     &image_size = saved[levels + 3];
    const std::vector<double> pc_range = ctx->saved_data["pc_range"].toDoubleVector();
    const std::string weight_mode = ctx->saved_data["weight_mode"].toStringRef();
    const double eps = ctx->saved_data["eps"].toDouble();
    const at::Tensor& grad_out = grads[0];
    Grads g;
    if (!grad_out.defined()) {  // only the mask was used: every gradient is zero
      std::vector<at::Tensor> zero_feats;
      for (const at::Tensor& f : feats) zero_feats.push_back(at::zeros_like(f));
      g = {zero_feats, at::zeros_like(reference_points), at::zeros_like(logits)};
    } else {
      g = call_in_backward([&] {
        return op.call(grad_out, feats, reference_points, lidar2img, logits, pc_range, image_size, weight_mode, eps);
      });
    }
    auto& [grad_feats, grad_ref, grad_logits] = g;
    variable_list result(grad_feats.begin(), grad_feats.end());
    // reference_points, lidar2img (constant), logits, then pc_range, image_size, weight_mode, eps.
    result.insert(result.end(), {grad_ref, at::Tensor(), grad_logits, at::Tensor(), at::Tensor(), at::Tensor(),
                                 at::Tensor()});
    return result;
  }
};

Outputs multi_camera_sample_autograd(at::TensorList feats, const at::Tensor& reference_points,
                                     const at::Tensor& lidar2img, const at::Tensor& logits,
                                     at::ArrayRef<double> pc_range, const at::Tensor& image_size,
                                     c10::string_view weight_mode, double eps) {
  const variable_list out = MultiCameraSample::apply(feats, reference_points, lidar2img, logits, pc_range.vec(),
                                                     image_size, std::string(weight_mode), eps);
  return {out[0], out[1]};
}

}  // namespace multi_camera_sample_impl

TORCH_LIBRARY_IMPL(livip3d, Autograd, m) {
  m.impl("multi_camera_sample", &multi_camera_sample_impl::multi_camera_sample_autograd);
  m.impl("_multi_camera_sample_backward", no_double_backward("multi_camera_sample"));
}

}  // namespace livip3d::autograd
