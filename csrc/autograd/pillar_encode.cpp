// Autograd of pillar_encode (docs/design.md §6): none; training goes through the unfused path.
#include "autograd.h"

namespace livip3d::autograd {

TORCH_LIBRARY_IMPL(livip3d, Autograd, m) {
  m.impl("pillar_encode", not_differentiable("pillar_encode", "train with livip3d.models.PillarEncoder, whose "
                                                              "training path is differentiable"));
}

}  // namespace livip3d::autograd
