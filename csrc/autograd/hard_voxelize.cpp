// Autograd of hard_voxelize and hard_voxelize_static (docs/design.md §3): none; voxels are data
// (copies of points), not functions to train.
#include "autograd.h"

namespace livip3d::autograd {

TORCH_LIBRARY_IMPL(livip3d, Autograd, m) {
  const char* hint = "voxelize detached points (points.detach())";
  m.impl("hard_voxelize", not_differentiable("hard_voxelize", hint));
  m.impl("hard_voxelize_static", not_differentiable("hard_voxelize_static", hint));
}

}  // namespace livip3d::autograd
