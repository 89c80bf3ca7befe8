// MLP micro-kernels of the CPU bev_deformable_attention: the attention MLP of a head's P points
// (forward: the query part shared by the points, then the points a few at a time so each w1 load
// serves several of them) and its backward (the sample and weight gradients). The hidden units are
// padded to hp (a multiple of 64 bytes) and the head's channels to dp (MlpPacked); the padding
// weights are zero and the padding units' ReLU is masked to 0 (live), so they contribute nothing,
// even where an infinite sample makes their pre-activation NaN. Compiled once per instruction set
// (isa.h).
#pragma once

#include <algorithm>
#include <cstdint>
#include <type_traits>
#include <vector>

#include "isa.h"
#include "plan.h"
#include "simd.h"

namespace livip3d {
namespace bev_cpu {
namespace LIVIP3D_BEV_ISA {

// base[j] = b1[j] + sum_d w1[j, D + d] * query[d], JV vectors of hidden units per pass.
template <typename acc_t, int JV>
inline void mlp_base_pass(const MlpPacked<acc_t>& m, const acc_t* query, int64_t d_n, acc_t* base) {
  using V = Vecs<acc_t>;
  constexpr int64_t W = V::kWidth;
  for (int64_t j0 = 0; j0 < m.hp; j0 += JV * W) {
    typename V::Vec a[JV];
    for (int r = 0; r < JV; ++r) a[r] = V::load(m.b1.data() + j0 + r * W);
    for (int64_t d = 0; d < d_n; ++d) {
      const acc_t* row = m.wq_t.data() + d * m.hp + j0;
      const typename V::Vec qv = V::splat(query[d]);
      for (int r = 0; r < JV; ++r) a[r] = V::madd(V::load(row + r * W), qv, a[r]);
    }
    for (int r = 0; r < JV; ++r) V::store(base + j0 + r * W, a[r]);
  }
}

// mlp_base_pass of two queries at once, the same arithmetic per query: each pass's sum over d is one
// chain of dependent FMAs per vector, so interleaving two queries (and up to 4 vectors each) keeps
// the FMA units busy where one query alone waits on their latency.
template <typename acc_t, int JV>
inline void mlp_base_pair(const MlpPacked<acc_t>& m, const acc_t* query0, const acc_t* query1, int64_t d_n,
                          acc_t* base0, acc_t* base1) {
  using V = Vecs<acc_t>;
  using Vec = typename V::Vec;
  constexpr int64_t W = V::kWidth;
  for (int64_t j0 = 0; j0 < m.hp; j0 += JV * W) {
    Vec a0[JV], a1[JV];
    for (int r = 0; r < JV; ++r) a0[r] = a1[r] = V::load(m.b1.data() + j0 + r * W);
    for (int64_t d = 0; d < d_n; ++d) {
      const acc_t* row = m.wq_t.data() + d * m.hp + j0;
      const Vec q0 = V::splat(query0[d]), q1 = V::splat(query1[d]);
      for (int r = 0; r < JV; ++r) {
        const Vec w = V::load(row + r * W);
        a0[r] = V::madd(w, q0, a0[r]);
        a1[r] = V::madd(w, q1, a1[r]);
      }
    }
    for (int r = 0; r < JV; ++r) {
      V::store(base0 + j0 + r * W, a0[r]);
      V::store(base1 + j0 + r * W, a1[r]);
    }
  }
}

// Vectors per base pass: the most, up to 4, that divide hp / W (two queries x 4 accumulators fit
// the 16 vector registers of SSE / AVX2).
template <typename T>
inline int base_pass_vectors(int64_t hp) {
  const int64_t v = hp / Vecs<T>::kWidth;
  return v % 4 == 0 ? 4 : (v % 2 == 0 ? 2 : 1);
}

// base (count x hp) of count query rows (row i at query + i * row_stride, D channels), two at a time;
// qtmp: 2 x dp scratch for the rows in opmath.
template <typename scalar_t, typename acc_t>
inline void mlp_bases(const MlpPacked<acc_t>& m, const scalar_t* query, int64_t row_stride, int64_t count,
                      int64_t d_n, acc_t* qtmp, acc_t* base) {
  const int64_t hp = m.hp, dp = m.dp;
  auto row = [&](int64_t i, int slot) -> const acc_t* {
    const scalar_t* src = query + i * row_stride;
    if constexpr (std::is_same_v<scalar_t, acc_t>) {
      return src;
    } else {
      acc_t* dst = qtmp + slot * dp;
      for (int64_t d = 0; d < d_n; ++d) dst[d] = static_cast<acc_t>(src[d]);
      return dst;
    }
  };
  const int jv = base_pass_vectors<acc_t>(hp);
  int64_t i = 0;
  for (; i + 1 < count; i += 2) {
    const acc_t *q0 = row(i, 0), *q1 = row(i + 1, 1);
    acc_t *b0 = base + i * hp, *b1 = b0 + hp;
    switch (jv) {
      case 4: mlp_base_pair<acc_t, 4>(m, q0, q1, d_n, b0, b1); break;
      case 2: mlp_base_pair<acc_t, 2>(m, q0, q1, d_n, b0, b1); break;
      default: mlp_base_pair<acc_t, 1>(m, q0, q1, d_n, b0, b1); break;
    }
  }
  if (i < count) {
    const acc_t* q0 = row(i, 0);
    switch (jv) {
      case 4: mlp_base_pass<acc_t, 4>(m, q0, d_n, base + i * hp); break;
      case 2: mlp_base_pass<acc_t, 2>(m, q0, d_n, base + i * hp); break;
      default: mlp_base_pass<acc_t, 1>(m, q0, d_n, base + i * hp); break;
    }
  }
}

// A tick hook that does nothing (the backward's recomputation of the MLP).
struct NoTick {
  inline void operator()() {}
};

// The MLP of NP points of a head at once (each w1 column load serves the NP points): pre[p][j] =
// base[j] + sum_d w1[j, d] * sample[p][d] + w1[j, 2D] * dx[p] + w1[j, 2D + 1] * dy[p] and
// logit[p] = b2 + sum_j w2[j] * relu(pre[p][j]). tick() runs once per channel step (the forward
// issues one prefetch there, see LinePrefetch).
template <typename acc_t, int NP, int JV, typename Tick>
inline void mlp_points_pass(const MlpPacked<acc_t>& m, const acc_t* base, const acc_t* samples, int64_t dp,
                            const acc_t* dx, const acc_t* dy, int64_t d_n, acc_t* pre, acc_t* logit, Tick& tick) {
  using V = Vecs<acc_t>;
  using Vec = typename V::Vec;
  constexpr int64_t W = V::kWidth;
  const int64_t hp = m.hp;
  Vec lacc[NP];
  for (int p = 0; p < NP; ++p) lacc[p] = Vec{};
  for (int64_t j0 = 0; j0 < hp; j0 += JV * W) {
    Vec a[NP][JV];
    for (int r = 0; r < JV; ++r) {
      const Vec b = V::load(base + j0 + r * W);
      for (int p = 0; p < NP; ++p) a[p][r] = b;
    }
    for (int64_t d = 0; d < d_n; ++d) {
      tick();
      const acc_t* row = m.ws_t.data() + d * hp + j0;
      Vec w[JV];
      for (int r = 0; r < JV; ++r) w[r] = V::load(row + r * W);
      for (int p = 0; p < NP; ++p) {
        const Vec sv = V::splat(samples[p * dp + d]);
        for (int r = 0; r < JV; ++r) a[p][r] = V::madd(w[r], sv, a[p][r]);
      }
    }
    Vec wx[JV], wy[JV], w2[JV], live[JV];
    for (int r = 0; r < JV; ++r) {
      wx[r] = V::load(m.wx.data() + j0 + r * W);
      wy[r] = V::load(m.wy.data() + j0 + r * W);
      w2[r] = V::load(m.w2.data() + j0 + r * W);
      live[r] = V::load(m.live.data() + j0 + r * W);
    }
    for (int p = 0; p < NP; ++p) {
      const Vec xv = V::splat(dx[p]), yv = V::splat(dy[p]);
      for (int r = 0; r < JV; ++r) {
        a[p][r] = V::madd(wx[r], xv, a[p][r]);
        a[p][r] = V::madd(wy[r], yv, a[p][r]);
        V::store(pre + p * hp + j0 + r * W, a[p][r]);
        lacc[p] = V::madd(V::relu_live(a[p][r], live[r]), w2[r], lacc[p]);
      }
    }
  }
  for (int p = 0; p < NP; ++p) logit[p] = m.b2 + V::hsum(lacc[p]);
}

// The MLP of the P points of one head: pre (P x hp) and the logits (P), from base (hp) and the
// samples (P x dp).
template <typename acc_t, int JV, typename Tick>
inline void mlp_points_all(const MlpPacked<acc_t>& m, const acc_t* base, const acc_t* samples, const acc_t* dx,
                           const acc_t* dy, int64_t p_n, int64_t d_n, int64_t dp, acc_t* pre, acc_t* logits,
                           Tick& tick) {
  int64_t p = 0;
  auto run = [&](auto np) {
    constexpr int NP = decltype(np)::value;
    mlp_points_pass<acc_t, NP, JV>(m, base, samples + p * dp, dp, dx + p, dy + p, d_n, pre + p * m.hp, logits + p,
                                   tick);
    p += NP;
  };
  while (p_n - p >= 4) run(std::integral_constant<int, 4>{});
  switch (p_n - p) {
    case 3: run(std::integral_constant<int, 3>{}); break;
    case 2: run(std::integral_constant<int, 2>{}); break;
    case 1: run(std::integral_constant<int, 1>{}); break;
    default: break;
  }
}

// Per-head-task accumulators of the MLP parameter gradients, padded: gws (hp x dp) the sample
// columns of w1, gwq (hp x dp) the query columns, gwx / gwy (hp) the delta columns, gb1, gw2 (hp).
template <typename acc_t>
struct MlpGrads {
  std::vector<acc_t> gws, gwq, gwx, gwy, gb1, gw2;
  acc_t gb2 = acc_t(0);
  MlpGrads(int64_t hp, int64_t dp)
      : gws(hp * dp), gwq(hp * dp), gwx(hp), gwy(hp), gb1(hp), gw2(hp) {}
  void clear() {
    for (auto* v : {&gws, &gwq, &gwx, &gwy, &gb1, &gw2}) std::fill(v->begin(), v->end(), acc_t(0));
    gb2 = acc_t(0);
  }
};

// gs[p][d] += sum_j gp[p][j] * w1[j, d] (gs already holds the direct part), NP points x DV vectors
// of channels per pass.
template <typename acc_t, int NP, int DV>
inline void mlp_back_samples(const MlpPacked<acc_t>& m, const acc_t* gp, int64_t hidden, acc_t* gs) {
  using V = Vecs<acc_t>;
  using Vec = typename V::Vec;
  constexpr int64_t W = V::kWidth;
  const int64_t hp = m.hp, dp = m.dp;
  for (int64_t d0 = 0; d0 < dp; d0 += DV * W) {
    Vec a[NP][DV];
    for (int p = 0; p < NP; ++p) {
      for (int r = 0; r < DV; ++r) a[p][r] = V::load(gs + p * dp + d0 + r * W);
    }
    for (int64_t j = 0; j < hidden; ++j) {
      const acc_t* row = m.ws.data() + j * dp + d0;
      Vec w[DV];
      for (int r = 0; r < DV; ++r) w[r] = V::load(row + r * W);
      for (int p = 0; p < NP; ++p) {
        const Vec g = V::splat(gp[p * hp + j]);
        for (int r = 0; r < DV; ++r) a[p][r] = V::madd(g, w[r], a[p][r]);
      }
    }
    for (int p = 0; p < NP; ++p) {
      for (int r = 0; r < DV; ++r) V::store(gs + p * dp + d0 + r * W, a[p][r]);
    }
  }
}

// gws[j][d] += sum_p gp[p][j] * sample[p][d]: the samples of NP points (DV vectors each) stay in
// registers across the hidden units.
template <typename acc_t, int NP, int DV>
inline void mlp_back_weights(const MlpPacked<acc_t>& m, const acc_t* gp, const acc_t* samples, int64_t hidden,
                             acc_t* gws) {
  using V = Vecs<acc_t>;
  using Vec = typename V::Vec;
  constexpr int64_t W = V::kWidth;
  const int64_t hp = m.hp, dp = m.dp;
  for (int64_t d0 = 0; d0 < dp; d0 += DV * W) {
    Vec sv[NP][DV];
    for (int p = 0; p < NP; ++p) {
      for (int r = 0; r < DV; ++r) sv[p][r] = V::load(samples + p * dp + d0 + r * W);
    }
    for (int64_t j = 0; j < hidden; ++j) {
      acc_t* row = gws + j * dp + d0;
      Vec a[DV];
      for (int r = 0; r < DV; ++r) a[r] = V::load(row + r * W);
      for (int p = 0; p < NP; ++p) {
        const Vec g = V::splat(gp[p * hp + j]);
        for (int r = 0; r < DV; ++r) a[r] = V::madd(g, sv[p][r], a[r]);
      }
      for (int r = 0; r < DV; ++r) V::store(row + r * W, a[r]);
    }
  }
}

template <typename acc_t, int DV>
inline void mlp_back_points(const MlpPacked<acc_t>& m, const acc_t* gp, const acc_t* samples, int64_t p_n,
                            int64_t hidden, acc_t* gs, acc_t* gws) {
  const int64_t hp = m.hp, dp = m.dp;
  int64_t p = 0;
  auto run = [&](auto np) {
    constexpr int NP = decltype(np)::value;
    mlp_back_samples<acc_t, NP, DV>(m, gp + p * hp, hidden, gs + p * dp);
    mlp_back_weights<acc_t, NP, DV>(m, gp + p * hp, samples + p * dp, hidden, gws);
    p += NP;
  };
  while (p_n - p >= 4) run(std::integral_constant<int, 4>{});
  switch (p_n - p) {
    case 3: run(std::integral_constant<int, 3>{}); break;
    case 2: run(std::integral_constant<int, 2>{}); break;
    case 1: run(std::integral_constant<int, 1>{}); break;
    default: break;
  }
}

}  // namespace LIVIP3D_BEV_ISA
}  // namespace bev_cpu
}  // namespace livip3d
