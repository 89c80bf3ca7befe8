// Autograd of dynamic_voxelize (docs/design.md §3.1): none; its coors are integer cell indices.
#include "autograd.h"

namespace livip3d::autograd {

TORCH_LIBRARY_IMPL(livip3d, Autograd, m) {
  m.impl("dynamic_voxelize",
         not_differentiable("dynamic_voxelize", "its coors are integer cell indices; voxelize detached points"));
}

}  // namespace livip3d::autograd
