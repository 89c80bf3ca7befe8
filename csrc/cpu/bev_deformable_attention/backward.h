// The backward of the CPU bev_deformable_attention for a range of (b, h) head tasks: per query the
// forward recomputed (task.h), then backpropagated analytically: softmax, MLP (mlp.h), the value
// scatter and the grid, offset and reference-point gradients. Heads own disjoint channels of value
// and of its gradient, so the scatter needs no atomics. Compiled once per instruction set (isa.h).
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
#include "task.h"

namespace livip3d {
namespace bev_cpu {
namespace LIVIP3D_BEV_ISA {

// Backward of one bilinear sample of the head's D channels: scatters grads[d] * weight into the value
// gradient and returns d(loss)/d(normalized grid) (zero along an axis where the border clamp
// is active).
template <typename scalar_t, typename acc_t>
inline void sample_backward(const bev::Bilinear<acc_t>& bil, const scalar_t* vh, acc_t* gvh, const acc_t* grads,
                            int64_t d_n, int64_t channel_stride, acc_t* ggx, acc_t* ggy) {
  acc_t gix = acc_t(0), giy = acc_t(0);
  int64_t d0 = 0;
  if constexpr (std::is_same_v<scalar_t, acc_t>) {
    using V = Vecs<acc_t>;
    using Vec = typename V::Vec;
    if (channel_stride == 1 && d_n >= V::kWidth) {
      Vec w[4];
      for (int c = 0; c < 4; ++c) w[c] = V::splat(bil.weight[c]);
      const Vec wx0 = V::splat(bil.ax.w0), wx1 = V::splat(bil.ax.w1), wy0 = V::splat(bil.ay.w0),
                wy1 = V::splat(bil.ay.w1);
      Vec gxv = {}, gyv = {};
      for (; d0 + V::kWidth <= d_n; d0 += V::kWidth) {
        const Vec g = V::load(grads + d0);
        Vec v[4];
        for (int c = 0; c < 4; ++c) {
          if (bil.valid[c]) {
            acc_t* gp = gvh + bil.offset[c] + d0;
            V::store(gp, V::madd(w[c], g, V::load(gp)));
            v[c] = V::load(vh + bil.offset[c] + d0);
          } else {
            v[c] = Vec{};
          }
        }
        gxv = V::madd(g, (v[1] - v[0]) * wy0 + (v[3] - v[2]) * wy1, gxv);
        gyv = V::madd(g, (v[2] - v[0]) * wx0 + (v[3] - v[1]) * wx1, gyv);
      }
      gix = V::hsum(gxv);
      giy = V::hsum(gyv);
    }
  }
  for (int c = 0; c < 4; ++c) {
    if (!bil.valid[c]) continue;
    acc_t* gp = gvh + bil.offset[c];
    const acc_t w = bil.weight[c];
    for (int64_t d = d0; d < d_n; ++d) gp[d * channel_stride] = madd1(w, grads[d], gp[d * channel_stride]);
  }
  for (int64_t d = d0; d < d_n; ++d) {
    bev::sample_channel_pixel_grad(bil, vh + d * channel_stride, grads[d], &gix, &giy);
  }
  *ggx = gix * bil.ax.grad_mult;
  *ggy = giy * bil.ay.grad_mult;
}

// Head tasks begin .. end - 1 of the backward (task = b * heads + h): the forward recomputed per q,
// then its backward; the MLP gradients of a task go to its row of pgmlp (reduced by the caller in
// task order).
template <typename scalar_t, typename acc_t>
void backward_range(const BackwardArgs<scalar_t, acc_t>& a, int64_t begin, int64_t end) {
  using V = Vecs<acc_t>;
  using Vec = typename V::Vec;
  constexpr int64_t W = V::kWidth;
  const int64_t kAhead = bev_ahead();
  const Sizes<acc_t>& s = *a.s;
  const MlpPacked<acc_t>& m = *a.m;
  const acc_t limit = bev::grid_clamp_limit<acc_t>();
  const int64_t d_n = s.head_dim, p_n = s.num_points, hid = s.hidden, width1 = 2 * d_n + 2;
  const int64_t hp = m.hp, dp = m.dp;
  const int dv = pass_vectors<acc_t>(dp);
  std::vector<Scratch<acc_t>> ring;
  ring.reserve(kAhead + 1);
  for (int64_t i = 0; i <= kAhead; ++i) ring.emplace_back(s, hp, dp);
  std::vector<acc_t> gs(p_n * dp), gctx(dp), gcen(dp), gqh(dp), gw(p_n), glogit(p_n), gp(p_n * hp), gps(hp),
      gdx(p_n), gdy(p_n);
  MlpGrads<acc_t> g(hp, dp);
  for (int64_t task = begin; task < end; ++task) {
    const int64_t b = task / s.num_heads, h = task % s.num_heads;
    g.clear();
    const int64_t head_offset = b * s.map.batch + h * d_n * s.map.channel;
    const scalar_t* vh = a.pv + head_offset;
    acc_t* gvh = a.pgv + head_offset;
    auto locate = [&](int64_t q) {
      head_locate(s, a.pv, a.pr, a.po, b, q, h, ring[q % (kAhead + 1)], a.pgv);
      // This q's rows of the upstream gradients, query and the query gradient: a stride of E apart.
      const int64_t row = (b * s.num_query + q) * s.channels + h * d_n;
      constexpr int64_t kLine = 64;
      for (int64_t i = 0; i < d_n * static_cast<int64_t>(sizeof(scalar_t)); i += kLine) {
        __builtin_prefetch(reinterpret_cast<const char*>(a.pgx + row) + i);
        __builtin_prefetch(reinterpret_cast<const char*>(a.pgc + row) + i);
        __builtin_prefetch(reinterpret_cast<const char*>(a.pq + row) + i);
      }
      for (int64_t i = 0; i < d_n * static_cast<int64_t>(sizeof(acc_t)); i += kLine) {
        __builtin_prefetch(reinterpret_cast<const char*>(a.pgq + row) + i, 1);
      }
    };
    for (int64_t q = 0; q < s.num_query && q < kAhead; ++q) locate(q);
    for (int64_t q = 0; q < s.num_query; ++q) {
      if (q + kAhead < s.num_query) locate(q + kAhead);
      Scratch<acc_t>& k = ring[q % (kAhead + 1)];
      head_finish(s, m, a.pv, a.pq, b, q, h, k);
      const int64_t row = (b * s.num_query + q) * s.channels + h * d_n;
      for (int64_t d = 0; d < d_n; ++d) {
        gctx[d] = static_cast<acc_t>(a.pgx[row + d]);
        gcen[d] = static_cast<acc_t>(a.pgc[row + d]);
      }
      // Weighted sum: d/d(weight) and the direct part of d/d(sample).
      acc_t dot = acc_t(0);
      for (int64_t p = 0; p < p_n; ++p) {
        const acc_t* sp = k.samples.data() + p * dp;
        acc_t* gsp = gs.data() + p * dp;
        Vec acc = {};
        const Vec wv = V::splat(k.weights[p]);
        for (int64_t d0 = 0; d0 < dp; d0 += W) {
          const Vec gv = V::load(gctx.data() + d0);
          acc = V::madd(gv, V::load(sp + d0), acc);
          V::store(gsp + d0, wv * gv);
        }
        gw[p] = V::hsum(acc);
        dot = madd1(k.weights[p], gw[p], dot);
      }
      // Softmax of logit / T, then the MLP: gp[p][j] = d(loss)/d(pre[p][j]).
      for (int64_t p = 0; p < p_n; ++p) {
        glogit[p] = k.weights[p] * (gw[p] - dot) / s.temperature;
        g.gb2 += glogit[p];
      }
      for (int64_t j0 = 0; j0 < hp; j0 += W) {
        const Vec w2 = V::load(m.w2.data() + j0), live = V::load(m.live.data() + j0);
        Vec sum = {}, gx = V::load(g.gwx.data() + j0), gy = V::load(g.gwy.data() + j0),
            g2 = V::load(g.gw2.data() + j0);
        for (int64_t p = 0; p < p_n; ++p) {
          const Vec pre = V::load(k.pre.data() + p * hp + j0);
          const Vec gl = V::splat(glogit[p]);
          // bev::relu_passes (NaN passes), 0 for the padding units
          const Vec gpv = (pre <= Vec{}) | (live == Vec{}) ? Vec{} : gl * w2;
          V::store(gp.data() + p * hp + j0, gpv);
          sum += gpv;
          g2 = V::madd(gl, V::relu(pre), g2);
          gx = V::madd(gpv, V::splat(k.dx[p]), gx);
          gy = V::madd(gpv, V::splat(k.dy[p]), gy);
        }
        V::store(gps.data() + j0, sum);
        V::store(g.gb1.data() + j0, V::load(g.gb1.data() + j0) + sum);
        V::store(g.gwx.data() + j0, gx);
        V::store(g.gwy.data() + j0, gy);
        V::store(g.gw2.data() + j0, g2);
      }
      for (int64_t p = 0; p < p_n; ++p) {
        Vec ax = {}, ay = {};
        for (int64_t j0 = 0; j0 < hp; j0 += W) {
          const Vec gpv = V::load(gp.data() + p * hp + j0);
          ax = V::madd(gpv, V::load(m.wx.data() + j0), ax);
          ay = V::madd(gpv, V::load(m.wy.data() + j0), ay);
        }
        gdx[p] = V::hsum(ax);
        gdy[p] = V::hsum(ay);
      }
      switch (dv) {
        case 4: mlp_back_points<acc_t, 4>(m, gp.data(), k.samples.data(), p_n, hid, gs.data(), g.gws.data()); break;
        case 2: mlp_back_points<acc_t, 2>(m, gp.data(), k.samples.data(), p_n, hid, gs.data(), g.gws.data()); break;
        default: mlp_back_points<acc_t, 1>(m, gp.data(), k.samples.data(), p_n, hid, gs.data(), g.gws.data()); break;
      }
      // The query part: gqh = sum_j gps[j] * w1[j, D:2D] and gwq[j] += gps[j] * query.
      for (int64_t d0 = 0; d0 < dp; d0 += W) {
        Vec acc = {};
        const Vec qv = V::load(k.query.data() + d0);
        for (int64_t j = 0; j < hid; ++j) {
          const Vec gj = V::splat(gps[j]);
          acc = V::madd(gj, V::load(m.wq.data() + j * dp + d0), acc);
          acc_t* gr = g.gwq.data() + j * dp + d0;
          V::store(gr, V::madd(gj, qv, V::load(gr)));
        }
        V::store(gqh.data() + d0, acc);
      }
      acc_t gcx = acc_t(0), gcy = acc_t(0);
      acc_t* goff_h = a.pgoff + ((b * s.num_query + q) * s.num_heads + h) * p_n * 2;
      for (int64_t p = 0; p < p_n; ++p) {
        // The sample: value scatter and the grid, through the grid clamp.
        acc_t ggx, ggy;
        sample_backward(k.points[p], vh, gvh, gs.data() + p * dp, d_n, s.map.channel, &ggx, &ggy);
        if (!bev::clamp_passes(k.gux[p], -limit, limit)) ggx = acc_t(0);
        if (!bev::clamp_passes(k.guy[p], -limit, limit)) ggy = acc_t(0);
        gcx += ggx;
        gcy += ggy;
        const acc_t tdx = gdx[p] + ggx, tdy = gdy[p] + ggy;
        // delta = (tanh(raw) * scale) * per_axis.
        goff_h[2 * p] = ((tdx * s.per_axis_x) * s.offset_scale) * (acc_t(1) - k.tx[p] * k.tx[p]);
        goff_h[2 * p + 1] = ((tdy * s.per_axis_y) * s.offset_scale) * (acc_t(1) - k.ty[p] * k.ty[p]);
      }
      acc_t ggx, ggy;
      sample_backward(k.centre, vh, gvh, gcen.data(), d_n, s.map.channel, &ggx, &ggy);
      if (bev::clamp_passes(k.cx, -limit, limit)) gcx += ggx;
      if (bev::clamp_passes(k.cy, -limit, limit)) gcy += ggy;
      acc_t* gr = a.pgref + ((b * s.num_query + q) * s.num_heads + h) * 2;
      gr[0] = acc_t(2) * gcx;
      gr[1] = acc_t(2) * gcy;
      for (int64_t d = 0; d < d_n; ++d) a.pgq[row + d] = gqh[d];
    }
    // This task's MLP gradients, unpadded: w1 (hidden x 2D + 2), b1, w2, b2.
    acc_t* gw1 = a.pgmlp + task * a.mlp_size;
    acc_t* gb1 = gw1 + hid * width1;
    acc_t* gw2 = gb1 + hid;
    acc_t* gb2 = gw2 + hid;
    for (int64_t j = 0; j < hid; ++j) {
      acc_t* r = gw1 + j * width1;
      for (int64_t d = 0; d < d_n; ++d) {
        r[d] = g.gws[j * dp + d];
        r[d_n + d] = g.gwq[j * dp + d];
      }
      r[2 * d_n] = g.gwx[j];
      r[2 * d_n + 1] = g.gwy[j];
      gb1[j] = g.gb1[j];
      gw2[j] = g.gw2[j];
    }
    *gb2 = g.gb2;
  }
}

}  // namespace LIVIP3D_BEV_ISA
}  // namespace bev_cpu
}  // namespace livip3d
