// The folded Pillar Feature Net layer on the CPU, shared by pillar_encode and pillar_pfn: per voxel,
// the max over its slots of ReLU(b + sum_f w_f * feature_f) for every output channel, with the
// padded-slot and NaN rules of common/pillar_math.h (pfn_start, pfn_padded_value, pfn_max).
#pragma once

#include <cstdint>
#include <cstring>
#include <vector>

#include "../common/pillar_math.h"

namespace livip3d {
namespace cpu {

// 16 output channels as 4 SIMD vectors (the gcc/clang vector extension): gcc does not vectorize
// the PFN's accumulation loop by itself.
template <typename acc_t>
class FoldedPfn {
 public:
  static constexpr int kVectors = 4;
  static constexpr int64_t kBlock = 16;

  // weight (out_channels, width) row-major and bias (out_channels,), in the inputs' dtype.
  template <typename scalar_t>
  FoldedPfn(const scalar_t* weight, const scalar_t* bias, int64_t out_channels, int64_t width)
      : out_channels_(out_channels),
        width_(width),
        padded_channels_((out_channels + kBlock - 1) / kBlock * kBlock),
        wt_(width * padded_channels_, acc_t(0)),
        b_(padded_channels_, acc_t(0)),
        padded_value_(padded_channels_, acc_t(0)) {
    // Weights transposed to (width, F), F padded to whole blocks: the inner loop then runs over a
    // block of output channels held in registers; each channel still sums its features in f
    // order, as pfn_channel does.
    for (int64_t o = 0; o < out_channels; ++o) {
      b_[o] = static_cast<acc_t>(bias[o]);
      for (int64_t f = 0; f < width; ++f) wt_[f * padded_channels_ + o] = static_cast<acc_t>(weight[o * width + f]);
      padded_value_[o] = pfn_padded_value<acc_t>(static_cast<int>(width),
                                                 [&](int f) { return weight[o * width + f]; }, b_[o]);
    }
  }

  // Room for one voxel's running max.
  std::vector<acc_t> make_best() const { return std::vector<acc_t>(padded_channels_); }

  // Starts a voxel's running max: ReLU of the padded-slot value when it has padded slots, else 0.
  void start(acc_t* best, bool padded) const {
    for (int64_t o = 0; o < padded_channels_; ++o) best[o] = pfn_start(padded_value_[o], padded);
  }

  // One decorated point (width features) into the running max.
  void add(const acc_t* feature, acc_t* best) const {
    for (int64_t o0 = 0; o0 < padded_channels_; o0 += kBlock) {
      Block y, best_block, w;
      std::memcpy(&y, b_.data() + o0, sizeof(y));
      for (int64_t f = 0; f < width_; ++f) {
        std::memcpy(&w, wt_.data() + f * padded_channels_ + o0, sizeof(w));
        const acc_t x = feature[f];
        for (int j = 0; j < kVectors; ++j) y.v[j] += w.v[j] * x;
      }
      std::memcpy(&best_block, best + o0, sizeof(best_block));
      // pfn_max, lane-wise: NaN wins (y != y), as torch.amax and torch.relu propagate it.
      for (int j = 0; j < kVectors; ++j) {
        best_block.v[j] = ((y.v[j] > best_block.v[j]) | (y.v[j] != y.v[j])) ? y.v[j] : best_block.v[j];
      }
      std::memcpy(best + o0, &best_block, sizeof(best_block));
    }
  }

  int64_t out_channels() const { return out_channels_; }

 private:
  struct Block {
    typedef acc_t Vec __attribute__((vector_size(4 * sizeof(acc_t))));
    Vec v[kVectors];
  };
  int64_t out_channels_, width_, padded_channels_;
  std::vector<acc_t> wt_, b_, padded_value_;
};

}  // namespace cpu
}  // namespace livip3d
