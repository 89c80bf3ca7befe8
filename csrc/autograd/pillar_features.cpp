// Autograd of pillar_features (docs/design.md §4): the gradient to voxels, in ATen ops (so it is
// itself differentiable under create_graph=True, and fake tensors trace it). The decoration is
// linear in the points but for the distance, whose gradient is taken as 0 at the origin, as
// torch.norm's. Padded slots (from num_points on) are constant zeros.
#include "autograd.h"

#include <vector>

namespace livip3d::autograd {

// Named, not anonymous: the build compiles the autograd files as one unity file.
namespace pillar_features_impl {

class PillarFeatures : public torch::autograd::Function<PillarFeatures> {
 public:
  static variable_list forward(AutogradContext* ctx, const at::Tensor& voxels, const at::Tensor& num_points,
                               const at::Tensor& coors, std::vector<double> voxel_size,
                               std::vector<double> point_cloud_range, bool with_center_z, bool with_distance) {
    static auto op = typed_op<at::Tensor(const at::Tensor&, const at::Tensor&, const at::Tensor&,
                                         at::ArrayRef<double>, at::ArrayRef<double>, bool, bool)>("pillar_features");
    at::Tensor out;
    {
      at::AutoDispatchBelowADInplaceOrView below;
      out = op.call(voxels, num_points, coors, voxel_size, point_cloud_range, with_center_z, with_distance);
    }
    // The distance column as a view of the output (taken with view tracking on): an in-place
    // change of the output before backward is then an error, not a wrong gradient.
    at::Tensor distance;
    if (with_distance) {
      at::AutoDispatchBelowAutograd below;
      distance = out.select(-1, -1);
    }
    ctx->save_for_backward({with_distance ? voxels : at::Tensor(), num_points, distance});
    ctx->saved_data["channels"] = voxels.sym_size(2);
    ctx->saved_data["with_center_z"] = with_center_z;
    ctx->saved_data["with_distance"] = with_distance;
    return {out};
  }

  static variable_list backward(AutogradContext* ctx, variable_list grads) {
    const variable_list saved = ctx->get_saved_variables();
    const at::Tensor &voxels = saved[0], &num_points = saved[1], &distance = saved[2];
    const c10::SymInt c = ctx->saved_data["channels"].toSymInt();
    const bool with_center_z = ctx->saved_data["with_center_z"].toBool();
    const bool with_distance = ctx->saved_data["with_distance"].toBool();
    const c10::Scalar zero(int64_t{0});
    at::Tensor grad = grads[0];
    const c10::SymInt max_points = grad.sym_size(1);
    // used[m, p]: slot p of voxel m holds a point (p < num_points[m], clamped to [0, P]).
    const at::Tensor slots = at::arange(c10::Scalar(max_points), grad.options().dtype(at::kLong));
    const at::Tensor used =
        slots.unsqueeze(0).lt(num_points.to(at::kLong).clamp(zero, c10::Scalar(max_points)).unsqueeze(1));
    const at::Tensor used3 = used.unsqueeze(2);
    grad = at::where(used3, grad, zero);  // padded slots are constant zeros
    // (M, 1) points per voxel; a voxel without points gets no gradient.
    const at::Tensor count =
        used.sum(at::IntArrayRef{1}, /*keepdim=*/true).to(grad.scalar_type()).clamp(c10::Scalar(int64_t{1}));
    // f_cluster = xyz - mean(xyz over the used slots); f_center = xy - centre; centre_z = z - centre.
    const at::Tensor g_cluster = grad.slice_symint(2, c, c + 3);
    const at::Tensor mean = g_cluster.sum(at::IntArrayRef{1}).div(count).unsqueeze(1);
    at::Tensor xyz = g_cluster.sub(at::where(used3, mean, zero));
    xyz = xyz.add(at::constant_pad_nd(grad.slice_symint(2, c + 3, c + 5), {0, 1}));
    c10::SymInt column = c + 5;
    if (with_center_z) {
      xyz = xyz.add(at::constant_pad_nd(grad.slice_symint(2, column, column + 1), {2, 0}));
      column = column + 1;
    }
    if (with_distance) {
      // d sqrt(x^2 + y^2 + z^2) / d xyz = xyz / distance; 0 at the origin (torch.norm's rule).
      const at::Tensor scale = grad.select_symint(2, column).div(distance).masked_fill(distance.eq(zero), zero);
      xyz = xyz.add(at::where(used3, voxels.slice(2, 0, 3).to(grad.scalar_type()).mul(scale.unsqueeze(2)), zero));
    }
    at::Tensor grad_voxels = grad.slice_symint(2, 0, c).clone();
    grad_voxels.slice(2, 0, 3).add_(xyz);
    return {grad_voxels, at::Tensor(), at::Tensor(), at::Tensor(), at::Tensor(), at::Tensor(), at::Tensor()};
  }
};

at::Tensor pillar_features_autograd(const at::Tensor& voxels, const at::Tensor& num_points, const at::Tensor& coors,
                                    at::ArrayRef<double> voxel_size, at::ArrayRef<double> point_cloud_range,
                                    bool with_center_z, bool with_distance) {
  return PillarFeatures::apply(voxels, num_points, coors, voxel_size.vec(), point_cloud_range.vec(), with_center_z,
                               with_distance)[0];
}

}  // namespace pillar_features_impl

TORCH_LIBRARY_IMPL(livip3d, Autograd, m) { m.impl("pillar_features", &pillar_features_impl::pillar_features_autograd); }

}  // namespace livip3d::autograd
