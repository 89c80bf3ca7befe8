// Autograd of pillar_pfn (docs/design.md §6.1): none; training goes through the unfused layers.
#include "autograd.h"

namespace livip3d::autograd {

TORCH_LIBRARY_IMPL(livip3d, Autograd, m) {
  m.impl("pillar_pfn", not_differentiable("pillar_pfn", "train with the unfused layers (pillar_features, then "
                                                        "the PFN's Linear, BatchNorm, ReLU and max)"));
}

}  // namespace livip3d::autograd
