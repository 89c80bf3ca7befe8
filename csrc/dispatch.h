// Dtype dispatch shared by the CPU and CUDA kernels of ops whose computation dtype is not simply
// the opmath type of one input (multi_camera_sample: the features' dtype is read, the small inputs
// decide float or double computation).
#pragma once

#include <ATen/Dispatch.h>

#include <type_traits>

namespace livip3d {

// Calls fn.template operator()<scalar_t, acc_t>() for scalar_t the C++ type of data_dtype (any
// floating dtype) and acc_t double where compute is kDouble, else float (double data is always
// computed in double). The ops' argument checks refuse other dtypes before this runs.
template <typename Fn>
void dispatch_with_compute(at::ScalarType data_dtype, at::ScalarType compute, Fn&& fn) {
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, data_dtype, "dispatch_with_compute", [&] {
    if (compute == at::kDouble) {
      fn.template operator()<scalar_t, double>();
    } else if constexpr (!std::is_same_v<scalar_t, double>) {
      fn.template operator()<scalar_t, float>();
    }
  });
}

}  // namespace livip3d
