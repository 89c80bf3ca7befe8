// The steps of one (b, q, h) task of the CPU bev_deformable_attention, shared by both forward
// layouts and the backward's recomputation: locating the centre and the P points, sampling a head's
// D channels, the MLP and the softmax, and writing the outputs. Compiled once per instruction set
// (isa.h).
#pragma once

#include <cstdint>
#include <type_traits>
#include <vector>

#include "../../common/bev_math.h"
#include "isa.h"
#include "mlp.h"
#include "plan.h"
#include "prefetch.h"
#include "simd.h"

namespace livip3d {
namespace bev_cpu {
namespace LIVIP3D_BEV_ISA {

// Per-thread scratch of one (b, q, h): everything the backward needs of the forward. samples is
// P x dp (the channel padding stays 0), pre is P x hp.
template <typename acc_t>
struct Scratch {
  std::vector<acc_t> query, base, samples, pre, weights, tx, ty, dx, dy, gux, guy;
  std::vector<bev::Bilinear<acc_t>> points;
  bev::Bilinear<acc_t> centre;
  acc_t cx, cy;
  Scratch(const Sizes<acc_t>& s, int64_t hp, int64_t dp)
      : query(dp), base(hp), samples(s.num_points * dp), pre(s.num_points * hp), weights(s.num_points),
        tx(s.num_points), ty(s.num_points), dx(s.num_points), dy(s.num_points), gux(s.num_points),
        guy(s.num_points), points(s.num_points) {}
};

// The D channels of one head at one bilinear sample: out[d] = sum over the valid neighbours k (in
// order) of weight[k] * value, the same arithmetic for every layout (vectorized where the channels
// are contiguous: channels-last).
template <typename scalar_t, typename acc_t>
inline void sample_head(const bev::Bilinear<acc_t>& bil, const scalar_t* vh, int64_t channel_stride, int64_t d_n,
                        acc_t* out) {
  int64_t d0 = 0;
  if constexpr (std::is_same_v<scalar_t, acc_t>) {
    using V = Vecs<acc_t>;
    if (channel_stride == 1) {
      typename V::Vec w[4];
      for (int k = 0; k < 4; ++k) w[k] = V::splat(bil.weight[k]);
      for (; d0 + V::kWidth <= d_n; d0 += V::kWidth) {
        typename V::Vec acc = {};
        for (int k = 0; k < 4; ++k) {
          if (bil.valid[k]) acc = V::madd(w[k], V::load(vh + bil.offset[k] + d0), acc);
        }
        V::store(out + d0, acc);
      }
    }
  }
  for (int64_t d = d0; d < d_n; ++d) {
    const scalar_t* plane = vh + d * channel_stride;
    acc_t acc = acc_t(0);
    for (int k = 0; k < 4; ++k) {
      if (bil.valid[k]) acc = madd1(bil.weight[k], static_cast<acc_t>(plane[bil.offset[k]]), acc);
    }
    out[d] = acc;
  }
}


// First half of the forward of one (b, q, h): the sampling locations (centre and P points) and
// their deltas, and (where prefetch is set) a prefetch of the value they read (and of the value
// gradient where gv is given). It runs a few tasks ahead of the sampling so the gathers of the next
// tasks overlap the MLP of this one: the op is bound by memory latency. th: tanh of the task's 2P raw
// offsets (x, y interleaved) where the caller computed them for many tasks at once; nullptr:
// computed here.
template <typename scalar_t, typename acc_t>
inline void head_locate(const Sizes<acc_t>& s, const scalar_t* value, const scalar_t* ref, const scalar_t* offsets,
                        int64_t b, int64_t q, int64_t h, Scratch<acc_t>& k, acc_t* gv = nullptr,
                        const acc_t* th = nullptr, bool prefetch = true) {
  const acc_t limit = bev::grid_clamp_limit<acc_t>();
  const int64_t d_n = s.head_dim, p_n = s.num_points;
  const scalar_t* r = ref + (b * s.num_query + q) * 2;
  const int64_t head_offset = b * s.map.batch + h * d_n * s.map.channel;
  const scalar_t* vh = value + head_offset;
  k.cx = acc_t(2) * static_cast<acc_t>(r[0]) - acc_t(1);
  k.cy = acc_t(2) * static_cast<acc_t>(r[1]) - acc_t(1);
  k.centre = bev::bilinear_border(bev::clamp(k.cx, -limit, limit), bev::clamp(k.cy, -limit, limit), s.height,
                                  s.width, s.map.row, s.map.col);
  if (prefetch) prefetch_sample(k.centre, vh, s.map.channel, d_n);
  if (gv != nullptr) prefetch_sample_write(k.centre, gv + head_offset, s.map.channel, d_n);
  if (th == nullptr) {
    const scalar_t* off = offsets + ((b * s.num_query + q) * s.num_heads + h) * p_n * 2;
    acc_t* raw = k.pre.data();  // free until the MLP: 4P <= P * hp
    acc_t* out = raw + 2 * p_n;
    for (int64_t i = 0; i < 2 * p_n; ++i) raw[i] = static_cast<acc_t>(off[i]);
    tanh_range(raw, out, 2 * p_n);
    th = out;
  }
  for (int64_t p = 0; p < p_n; ++p) {
    k.tx[p] = th[2 * p];
    k.ty[p] = th[2 * p + 1];
  }
  for (int64_t p = 0; p < p_n; ++p) {
    // bev::bounded_offset: (tanh(raw) * scale) * per_axis.
    k.dx[p] = (k.tx[p] * s.offset_scale) * s.per_axis_x;
    k.dy[p] = (k.ty[p] * s.offset_scale) * s.per_axis_y;
    k.gux[p] = k.cx + k.dx[p];
    k.guy[p] = k.cy + k.dy[p];
    k.points[p] = bev::bilinear_border(bev::clamp(k.gux[p], -limit, limit), bev::clamp(k.guy[p], -limit, limit),
                                       s.height, s.width, s.map.row, s.map.col);
    if (prefetch) prefetch_sample(k.points[p], vh, s.map.channel, d_n);
    if (gv != nullptr) prefetch_sample_write(k.points[p], gv + head_offset, s.map.channel, d_n);
  }
}

// The MLP of one head's P points and the softmax: k.pre (P x hp) and k.weights, from base (hp), the
// samples (P x dp) and k.dx, k.dy.
template <typename acc_t, typename Tick = NoTick>
inline void head_mlp(const Sizes<acc_t>& s, const MlpPacked<acc_t>& m, const acc_t* base, const acc_t* samples,
                     Scratch<acc_t>& k, Tick&& tick = Tick()) {
  const int64_t d_n = s.head_dim, p_n = s.num_points, dp = m.dp;
  const acc_t *dx = k.dx.data(), *dy = k.dy.data();
  acc_t *pre = k.pre.data(), *w = k.weights.data();
  switch (pass_vectors<acc_t>(m.hp)) {
    case 4: mlp_points_all<acc_t, 4>(m, base, samples, dx, dy, p_n, d_n, dp, pre, w, tick); break;
    case 2: mlp_points_all<acc_t, 2>(m, base, samples, dx, dy, p_n, d_n, dp, pre, w, tick); break;
    default: mlp_points_all<acc_t, 1>(m, base, samples, dx, dy, p_n, d_n, dp, pre, w, tick); break;
  }
  bev::softmax_t(k.weights.data(), p_n, s.temperature);
}

// Second half (the backward's recomputation): the P samples, the query in opmath, the MLP
// pre-activations and the softmax weights.
template <typename scalar_t, typename acc_t>
inline void head_finish(const Sizes<acc_t>& s, const MlpPacked<acc_t>& m, const scalar_t* value,
                        const scalar_t* query, int64_t b, int64_t q, int64_t h, Scratch<acc_t>& k) {
  const int64_t d_n = s.head_dim, p_n = s.num_points, dp = m.dp;
  const scalar_t* vh = value + b * s.map.batch + h * d_n * s.map.channel;
  for (int64_t p = 0; p < p_n; ++p) sample_head(k.points[p], vh, s.map.channel, d_n, k.samples.data() + p * dp);
  const scalar_t* qh = query + (b * s.num_query + q) * s.channels + h * d_n;
  for (int64_t d = 0; d < d_n; ++d) k.query[d] = static_cast<acc_t>(qh[d]);
  switch (base_pass_vectors<acc_t>(m.hp)) {
    case 4: mlp_base_pass<acc_t, 4>(m, k.query.data(), d_n, k.base.data()); break;
    case 2: mlp_base_pass<acc_t, 2>(m, k.query.data(), d_n, k.base.data()); break;
    default: mlp_base_pass<acc_t, 1>(m, k.query.data(), d_n, k.base.data()); break;
  }
  head_mlp(s, m, k.base.data(), k.samples.data(), k);
}

// The outputs of one (b, q, h): context[d] = sum_p weight[p] * sample[p][d] (in p order) and the
// centre sample, converted to scalar_t.
template <typename scalar_t, typename acc_t>
inline void head_outputs(const acc_t* weights, const acc_t* samples, int64_t dp, int64_t p_n, int64_t d_n,
                         const acc_t* centre_sample, scalar_t* oc, scalar_t* ox) {
  int64_t d0 = 0;
  if constexpr (std::is_same_v<scalar_t, acc_t>) {
    using V = Vecs<acc_t>;
    for (; d0 + V::kWidth <= d_n; d0 += V::kWidth) {
      typename V::Vec acc = {};
      for (int64_t p = 0; p < p_n; ++p) acc = V::madd(V::splat(weights[p]), V::load(samples + p * dp + d0), acc);
      V::store(ox + d0, acc);
    }
  }
  for (int64_t d = d0; d < d_n; ++d) {
    acc_t acc = acc_t(0);
    for (int64_t p = 0; p < p_n; ++p) acc = madd1(weights[p], samples[p * dp + d], acc);
    ox[d] = static_cast<scalar_t>(acc);
  }
  if (centre_sample != nullptr) {
    for (int64_t d = 0; d < d_n; ++d) oc[d] = static_cast<scalar_t>(centre_sample[d]);
  }
}

}  // namespace LIVIP3D_BEV_ISA
}  // namespace bev_cpu
}  // namespace livip3d
