// What the CPU bev_deformable_attention kernels share with the host code that calls them, whatever
// the instruction set they are compiled for: the sizes, the packed MLP weights, the work plan of the
// forward and the arguments of the backward, and the two entry points of each build (defined in
// forward.h and backward.h, instantiated in bev_deformable_attention_portable.cpp and
// bev_deformable_attention_avx2.cpp).
#pragma once

#include <ATen/core/Tensor.h>

#include <algorithm>
#include <cstdint>
#include <cstdlib>
#include <vector>

#include "../../bev_map.h"
#include "../runtime.h"

// The AVX2 + FMA build exists on x86-64 with GCC (its target pragmas); elsewhere only the portable
// one.
#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__)
#define LIVIP3D_BEV_X86 1
#else
#define LIVIP3D_BEV_X86 0
#endif

namespace livip3d {
namespace bev_cpu {

template <typename acc_t>
struct Sizes {
  int64_t batch, channels, height, width, num_query, num_heads, head_dim, num_points, hidden;
  MapStrides map;  // of value and of its gradient
  acc_t offset_scale, temperature, per_axis_x, per_axis_y;
};

template <typename acc_t>
inline Sizes<acc_t> sizes_of(const at::Tensor& value, const at::Tensor& offsets, const at::Tensor& w1, int64_t num_heads,
                      double offset_scale, double temperature) {
  Sizes<acc_t> s;
  s.batch = value.size(0);
  s.channels = value.size(1);
  s.height = value.size(2);
  s.width = value.size(3);
  s.num_query = offsets.size(1);
  s.num_heads = num_heads;
  s.head_dim = s.channels / num_heads;
  s.num_points = offsets.size(3);
  s.hidden = w1.size(0);
  s.map = map_strides(value);
  s.offset_scale = static_cast<acc_t>(offset_scale);
  s.temperature = static_cast<acc_t>(temperature);
  s.per_axis_x = static_cast<acc_t>(2.0 / static_cast<double>(s.width));
  s.per_axis_y = static_cast<acc_t>(2.0 / static_cast<double>(s.height));
  return s;
}

// The MLP parameters in opmath, packed for the kernels: the hidden units padded to hp and the head's
// channels to dp (multiples of 64 bytes), the padding zero. ws_t / wq_t (D x hp): w1's sample and
// query columns transposed (a row per channel, contiguous over hidden units); wx, wy (hp): its two
// delta columns; ws / wq (hp x dp): the sample and query columns as rows (contiguous over channels);
// live (hp): 1 for a real hidden unit, 0 for the padding, whose pre-activation is 0 * x and so NaN
// where a sample or the query is infinite: the kernels mask its ReLU (and ReLU gradient) with live.
template <typename acc_t>
struct MlpPacked {
  int64_t hidden, head_dim, hp, dp;
  std::vector<acc_t> ws_t, wq_t, wx, wy, b1, w2, ws, wq, live;
  acc_t b2;
  MlpPacked(const at::Tensor& w1_in, const at::Tensor& b1_in, const at::Tensor& w2_in, const at::Tensor& b2_in,
            int64_t d_n) {
    const auto t = c10::CppTypeToScalarType<acc_t>::value;
    const at::Tensor w1c = w1_in.to(t).contiguous(), b1c = b1_in.to(t).contiguous(), w2c = w2_in.to(t).contiguous(),
                     b2c = b2_in.to(t).contiguous();
    const acc_t* pw1 = w1c.const_data_ptr<acc_t>();
    const acc_t* pb1 = b1c.const_data_ptr<acc_t>();
    const acc_t* pw2 = w2c.const_data_ptr<acc_t>();
    constexpr int64_t kPad = 64 / static_cast<int64_t>(sizeof(acc_t));
    hidden = w1c.size(0);
    head_dim = d_n;
    hp = (hidden + kPad - 1) / kPad * kPad;
    dp = (d_n + kPad - 1) / kPad * kPad;
    const int64_t width1 = 2 * d_n + 2;
    ws_t.assign(d_n * hp, acc_t(0));
    wq_t.assign(d_n * hp, acc_t(0));
    wx.assign(hp, acc_t(0));
    wy.assign(hp, acc_t(0));
    b1.assign(hp, acc_t(0));
    w2.assign(hp, acc_t(0));
    ws.assign(hp * dp, acc_t(0));
    wq.assign(hp * dp, acc_t(0));
    live.assign(hp, acc_t(0));
    for (int64_t j = 0; j < hidden; ++j) {
      const acc_t* r = pw1 + j * width1;
      for (int64_t d = 0; d < d_n; ++d) {
        ws_t[d * hp + j] = r[d];
        wq_t[d * hp + j] = r[d_n + d];
        ws[j * dp + d] = r[d];
        wq[j * dp + d] = r[d_n + d];
      }
      wx[j] = r[2 * d_n];
      wy[j] = r[2 * d_n + 1];
      b1[j] = pb1[j];
      w2[j] = pw2[j];
      live[j] = acc_t(1);
    }
    b2 = b2c.const_data_ptr<acc_t>()[0];
  }
};

// Everything the backward of one head task (b, h) needs.
template <typename scalar_t, typename acc_t>
struct BackwardArgs {
  const Sizes<acc_t>* s;
  const MlpPacked<acc_t>* m;
  const scalar_t *pv, *pr, *po, *pq, *pgc, *pgx;
  acc_t *pgv, *pgref, *pgoff, *pgq, *pgmlp;
  int64_t mlp_size;
};

// How the forward's work is cut into the chunks the threads claim (forward_chunks).
struct ForwardPlan {
  bool planar;  // value channel-major: chunks (b, h, queries) for forward_planar; else tasks (b, q, h)
  int64_t chunks, chunk_tasks, planar_queries, query_chunks, max_tasks, ahead;
};

// How many tasks ahead the value lines are prefetched: LIVIP3D_BEV_AHEAD in the environment, else
// fallback (the backward: 2; the forward, whose prefetches are spread over the MLP (LinePrefetch):
// 4; the values that measured best on a 2-core x86-64 VM, benchmarks/RESULTS.md).
inline int64_t bev_ahead(int64_t fallback = 2) {
  static const char* env = std::getenv("LIVIP3D_BEV_AHEAD");
  return env != nullptr ? std::max(0, std::atoi(env)) : fallback;
}

// The entry points of one build: forward_chunks runs one thread's share of the forward (the chunks
// of plan it claims from chunks), backward_range the head tasks begin .. end - 1 of the backward.
#define LIVIP3D_BEV_ENTRY_POINTS(isa)                                                                        \
  namespace isa {                                                                                            \
  template <typename scalar_t, typename acc_t>                                                               \
  void forward_chunks(const Sizes<acc_t>& s, const MlpPacked<acc_t>& m, const scalar_t* pv, const scalar_t* pr, \
                      const scalar_t* po, const scalar_t* pq, scalar_t* out_centre, scalar_t* out_context,   \
                      const ForwardPlan& plan, cpu::TaskQueue& chunks);                                      \
  template <typename scalar_t, typename acc_t>                                                               \
  void backward_range(const BackwardArgs<scalar_t, acc_t>& a, int64_t begin, int64_t end);                  \
  }

LIVIP3D_BEV_ENTRY_POINTS(portable)
#if LIVIP3D_BEV_X86
LIVIP3D_BEV_ENTRY_POINTS(avx2)
#endif
#undef LIVIP3D_BEV_ENTRY_POINTS

// Explicit instantiations of both entry points for the dtypes the op dispatches (float, double,
// half and bfloat16 computed in float), in the translation unit of a build.
#define LIVIP3D_BEV_INSTANTIATE_ONE(scalar_t, acc_t)                                                         \
  template void forward_chunks<scalar_t, acc_t>(const Sizes<acc_t>&, const MlpPacked<acc_t>&, const scalar_t*, \
                                                const scalar_t*, const scalar_t*, const scalar_t*, scalar_t*,   \
                                                scalar_t*, const ForwardPlan&, cpu::TaskQueue&);               \
  template void backward_range<scalar_t, acc_t>(const BackwardArgs<scalar_t, acc_t>&, int64_t, int64_t);
#define LIVIP3D_BEV_INSTANTIATE                     \
  LIVIP3D_BEV_INSTANTIATE_ONE(float, float)         \
  LIVIP3D_BEV_INSTANTIATE_ONE(double, double)       \
  LIVIP3D_BEV_INSTANTIATE_ONE(c10::Half, float)     \
  LIVIP3D_BEV_INSTANTIATE_ONE(c10::BFloat16, float)

}  // namespace bev_cpu
}  // namespace livip3d
