// Small helpers of the shared argument checks: dtype names as Python spells them, and size
// products checked for overflow (so that a huge argument is an error naming it, never a wrapped
// size).
#pragma once

#include <c10/core/ScalarType.h>
#include <c10/util/Exception.h>
#include <c10/util/safe_numerics.h>

#include <initializer_list>
#include <limits>
#include <string>

namespace livip3d {

// "torch.float32", "torch.int64", ...: the name a Python user types.
inline std::string dtype_name(at::ScalarType type) {
  return "torch." + std::string(c10::getDtypeNames(type).first);
}

// The product of non-negative `factors`, or a ValueError when it exceeds `limit` (or int64):
// "<what> = a x b x c exceeds <limit_text>".
inline int64_t checked_product(std::initializer_list<int64_t> factors, const char* what, int64_t limit,
                               const char* limit_text) {
  uint64_t product = 1;
  bool overflow = false;
  for (const int64_t f : factors) {
    TORCH_CHECK_VALUE(f >= 0, what, ": negative size ", f);
    overflow |= c10::mul_overflows(product, static_cast<uint64_t>(f), &product);
  }
  if (overflow || product > static_cast<uint64_t>(limit)) {
    std::string text;
    for (const int64_t f : factors) text += (text.empty() ? "" : " x ") + std::to_string(f);
    TORCH_CHECK_VALUE(false, what, " = ", text, " exceeds ", limit_text, " (", limit, ")");
  }
  return static_cast<int64_t>(product);
}

constexpr int64_t kInt64Max = std::numeric_limits<int64_t>::max();
constexpr int64_t kInt32Max = std::numeric_limits<int32_t>::max();

}  // namespace livip3d
