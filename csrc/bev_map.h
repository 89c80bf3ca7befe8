// The BEV map (B, E, H, W) as the bev_* kernels read it: through its strides.
#pragma once

#include <ATen/core/Tensor.h>

#include <cstdint>

namespace livip3d {

// Element strides of a (B, E, H, W) map; the kernels read value (and write its gradient) through
// them, so a channels-last map (each pixel's E channels contiguous: one head's D channels are one
// coalesced read) is used in place.
struct MapStrides {
  int64_t batch, channel, row, col;
};

// value as the kernels take it: itself when it is contiguous or channels-last contiguous, else a
// contiguous copy.
inline at::Tensor bev_map_layout(const at::Tensor& value) {
  if (value.is_contiguous() || value.is_contiguous(at::MemoryFormat::ChannelsLast)) return value;
  return value.contiguous();
}

inline MapStrides map_strides(const at::Tensor& map) {
  return {map.stride(0), map.stride(1), map.stride(2), map.stride(3)};
}

}  // namespace livip3d
