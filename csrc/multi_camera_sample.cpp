// Schemas of multi_camera_sample and its backward, and the checks both backends share.
#include "multi_camera_sample.h"
#include "checks.h"

#include <torch/library.h>

#include <cmath>
#include <vector>

namespace livip3d {

namespace {
void check_floating_on(const at::Tensor& t, const char* name, const at::Tensor& first) {
  TORCH_CHECK_TYPE(at::isFloatingType(t.scalar_type()), name, " must have a floating-point dtype, got ",
                   dtype_name(t.scalar_type()));
  TORCH_CHECK_VALUE(t.device() == first.device(), name, " is on ", t.device(), " but mlvl_feats[0] is on ",
                    first.device(), "; all tensor arguments must be on one device");
}
}  // namespace

void check_multi_camera_inputs(at::TensorList mlvl_feats, const at::Tensor& reference_points,
                                const at::Tensor& lidar2img, at::ArrayRef<double> pc_range,
                                const at::Tensor& image_size, double eps) {
  TORCH_CHECK_VALUE(!mlvl_feats.empty(),
                    "mlvl_feats is empty; pass at least one feature level (B, Ncam, C, H_l, W_l)");
  const at::Tensor& first = mlvl_feats[0];
  for (size_t level = 0; level < mlvl_feats.size(); ++level) {
    const at::Tensor& feat = mlvl_feats[level];
    TORCH_CHECK_VALUE(feat.dim() == 5, "mlvl_feats[", level, "] must be 5-D (B, Ncam, C, H_l, W_l), got shape ",
                      feat.sizes());
    TORCH_CHECK_TYPE(at::isFloatingType(feat.scalar_type()), "mlvl_feats[", level,
                     "] must have a floating-point dtype, got ", dtype_name(feat.scalar_type()));
    TORCH_CHECK_TYPE(feat.scalar_type() == first.scalar_type(), "mlvl_feats[", level, "] has dtype ",
                     dtype_name(feat.scalar_type()), " but mlvl_feats[0] has ", dtype_name(first.scalar_type()),
                     "; all levels must share one dtype");
    TORCH_CHECK_VALUE(feat.device() == first.device(), "mlvl_feats[", level, "] is on ", feat.device(),
                      " but mlvl_feats[0] is on ", first.device(), "; all tensor arguments must be on one device");
    TORCH_CHECK_VALUE(feat.sizes().slice(0, 3) == first.sizes().slice(0, 3), "mlvl_feats[", level,
                      "] has (B, Ncam, C) = ", feat.sizes().slice(0, 3), " but mlvl_feats[0] has ",
                      first.sizes().slice(0, 3), "; levels may differ only in H_l and W_l");
    TORCH_CHECK_VALUE(feat.size(3) >= 1 && feat.size(4) >= 1, "mlvl_feats[", level,
                      "] has an empty spatial size (H_l, W_l) = ", feat.sizes().slice(3));
  }
  const int64_t batch = first.size(0), cams = first.size(1);
  check_floating_on(reference_points, "reference_points", first);
  check_floating_on(lidar2img, "lidar2img", first);
  TORCH_CHECK_VALUE(reference_points.dim() == 3 && reference_points.size(0) == batch && reference_points.size(2) == 3,
                    "reference_points must be (B, Nq, 3) with B = ", batch, ", got shape ", reference_points.sizes());
  TORCH_CHECK_VALUE(lidar2img.dim() == 4 && lidar2img.size(0) == batch && lidar2img.size(1) == cams &&
                        lidar2img.size(2) == 4 && lidar2img.size(3) == 4,
                    "lidar2img must be (B, Ncam, 4, 4) = (", batch, ", ", cams, ", 4, 4), got shape ",
                    lidar2img.sizes());
  TORCH_CHECK_VALUE(pc_range.size() == 6, "pc_range must have 6 values, got ", pc_range.size());
  for (double v : pc_range) {
    TORCH_CHECK_VALUE(std::isfinite(v), "pc_range must be 6 finite numbers (x_min, y_min, z_min, x_max, y_max, "
                      "z_max), got ", pc_range);
  }
  TORCH_CHECK_TYPE(image_size.scalar_type() != at::kBool && !at::isComplexType(image_size.scalar_type()),
                   "image_size must hold real numbers, got dtype ", dtype_name(image_size.scalar_type()));
  TORCH_CHECK_VALUE(image_size.device() == first.device(), "image_size is on ", image_size.device(),
                    " but mlvl_feats[0] is on ", first.device(), "; all tensor arguments must be on one device");
  TORCH_CHECK_VALUE(image_size.dim() == 3 && image_size.size(0) == batch && image_size.size(1) == cams &&
                        image_size.size(2) == 2,
                    "image_size must be a tensor (B, Ncam, 2) = (", batch, ", ", cams,
                    ", 2) of (H, W) per camera, got shape ", image_size.sizes());
  TORCH_CHECK_VALUE(std::isfinite(eps) && eps > 0, "eps must be a positive finite number, got ", eps);
}

camera::WeightMode check_multi_camera_sample(at::TensorList mlvl_feats, const at::Tensor& reference_points,
                                             const at::Tensor& lidar2img, const at::Tensor& logits,
                                             at::ArrayRef<double> pc_range, const at::Tensor& image_size,
                                             const std::string& weight_mode, double eps) {
  check_multi_camera_inputs(mlvl_feats, reference_points, lidar2img, pc_range, image_size, eps);
  const at::Tensor& first = mlvl_feats[0];
  const int64_t batch = first.size(0), cams = first.size(1), queries = reference_points.size(1);
  const int64_t levels = static_cast<int64_t>(mlvl_feats.size());
  check_floating_on(logits, "logits", first);
  TORCH_CHECK_VALUE(logits.dim() == 3 && logits.size(0) == batch && logits.size(1) == queries,
                    "logits must be (B, Nq, Ncam * L) = (", batch, ", ", queries, ", ", cams * levels,
                    "), got shape ", logits.sizes());
  TORCH_CHECK_VALUE(logits.size(2) == cams * levels, "logits' last dim must be Ncam * L = ", cams, " * ", levels,
                    " = ", cams * levels, " (camera-major, level-minor), got ", logits.size(2));
  TORCH_CHECK_VALUE(weight_mode == "softmax" || weight_mode == "sigmoid",
                    "weight_mode must be one of ('softmax', 'sigmoid'), got '", weight_mode, "'");
  return weight_mode == "softmax" ? camera::WeightMode::kSoftmax : camera::WeightMode::kSigmoid;
}

camera::WeightMode check_multi_camera_sample_backward(const at::Tensor& grad_out, at::TensorList mlvl_feats,
                                                      const at::Tensor& reference_points,
                                                      const at::Tensor& lidar2img, const at::Tensor& logits,
                                                      at::ArrayRef<double> pc_range, const at::Tensor& image_size,
                                                      const std::string& weight_mode, double eps) {
  const camera::WeightMode mode = check_multi_camera_sample(mlvl_feats, reference_points, lidar2img, logits,
                                                            pc_range, image_size, weight_mode, eps);
  const at::Tensor& first = mlvl_feats[0];
  TORCH_CHECK_TYPE(grad_out.scalar_type() == first.scalar_type(), "grad_out is ", dtype_name(grad_out.scalar_type()),
                   " but mlvl_feats[0] is ", dtype_name(first.scalar_type()));
  TORCH_CHECK_VALUE(grad_out.device() == first.device(), "grad_out is on ", grad_out.device(),
                    " but mlvl_feats[0] is on ", first.device());
  TORCH_CHECK_VALUE(grad_out.dim() == 3 && grad_out.size(0) == first.size(0) &&
                        grad_out.size(1) == reference_points.size(1) && grad_out.size(2) == first.size(2),
                    "grad_out must be (B, Nq, C) = (", first.size(0), ", ", reference_points.size(1), ", ",
                    first.size(2), "), got shape ", grad_out.sizes());
  return mode;
}

void check_multi_camera_gather_backward(const at::Tensor& grad_sampled, at::TensorList mlvl_feats,
                                        const at::Tensor& reference_points, const at::Tensor& lidar2img,
                                        at::ArrayRef<double> pc_range, const at::Tensor& image_size, double eps) {
  check_multi_camera_inputs(mlvl_feats, reference_points, lidar2img, pc_range, image_size, eps);
  const at::Tensor& first = mlvl_feats[0];
  TORCH_CHECK_TYPE(grad_sampled.scalar_type() == first.scalar_type(), "grad_sampled is ",
                   dtype_name(grad_sampled.scalar_type()), " but mlvl_feats[0] is ", dtype_name(first.scalar_type()));
  TORCH_CHECK_VALUE(grad_sampled.device() == first.device(), "grad_sampled is on ", grad_sampled.device(),
                    " but mlvl_feats[0] is on ", first.device());
  const std::vector<int64_t> expected = {first.size(0), reference_points.size(1), first.size(1),
                                         static_cast<int64_t>(mlvl_feats.size()), first.size(2)};
  TORCH_CHECK_VALUE(grad_sampled.sizes() == at::IntArrayRef(expected), "grad_sampled must be (B, Nq, Ncam, L, C) = ",
                    at::IntArrayRef(expected), ", got shape ", grad_sampled.sizes());
}

at::ScalarType multi_camera_compute_dtype(at::TensorList mlvl_feats, const at::Tensor& reference_points,
                                          const at::Tensor& lidar2img, const at::Tensor& logits) {
  const bool any_double = mlvl_feats[0].scalar_type() == at::kDouble || reference_points.scalar_type() == at::kDouble ||
                          lidar2img.scalar_type() == at::kDouble ||
                          (logits.defined() && logits.scalar_type() == at::kDouble);
  return any_double ? at::kDouble : at::kFloat;
}

TORCH_LIBRARY_FRAGMENT(livip3d, m) {
  m.def(
      "multi_camera_sample(Tensor[] mlvl_feats, Tensor reference_points, Tensor lidar2img, Tensor logits, "
      "float[] pc_range, Tensor image_size, str weight_mode, float eps) -> (Tensor out, Tensor mask)");
  m.def(
      "_multi_camera_sample_backward(Tensor grad_out, Tensor[] mlvl_feats, Tensor reference_points, "
      "Tensor lidar2img, Tensor logits, float[] pc_range, Tensor image_size, str weight_mode, float eps) "
      "-> (Tensor[] grad_feats, Tensor grad_reference_points, Tensor grad_logits)");
  m.def(
      "multi_camera_gather(Tensor[] mlvl_feats, Tensor reference_points, Tensor lidar2img, float[] pc_range, "
      "Tensor image_size, float eps) -> (Tensor sampled, Tensor mask)");
  m.def(
      "_multi_camera_gather_backward(Tensor grad_sampled, Tensor[] mlvl_feats, Tensor reference_points, "
      "Tensor lidar2img, float[] pc_range, Tensor image_size, float eps) "
      "-> (Tensor[] grad_feats, Tensor grad_reference_points)");
}

}  // namespace livip3d
