// The forward of the CPU bev_deformable_attention, one thread's share: the chunks of work it
// claims, each either a run of (b, q, h) tasks on a channels-last map (forward_range: the value
// lines of a task prefetched a few tasks ahead, during the MLP of an earlier one) or one head's
// queries on a channel-major map (forward_planar: the samples gathered plane by plane in row order).
// Both do the same per-sample arithmetic, so both layouts give the same bits. Compiled once per
// instruction set (isa.h).
#pragma once

#include <algorithm>
#include <cstdint>
#include <type_traits>
#include <vector>

#include "../../common/bev_math.h"
#include "../runtime.h"
#include "isa.h"
#include "mlp.h"
#include "plan.h"
#include "prefetch.h"
#include "simd.h"
#include "task.h"

namespace livip3d {
namespace bev_cpu {
namespace LIVIP3D_BEV_ISA {

// One tap set of a sample for the plane sweep: the neighbours' element offsets, weights and a
// bit per valid neighbour.
template <typename acc_t>
struct PlaneTaps {
  int64_t offset[4];
  acc_t weight[4];
  int32_t valid;     // bit c: neighbour c is inside the map
  int32_t row, col;  // of the first neighbour
};

// Per-thread buffers of the forward, kept across the chunks of work a thread takes.
template <typename acc_t>
struct ForwardScratch {
  std::vector<Scratch<acc_t>> ring;
  std::vector<acc_t> raw, th, base, qtmp, centre, samples, dx, dy;
  std::vector<PlaneTaps<acc_t>> taps;
  std::vector<int32_t> order, by_col, start;
  LinePrefetch lp;  // forward_range's queued prefetches
  ForwardScratch(const Sizes<acc_t>& s, const MlpPacked<acc_t>& m, int64_t ring_size, int64_t max_tasks,
                 bool planar)
      : raw(max_tasks * 2 * s.num_points), th(max_tasks * 2 * s.num_points), base(max_tasks * m.hp),
        qtmp(2 * m.dp), centre(m.dp) {
    ring.reserve(ring_size);
    for (int64_t i = 0; i < ring_size; ++i) ring.emplace_back(s, m.hp, m.dp);
    if (planar) {
      const int64_t samples_n = max_tasks * (1 + s.num_points);
      samples.assign(samples_n * m.dp, acc_t(0));  // the channel padding stays 0
      dx.resize(max_tasks * s.num_points);
      dy.resize(max_tasks * s.num_points);
      taps.resize(samples_n);
      order.resize(samples_n);
      by_col.resize(samples_n);
      start.resize(std::max(s.height, s.width) + 1);
    }
  }
};

// Tasks (b, q, h) first .. last - 1 of the forward (h fastest) on a map whose head channels are
// contiguous at a pixel (channels-last): first the tanh of every raw offset and the query part of the
// MLP for all the tasks (vectorized across tasks), then per task the samples, located a few tasks
// ahead so their prefetches overlap the MLP of the current task.
template <typename scalar_t, typename acc_t>
void forward_range(const Sizes<acc_t>& s, const MlpPacked<acc_t>& m, const scalar_t* pv, const scalar_t* pr,
                   const scalar_t* po, const scalar_t* pq, scalar_t* out_centre, scalar_t* out_context,
                   int64_t first, int64_t last, ForwardScratch<acc_t>& fs) {
  const int64_t kAhead = static_cast<int64_t>(fs.ring.size()) - 1;  // tasks located (and prefetched) ahead
  const int64_t d_n = s.head_dim, p_n = s.num_points, dp = m.dp, hp = m.hp, n = last - first;
  // The offsets of task t start at t * 2P and its query row at t * D (E = heads * D).
  const acc_t* raw;
  if constexpr (std::is_same_v<scalar_t, acc_t>) {
    raw = po + first * 2 * p_n;
  } else {
    for (int64_t i = 0; i < n * 2 * p_n; ++i) fs.raw[i] = static_cast<acc_t>(po[first * 2 * p_n + i]);
    raw = fs.raw.data();
  }
  tanh_range(raw, fs.th.data(), n * 2 * p_n);
  mlp_bases(m, pq + first * d_n, d_n, n, d_n, fs.qtmp.data(), fs.base.data());
  // The first kAhead tasks prefetch their lines at once; every later one queues them in lp, issued
  // during the MLP kAhead tasks earlier.
  LinePrefetch& lp = fs.lp;
  auto locate = [&](int64_t t, bool queue) {
    const int64_t bq = t / s.num_heads, b = bq / s.num_query, h = t % s.num_heads;
    Scratch<acc_t>& k = fs.ring[(t - first) % (kAhead + 1)];
    head_locate(s, pv, pr, po, b, bq % s.num_query, h, k, static_cast<acc_t*>(nullptr),
                fs.th.data() + (t - first) * 2 * p_n, !queue);
    if (queue) {
      const scalar_t* vh = pv + b * s.map.batch + h * d_n * s.map.channel;
      lp.n = lp.i = 0;
      lp.add(k.centre, vh, d_n);
      for (int64_t p = 0; p < p_n; ++p) lp.add(k.points[p], vh, d_n);
    }
  };
  for (int64_t t = first; t < last && t < first + kAhead; ++t) locate(t, false);
  for (int64_t t = first; t < last; ++t) {
    if (t + kAhead < last) locate(t + kAhead, kAhead > 0);
    Scratch<acc_t>& k = fs.ring[(t - first) % (kAhead + 1)];
    const int64_t bq = t / s.num_heads, b = bq / s.num_query, h = t % s.num_heads;
    const scalar_t* vh = pv + b * s.map.batch + h * d_n * s.map.channel;
    for (int64_t p = 0; p < p_n; ++p) sample_head(k.points[p], vh, s.map.channel, d_n, k.samples.data() + p * dp);
    head_mlp(s, m, fs.base.data() + (t - first) * hp, k.samples.data(), k, lp);
    lp.drain();
    scalar_t* oc = out_centre + bq * s.channels + h * d_n;
    scalar_t* ox = out_context + bq * s.channels + h * d_n;
    if constexpr (std::is_same_v<scalar_t, acc_t>) {
      sample_head(k.centre, vh, s.map.channel, d_n, oc);
      head_outputs(k.weights.data(), k.samples.data(), dp, p_n, d_n, static_cast<const acc_t*>(nullptr), oc, ox);
    } else {
      sample_head(k.centre, vh, s.map.channel, d_n, fs.centre.data());
      head_outputs(k.weights.data(), k.samples.data(), dp, p_n, d_n, fs.centre.data(), oc, ox);
    }
  }
}

// Planes of the channel-major map read together in the plane sweep.
constexpr int64_t kSweepPlanes = 8;

// The forward of head h of batch b for queries q0 .. q1 - 1 on a channel-major (contiguous
// (B, E, H, W)) map. Sampling one point there reads D planes a plane apart (D separate lines, D
// pages), so instead all the (1 + P) x (q1 - q0) samples of the head are located first, ordered by
// row (a counting sort), and the head's planes are swept kSweepPlanes at a time in that order: the
// reads of a plane then go through it from top to bottom, which the hardware prefetchers follow.
// The per-sample arithmetic is that of sample_head, so the result is that of every other layout.
template <typename scalar_t, typename acc_t>
void forward_planar(const Sizes<acc_t>& s, const MlpPacked<acc_t>& m, const scalar_t* pv, const scalar_t* pr,
                    const scalar_t* po, const scalar_t* pq, scalar_t* out_centre, scalar_t* out_context, int64_t b,
                    int64_t h, int64_t q0, int64_t q1, ForwardScratch<acc_t>& fs) {
  const int64_t d_n = s.head_dim, p_n = s.num_points, dp = m.dp, hp = m.hp, nq = q1 - q0, per_q = 1 + p_n;
  const int64_t n_samples = nq * per_q;
  Scratch<acc_t>& k = fs.ring[0];
  // tanh of the head's raw offsets (a stride of heads * 2P apart per query).
  for (int64_t i = 0; i < nq; ++i) {
    const scalar_t* off = po + ((b * s.num_query + q0 + i) * s.num_heads + h) * 2 * p_n;
    for (int64_t j = 0; j < 2 * p_n; ++j) fs.raw[i * 2 * p_n + j] = static_cast<acc_t>(off[j]);
  }
  tanh_range(fs.raw.data(), fs.th.data(), nq * 2 * p_n);
  // Locations.
  auto keep = [&](int64_t i, const bev::Bilinear<acc_t>& bil) {
    PlaneTaps<acc_t>& tp = fs.taps[i];
    tp.valid = 0;
    for (int c = 0; c < 4; ++c) {
      tp.offset[c] = bil.offset[c];
      tp.weight[c] = bil.weight[c];
      tp.valid |= bil.valid[c] ? 1 << c : 0;
    }
    tp.row = static_cast<int32_t>(bil.ay.i0);
    tp.col = static_cast<int32_t>(bil.ax.i0);
  };
  for (int64_t i = 0; i < nq; ++i) {
    head_locate(s, pv, pr, po, b, q0 + i, h, k, static_cast<acc_t*>(nullptr), fs.th.data() + i * 2 * p_n, false);
    keep(i * per_q, k.centre);
    for (int64_t p = 0; p < p_n; ++p) {
      keep(i * per_q + 1 + p, k.points[p]);
      fs.dx[i * p_n + p] = k.dx[p];
      fs.dy[i * p_n + p] = k.dy[p];
    }
  }
  // The samples in row-major order of their first neighbour (a radix sort: by column, then stably by
  // row), so that every plane is read at increasing addresses.
  auto counting_sort = [&](const int32_t* in, int32_t* out, int64_t buckets, auto key) {
    std::fill(fs.start.begin(), fs.start.begin() + buckets + 1, 0);
    for (int64_t o = 0; o < n_samples; ++o) ++fs.start[key(in ? in[o] : o) + 1];
    for (int64_t v = 0; v < buckets; ++v) fs.start[v + 1] += fs.start[v];
    for (int64_t o = 0; o < n_samples; ++o) {
      const int32_t i = static_cast<int32_t>(in ? in[o] : o);
      out[fs.start[key(i)]++] = i;
    }
  };
  counting_sort(nullptr, fs.by_col.data(), s.width, [&](int64_t i) { return fs.taps[i].col; });
  counting_sort(fs.by_col.data(), fs.order.data(), s.height, [&](int64_t i) { return fs.taps[i].row; });
  // The sweep.
  const int64_t cs = s.map.channel;
  const scalar_t* vh = pv + b * s.map.batch + h * d_n * cs;
  for (int64_t d0 = 0; d0 < d_n; d0 += kSweepPlanes) {
    const int64_t planes = std::min<int64_t>(kSweepPlanes, d_n - d0);
    const scalar_t* first_plane = vh + d0 * cs;
    for (int64_t o = 0; o < n_samples; ++o) {
      const int64_t i = fs.order[o];
      const PlaneTaps<acc_t>& tp = fs.taps[i];
      acc_t* out = fs.samples.data() + i * dp + d0;
      for (int64_t dd = 0; dd < planes; ++dd) {
        const scalar_t* plane = first_plane + dd * cs;
        acc_t acc = acc_t(0);
        for (int c = 0; c < 4; ++c) {
          if (tp.valid & (1 << c)) acc = madd1(tp.weight[c], static_cast<acc_t>(plane[tp.offset[c]]), acc);
        }
        out[dd] = acc;
      }
    }
  }
  // The MLP, the softmax and the outputs per query.
  mlp_bases(m, pq + (b * s.num_query + q0) * s.channels + h * d_n, s.channels, nq, d_n, fs.qtmp.data(),
            fs.base.data());
  for (int64_t i = 0; i < nq; ++i) {
    const acc_t* centre = fs.samples.data() + i * per_q * dp;
    const acc_t* points = centre + dp;
    for (int64_t p = 0; p < p_n; ++p) {
      k.dx[p] = fs.dx[i * p_n + p];
      k.dy[p] = fs.dy[i * p_n + p];
    }
    head_mlp(s, m, fs.base.data() + i * hp, points, k);
    const int64_t row = (b * s.num_query + q0 + i) * s.channels + h * d_n;
    head_outputs(k.weights.data(), points, dp, p_n, d_n, centre, out_centre + row, out_context + row);
  }
}

// One thread's share of the forward: the chunks of plan it claims from chunks until none is left.
template <typename scalar_t, typename acc_t>
void forward_chunks(const Sizes<acc_t>& s, const MlpPacked<acc_t>& m, const scalar_t* pv, const scalar_t* pr,
                    const scalar_t* po, const scalar_t* pq, scalar_t* out_centre, scalar_t* out_context,
                    const ForwardPlan& plan, cpu::TaskQueue& chunks) {
  ForwardScratch<acc_t> fs(s, m, plan.planar ? 1 : plan.ahead + 1, plan.max_tasks, plan.planar);
  const int64_t total_tasks = s.batch * s.num_query * s.num_heads;
  for (int64_t c = chunks.claim(); c >= 0; c = chunks.claim()) {
    if (plan.planar) {
      const int64_t bh = c / plan.query_chunks, q0 = (c % plan.query_chunks) * plan.planar_queries;
      const int64_t q1 = std::min(s.num_query, q0 + plan.planar_queries);
      forward_planar(s, m, pv, pr, po, pq, out_centre, out_context, bh / s.num_heads, bh % s.num_heads, q0, q1, fs);
    } else {
      const int64_t first = c * plan.chunk_tasks, last = std::min(total_tasks, first + plan.chunk_tasks);
      forward_range(s, m, pv, pr, po, pq, out_centre, out_context, first, last, fs);
    }
  }
}

}  // namespace LIVIP3D_BEV_ISA
}  // namespace bev_cpu
}  // namespace livip3d
