// multi_camera_sample: multi-camera projection with masked bilinear sampling (docs/design.md §7), and
// multi_camera_gather: the same projection and samples, unweighted, per camera and level.
// Shared checks both backends use; the math lives in common/camera_math.h.
#pragma once

#include <ATen/core/Tensor.h>

#include <string>

#include "common/camera_math.h"

namespace livip3d {

// Checks the arguments both ops share (levels sharing B, Ncam, C, dtype and device;
// reference_points (B, Nq, 3); lidar2img (B, Ncam, 4, 4); pc_range of 6 finite numbers;
// image_size (B, Ncam, 2); eps), each error naming the argument at fault. multi_camera_gather's
// forward checks are exactly these.
void check_multi_camera_inputs(at::TensorList mlvl_feats, const at::Tensor& reference_points,
                               const at::Tensor& lidar2img, at::ArrayRef<double> pc_range,
                               const at::Tensor& image_size, double eps);

// Checks the forward arguments (levels sharing B, Ncam, C, dtype and device; reference_points
// (B, Nq, 3); lidar2img (B, Ncam, 4, 4); logits (B, Nq, Ncam * L); pc_range of 6 finite numbers;
// image_size (B, Ncam, 2); weight_mode; eps), each error naming the argument at fault.
// Returns the weight mode.
camera::WeightMode check_multi_camera_sample(at::TensorList mlvl_feats, const at::Tensor& reference_points,
                                             const at::Tensor& lidar2img, const at::Tensor& logits,
                                             at::ArrayRef<double> pc_range, const at::Tensor& image_size,
                                             const std::string& weight_mode, double eps);

// The forward checks plus grad_out of shape (B, Nq, C) with the dtype and device of the levels.
camera::WeightMode check_multi_camera_sample_backward(const at::Tensor& grad_out, at::TensorList mlvl_feats,
                                                      const at::Tensor& reference_points,
                                                      const at::Tensor& lidar2img, const at::Tensor& logits,
                                                      at::ArrayRef<double> pc_range, const at::Tensor& image_size,
                                                      const std::string& weight_mode, double eps);

// The shared checks plus grad_sampled of shape (B, Nq, Ncam, L, C) in the levels' dtype and device.
void check_multi_camera_gather_backward(const at::Tensor& grad_sampled, at::TensorList mlvl_feats,
                                        const at::Tensor& reference_points, const at::Tensor& lidar2img,
                                        at::ArrayRef<double> pc_range, const at::Tensor& image_size, double eps);

// The computation dtype of the reference: float64 if any of the levels, reference_points,
// lidar2img or logits (undefined for multi_camera_gather) is float64, else float32 (half and
// bfloat16 compute in float32).
at::ScalarType multi_camera_compute_dtype(at::TensorList mlvl_feats, const at::Tensor& reference_points,
                                          const at::Tensor& lidar2img, const at::Tensor& logits);

}  // namespace livip3d
