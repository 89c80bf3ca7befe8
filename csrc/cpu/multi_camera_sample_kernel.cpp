// multi_camera_sample and multi_camera_gather on the CPU.
// First, per (b, q) in parallel: the projection into every camera, the mask and the entry weights
// (no feature reads); then, serially, the valid (query, camera) pairs listed per (b, camera) in
// query order with their bilinear taps in every level. Forward: in parallel over (channel block,
// b, query range), camera by camera and level by level, every valid pair samples the level and
// adds alpha * sample in opmath; the invalid cameras are never sampled and no per-camera sample
// tensor exists (the gather writes its samples out). Backward, deterministic whatever the thread
// count:
//   1. the table again;
//   2. per (channel block, b, camera), in parallel: walk the camera's pairs in order, scattering
//      alpha * grad_out into that block of every level's gradient and summing, over the block's
//      channels, d(loss)/d(alpha) and d(loss)/d(pixel) of each valid entry into a partial; a task
//      owns its gradient planes, so no atomics and a fixed summation order;
//   3. per (b, q): reduce the partials over channel blocks in block order, then the logit and the
//      reference-point gradients through the weights and the projection.
// The threads pull tasks one at a time (cpu::parallel_tasks), the float taps with all four corners
// inside are sampled four channels at a time (Quad), and the feature gradients come from a pool of
// mappings (zero_level_grads, cpu::pooled_zeros).
//
// What bounds it (2-core VM, paper shapes): the taps' cache lines. A tap reads two lines per row
// pair in each channel plane (the planes lie H * W elements apart), ~0.9 M distinct feature lines
// per call, and the backward as many gradient lines; a line from memory takes ~180 ns there.
// Software prefetching of the next pair's lines was tried and made both passes slower (7-30 %),
// presumably because the independent channels already keep the core's line fill buffers busy.
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/from_blob.h>
#include <ATen/ops/zeros.h>
#include <torch/library.h>

#include <algorithm>
#include <atomic>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <deque>
#include <memory>
#include <mutex>
#include <type_traits>
#include <vector>

#include "../dispatch.h"
#include "../multi_camera_sample.h"
#include "runtime.h"

#if defined(__SSE2__)
#include <emmintrin.h>
#include <xmmintrin.h>
#endif

namespace livip3d {
namespace {

using camera::Bilinear;
using camera::Projection;

// Channels per task, fixed (not derived from the thread count) so that the backward's reduction
// order, and thus every result, is the same on every machine. Wider blocks spread the per-tap work
// (the tap, its weight, the partials) over more channels, up to a point (measured on the 2-core VM
// at paper shapes: forward 64 ~12 % faster than 16; backward 32 ~13 % faster than 16, 64 about as
// fast, 128 slower again).
constexpr int64_t kForwardBlock = 64;
constexpr int64_t kBackwardBlock = 32;
// The forward splits the queries into ranges until it has about this many tasks, so that two
// threads pulling tasks end together.
constexpr int64_t kForwardTasks = 16;

// The small inputs in the computation dtype, contiguous, with the sizes. logits is undefined for
// multi_camera_gather (no weights).
template <typename acc_t>
struct Problem {
  int64_t batch, cams, channels, queries, levels;
  std::vector<int64_t> heights, widths;
  camera::Range<acc_t> range;
  acc_t eps;
  camera::WeightMode mode;
  at::Tensor ref_t, l2i_t, logits_t, size_t_;
  const acc_t *ref, *lidar2img, *logits, *image_size;

  Problem(at::TensorList feats, const at::Tensor& reference_points, const at::Tensor& lidar2img_in,
          const at::Tensor& logits_in, at::ArrayRef<double> pc_range, const at::Tensor& image_size_in,
          camera::WeightMode weight_mode, double eps_in) {
    const auto t = c10::CppTypeToScalarType<acc_t>::value;
    batch = feats[0].size(0);
    cams = feats[0].size(1);
    channels = feats[0].size(2);
    queries = reference_points.size(1);
    levels = static_cast<int64_t>(feats.size());
    for (const at::Tensor& f : feats) {
      heights.push_back(f.size(3));
      widths.push_back(f.size(4));
    }
    for (int axis = 0; axis < 3; ++axis) {
      range.extent[axis] = static_cast<acc_t>(pc_range[axis + 3] - pc_range[axis]);
      range.low[axis] = static_cast<acc_t>(pc_range[axis]);
    }
    eps = static_cast<acc_t>(eps_in);
    mode = weight_mode;
    ref_t = reference_points.to(t).contiguous();
    l2i_t = lidar2img_in.to(t).contiguous();
    logits_t = logits_in.defined() ? logits_in.to(t).contiguous() : at::Tensor();
    size_t_ = image_size_in.to(t).contiguous();
    ref = ref_t.const_data_ptr<acc_t>();
    lidar2img = l2i_t.const_data_ptr<acc_t>();
    logits = logits_t.defined() ? logits_t.const_data_ptr<acc_t>() : nullptr;
    image_size = size_t_.const_data_ptr<acc_t>();
  }
  int64_t entries() const { return cams * levels; }
};

// Per-query state: the point, its projection into every camera and the entry weights.
template <typename acc_t>
struct QueryState {
  acc_t point[3];
  bool finite;
  std::vector<Projection<acc_t>> proj;
  std::vector<char> valid;  // bool per camera (std::vector<bool> has no data())
  std::vector<acc_t> weights;
  explicit QueryState(const Problem<acc_t>& p) : proj(p.cams), valid(p.cams), weights(p.entries()) {}

  void compute(const Problem<acc_t>& p, int64_t b, int64_t q) {
    const int64_t bq = b * p.queries + q;
    finite = camera::denormalize(p.ref + bq * 3, p.range, point);
    for (int64_t cam = 0; cam < p.cams; ++cam) {
      const acc_t* hw = p.image_size + (b * p.cams + cam) * 2;
      proj[cam] = camera::project(point, finite, p.lidar2img + (b * p.cams + cam) * 16, p.eps, hw[0], hw[1]);
      valid[cam] = proj[cam].valid;
    }
    if (p.logits == nullptr) return;
    const acc_t* z = p.logits + bq * p.entries();
    for (int64_t e = 0; e < p.entries(); ++e) weights[e] = z[e];
    camera::entry_weights(weights.data(), reinterpret_cast<const bool*>(valid.data()), p.cams, p.levels, p.mode);
  }
};

// Everything about the queries that no feature value enters, computed once per call: the projection
// and validity of every (query, camera), the entry weights of every query, and the valid pairs
// grouped by (b, camera) in query order, each with its bilinear tap in every level. The kernels walk
// these pair lists and never look at an invalid pair.
template <typename acc_t>
struct QueryTable {
  std::vector<Projection<acc_t>> proj;  // (B * Nq, Ncam)
  std::vector<char> valid;              // (B * Nq, Ncam)
  std::vector<acc_t> weights;           // (B * Nq, Ncam * L); empty without logits
  std::vector<int64_t> pair_start;      // (B * Ncam + 1): the pairs of (b, cam) are pair_start[bc] ..
  std::vector<int64_t> pair_query;      // (pairs): its b * Nq + q
  std::vector<int64_t> pair_of;         // (B * Nq, Ncam): the pair's index, -1 where invalid
  std::vector<Bilinear<acc_t>> taps;    // (pairs, L)

  explicit QueryTable(const Problem<acc_t>& p) {
    const int64_t BQ = p.batch * p.queries, E = p.entries(), cams = p.cams, L = p.levels;
    proj.resize(BQ * cams);
    valid.resize(BQ * cams);
    if (p.logits != nullptr) weights.resize(BQ * E);
    at::parallel_for(0, BQ, 64, [&](int64_t begin, int64_t end) {
      QueryState<acc_t> s(p);
      for (int64_t bq = begin; bq < end; ++bq) {
        s.compute(p, bq / p.queries, bq % p.queries);
        std::copy(s.proj.begin(), s.proj.end(), proj.begin() + bq * cams);
        std::copy(s.valid.begin(), s.valid.end(), valid.begin() + bq * cams);
        if (p.logits != nullptr) std::copy(s.weights.begin(), s.weights.end(), weights.begin() + bq * E);
      }
    });
    pair_start.assign(p.batch * cams + 1, 0);
    pair_of.assign(BQ * cams, -1);
    for (int64_t b = 0; b < p.batch; ++b) {
      for (int64_t cam = 0; cam < cams; ++cam) {
        const int64_t bc = b * cams + cam;
        pair_start[bc + 1] = pair_start[bc];
        for (int64_t q = 0; q < p.queries; ++q) {
          const int64_t bq = b * p.queries + q;
          if (!valid[bq * cams + cam]) continue;
          pair_of[bq * cams + cam] = pair_start[bc + 1]++;
          pair_query.push_back(bq);
        }
      }
    }
    taps.resize(pairs() * L);
    for (int64_t bc = 0; bc < p.batch * cams; ++bc) {
      const int64_t cam = bc % cams;
      for (int64_t k = pair_start[bc]; k < pair_start[bc + 1]; ++k) {
        const Projection<acc_t>& pr = proj[pair_query[k] * cams + cam];
        for (int64_t l = 0; l < L; ++l) {
          taps[k * L + l] = camera::bilinear_zeros(pr.gx, pr.gy, p.heights[l], p.widths[l]);
        }
      }
    }
  }
  int64_t pairs() const { return pair_start.back(); }
  // The first pair of bc = b * Ncam + cam whose query index (b * Nq + q) is bq or more.
  int64_t first_pair(int64_t bc, int64_t bq) const {
    return std::lower_bound(pair_query.begin() + pair_start[bc], pair_query.begin() + pair_start[bc + 1], bq) -
           pair_query.begin();
  }
};

#if defined(__SSE2__)
#define LIVIP3D_MC_QUAD 1
// The sampling arithmetic of one float tap with all four corners inside, four channels at a time
// (SSE, every x86-64 CPU). Lane by lane it is camera::interpolate's and
// camera::interpolate_pixel_grad's arithmetic, so the output and the feature gradient get the
// scalar loops' exact values (neither is contracted into fused multiply-adds: -std=c++20 implies
// -ffp-contract=off, and no FMA is enabled); only the sums over channels of d/d alpha and d/d pixel
// are added in another (fixed) order. The two corners of a row are
// adjacent: each channel's row is one 8-byte load, and four channels' rows are transposed into one
// vector per corner.
struct Quad {
  static __m128 pairs(const float* a, const float* b) {  // {a[0], a[1], b[0], b[1]}
    return _mm_loadh_pi(_mm_loadl_pi(_mm_setzero_ps(), reinterpret_cast<const __m64*>(a)),
                        reinterpret_cast<const __m64*>(b));
  }
  static void store_pairs(float* a, float* b, __m128 v) {
    _mm_storel_pi(reinterpret_cast<__m64*>(a), v);
    _mm_storeh_pi(reinterpret_cast<__m64*>(b), v);
  }
  static float sum(__m128 x) {
    alignas(16) float t[4];
    _mm_store_ps(t, x);
    return ((t[0] + t[1]) + t[2]) + t[3];
  }

  // The corners nw, ne, sw, se of channels c .. c + 3 (base: channel c's plane, `plane` apart).
  static void corners(const float* base, int64_t plane, int64_t top, int64_t bottom, __m128 v[4]) {
    const float* p0 = base;
    const float* p1 = p0 + plane;
    const float* p2 = p1 + plane;
    const float* p3 = p2 + plane;
    const __m128 t01 = pairs(p0 + top, p1 + top), t23 = pairs(p2 + top, p3 + top);
    const __m128 b01 = pairs(p0 + bottom, p1 + bottom), b23 = pairs(p2 + bottom, p3 + bottom);
    v[0] = _mm_shuffle_ps(t01, t23, _MM_SHUFFLE(2, 0, 2, 0));
    v[1] = _mm_shuffle_ps(t01, t23, _MM_SHUFFLE(3, 1, 3, 1));
    v[2] = _mm_shuffle_ps(b01, b23, _MM_SHUFFLE(2, 0, 2, 0));
    v[3] = _mm_shuffle_ps(b01, b23, _MM_SHUFFLE(3, 1, 3, 1));
  }
  static __m128 interpolate(const __m128 w[4], const __m128 v[4]) {
    return _mm_add_ps(_mm_add_ps(_mm_add_ps(_mm_mul_ps(v[0], w[0]), _mm_mul_ps(v[1], w[1])), _mm_mul_ps(v[2], w[2])),
                      _mm_mul_ps(v[3], w[3]));
  }
  static void weights(const Bilinear<float>& s, __m128 w[4]) {
    for (int k = 0; k < 4; ++k) w[k] = _mm_set1_ps(s.weight[k]);
  }

  // row[c] += alpha * sample for the channels c in [0, nc - nc % 4); returns that count.
  static int64_t forward(const Bilinear<float>& s, const float* base, int64_t plane, int64_t nc, float alpha,
                         float* row) {
    const int64_t top = s.offset[0], bottom = s.offset[2];
    __m128 w[4];
    weights(s, w);
    const __m128 a = _mm_set1_ps(alpha);
    int64_t c = 0;
    for (; c + 4 <= nc; c += 4) {
      __m128 v[4];
      corners(base + c * plane, plane, top, bottom, v);
      _mm_storeu_ps(row + c, _mm_add_ps(_mm_loadu_ps(row + c), _mm_mul_ps(a, interpolate(w, v))));
    }
    return c;
  }

  // The backward of forward over the same channels, returning their count: alpha * g[c] scattered
  // into the gradient planes (gbase), and in sums the channel sums of g * sample (kSum only: for
  // d/d alpha), of alpha * g * d(sample)/d(pixel x) and of alpha * g * d(sample)/d(pixel y).
  template <bool kSum>
  static int64_t backward(const Bilinear<float>& s, const float* base, float* gbase, int64_t plane, int64_t nc,
                          float alpha, const float* g, float sums[3]) {
    const int64_t top = s.offset[0], bottom = s.offset[2];
    __m128 w[4];
    weights(s, w);
    const __m128 a = _mm_set1_ps(alpha), wy = _mm_set1_ps(s.wy), wx = _mm_set1_ps(s.wx);
    const __m128 wy0 = _mm_set1_ps(1.0f - s.wy), wx0 = _mm_set1_ps(1.0f - s.wx);
    __m128 g_alpha = _mm_setzero_ps(), g_x = _mm_setzero_ps(), g_y = _mm_setzero_ps();
    int64_t c = 0;
    for (; c + 4 <= nc; c += 4) {
      __m128 v[4];
      corners(base + c * plane, plane, top, bottom, v);
      const __m128 gc = _mm_loadu_ps(g + c);
      if (kSum) g_alpha = _mm_add_ps(g_alpha, _mm_mul_ps(gc, interpolate(w, v)));
      const __m128 dx = _mm_add_ps(_mm_mul_ps(_mm_sub_ps(v[1], v[0]), wy0), _mm_mul_ps(_mm_sub_ps(v[3], v[2]), wy));
      const __m128 dy = _mm_add_ps(_mm_mul_ps(_mm_sub_ps(v[2], v[0]), wx0), _mm_mul_ps(_mm_sub_ps(v[3], v[1]), wx));
      const __m128 gs = _mm_mul_ps(a, gc);
      g_x = _mm_add_ps(g_x, _mm_mul_ps(gs, dx));
      g_y = _mm_add_ps(g_y, _mm_mul_ps(gs, dy));
      const __m128 u0 = _mm_mul_ps(w[0], gs), u1 = _mm_mul_ps(w[1], gs);
      const __m128 u2 = _mm_mul_ps(w[2], gs), u3 = _mm_mul_ps(w[3], gs);
      float* q0 = gbase + c * plane;
      float* q1 = q0 + plane;
      float* q2 = q1 + plane;
      float* q3 = q2 + plane;
      store_pairs(q0 + top, q1 + top, _mm_add_ps(pairs(q0 + top, q1 + top), _mm_unpacklo_ps(u0, u1)));
      store_pairs(q2 + top, q3 + top, _mm_add_ps(pairs(q2 + top, q3 + top), _mm_unpackhi_ps(u0, u1)));
      store_pairs(q0 + bottom, q1 + bottom, _mm_add_ps(pairs(q0 + bottom, q1 + bottom), _mm_unpacklo_ps(u2, u3)));
      store_pairs(q2 + bottom, q3 + bottom, _mm_add_ps(pairs(q2 + bottom, q3 + bottom), _mm_unpackhi_ps(u2, u3)));
    }
    sums[0] = sum(g_alpha);
    sums[1] = sum(g_x);
    sums[2] = sum(g_y);
    return c;
  }
};
#else
#define LIVIP3D_MC_QUAD 0
#endif

// Forward, in parallel over (channel block, b, query range): a task owns its block of its queries'
// output rows. It walks the valid pairs camera by camera and, within a camera, level by level, so
// that it reads one level of one camera's planes of its block at a time, and adds the entries of
// each (query, channel) in camera-major, level-minor order, the reference's order.
template <typename scalar_t, typename acc_t>
void forward_kernel(const Problem<acc_t>& p, const std::vector<at::Tensor>& feats, at::Tensor& out,
                    at::Tensor& mask) {
  const int64_t C = p.channels, E = p.entries(), L = p.levels;
  const QueryTable<acc_t> table(p);
  std::copy(table.valid.begin(), table.valid.end(), mask.mutable_data_ptr<bool>());
  at::Tensor sums = std::is_same_v<scalar_t, acc_t>
                        ? out.zero_()
                        : at::zeros(out.sizes(), out.options().dtype(c10::CppTypeToScalarType<acc_t>::value));
  acc_t* acc = sums.mutable_data_ptr<acc_t>();
  std::vector<const scalar_t*> level_data;
  for (const at::Tensor& f : feats) level_data.push_back(f.const_data_ptr<scalar_t>());
  const int64_t blocks = (C + kForwardBlock - 1) / kForwardBlock;
  const int64_t others = std::max<int64_t>(1, blocks * p.batch);
  const int64_t ranges = std::max<int64_t>(1, std::min(p.queries, (kForwardTasks + others - 1) / others));
  cpu::parallel_tasks(blocks * p.batch * ranges, [&](int64_t task) {
    const int64_t block = task / (p.batch * ranges), b = task / ranges % p.batch, range = task % ranges;
    const int64_t c0 = block * kForwardBlock, nc = std::min(kForwardBlock, C - c0);
    const int64_t q_begin = b * p.queries + range * p.queries / ranges;
    const int64_t q_end = b * p.queries + (range + 1) * p.queries / ranges;
    for (int64_t cam = 0; cam < p.cams; ++cam) {
      const int64_t bc = b * p.cams + cam;
      const int64_t first = table.first_pair(bc, q_begin), last = table.first_pair(bc, q_end);
      for (int64_t l = 0; l < L; ++l) {
        const int64_t plane = p.heights[l] * p.widths[l];
        const scalar_t* base = level_data[l] + (bc * C + c0) * plane;
        for (int64_t k = first; k < last; ++k) {
          const int64_t bq = table.pair_query[k];
          acc_t* row = acc + bq * C + c0;
          const Bilinear<acc_t> bil = table.taps[k * L + l];  // a copy: the stores below cannot alias it
          const acc_t alpha = table.weights[bq * E + cam * L + l];
          if (bil.inside[0] && bil.inside[3]) {  // all four corners inside: no per-channel branches
            const int64_t top = bil.offset[0], bottom = bil.offset[2];
            int64_t c = 0;
#if LIVIP3D_MC_QUAD
            if constexpr (std::is_same_v<scalar_t, float> && std::is_same_v<acc_t, float>) {
              c = Quad::forward(bil, base, plane, nc, alpha, row);
            }
#endif
            for (; c < nc; ++c) {
              const scalar_t* pl = base + c * plane;
              const acc_t v[4] = {static_cast<acc_t>(pl[top]), static_cast<acc_t>(pl[top + 1]),
                                  static_cast<acc_t>(pl[bottom]), static_cast<acc_t>(pl[bottom + 1])};
              row[c] += alpha * camera::interpolate(bil, v);
            }
          } else {
            for (int64_t c = 0; c < nc; ++c) {
              acc_t v[4];
              camera::corner_values(bil, base + c * plane, v);
              row[c] += alpha * camera::interpolate(bil, v);
            }
          }
        }
      }
    }
  });
  if (!std::is_same_v<scalar_t, acc_t>) out.copy_(sums);
}

// multi_camera_gather's forward, in parallel over (channel block, b): every valid entry's sample,
// zeros for the invalid cameras.
template <typename scalar_t, typename acc_t>
void gather_kernel(const Problem<acc_t>& p, const std::vector<at::Tensor>& feats, at::Tensor& sampled,
                   at::Tensor& mask) {
  const int64_t C = p.channels, L = p.levels;
  const QueryTable<acc_t> table(p);
  std::copy(table.valid.begin(), table.valid.end(), mask.mutable_data_ptr<bool>());
  scalar_t* out = sampled.mutable_data_ptr<scalar_t>();
  std::vector<const scalar_t*> level_data;
  for (const at::Tensor& f : feats) level_data.push_back(f.const_data_ptr<scalar_t>());
  const int64_t blocks = (C + kBackwardBlock - 1) / kBackwardBlock;
  cpu::parallel_tasks(blocks * p.batch, [&](int64_t task) {
    const int64_t block = task / p.batch, b = task % p.batch;
    const int64_t c0 = block * kBackwardBlock, nc = std::min(kBackwardBlock, C - c0);
    for (int64_t bq = b * p.queries; bq < (b + 1) * p.queries; ++bq) {
      for (int64_t cam = 0; cam < p.cams; ++cam) {
        if (table.valid[bq * p.cams + cam]) continue;
        scalar_t* row = out + (bq * p.cams + cam) * L * C + c0;
        for (int64_t l = 0; l < L; ++l) std::fill(row + l * C, row + l * C + nc, scalar_t(0));
      }
    }
    for (int64_t cam = 0; cam < p.cams; ++cam) {
      const int64_t bc = b * p.cams + cam;
      for (int64_t k = table.pair_start[bc]; k < table.pair_start[bc + 1]; ++k) {
        scalar_t* row = out + (table.pair_query[k] * p.cams + cam) * L * C + c0;
        for (int64_t l = 0; l < L; ++l) {
          const int64_t plane = p.heights[l] * p.widths[l];
          const scalar_t* base = level_data[l] + (bc * C + c0) * plane;
          const Bilinear<acc_t> bil = table.taps[k * L + l];
          for (int64_t c = 0; c < nc; ++c) {
            acc_t v[4];
            camera::corner_values(bil, base + c * plane, v);
            row[l * C + c] = static_cast<scalar_t>(camera::interpolate(bil, v));
          }
        }
      }
    }
  });
}

// The backward of both ops. upstream is grad_out (B, Nq, C) for multi_camera_sample, and
// grad_sampled (B, Nq, Ncam, L, C) for multi_camera_gather (kGather: no weights, no logits).
// grad_levels must come zeroed.
template <typename scalar_t, typename acc_t, bool kGather>
void backward_kernel(const Problem<acc_t>& p, const std::vector<at::Tensor>& feats, const at::Tensor& upstream,
                     std::vector<at::Tensor>& grad_levels, at::Tensor& grad_ref, at::Tensor* grad_logits) {
  const int64_t C = p.channels, E = p.entries(), L = p.levels, BQ = p.batch * p.queries;
  // 1. Projections, weights and taps of every query.
  const QueryTable<acc_t> table(p);
  const int64_t pairs = table.pairs();

  // 2. Feature gradients and per-block partials (d/d alpha, d/d pixel x, d/d pixel y) of every
  // (pair, level): each is written once, by the task of its block.
  const int64_t blocks = (C + kBackwardBlock - 1) / kBackwardBlock;
  std::vector<acc_t> partial_v(blocks * pairs * L * 3);
  acc_t* partial = partial_v.data();
  std::vector<const scalar_t*> level_data;
  std::vector<acc_t*> grad_data;
  for (int64_t l = 0; l < L; ++l) {
    level_data.push_back(feats[l].const_data_ptr<scalar_t>());
    grad_data.push_back(grad_levels[l].mutable_data_ptr<acc_t>());
  }
  const scalar_t* go = upstream.const_data_ptr<scalar_t>();
  cpu::parallel_tasks(blocks * p.batch * p.cams, [&](int64_t task) {
    // Block-major order: the tasks taken one after the other span every camera, so the threads
    // share the (unevenly) visible cameras evenly.
    const int64_t block = task / (p.batch * p.cams), bc = task % (p.batch * p.cams);
    const int64_t cam = bc % p.cams;
    const int64_t c0 = block * kBackwardBlock, nc = std::min(kBackwardBlock, C - c0);
    acc_t g[kBackwardBlock];
    for (int64_t k = table.pair_start[bc]; k < table.pair_start[bc + 1]; ++k) {
      const int64_t bq = table.pair_query[k];
      if (!kGather) {
        for (int64_t c = 0; c < nc; ++c) g[c] = static_cast<acc_t>(go[bq * C + c0 + c]);
      }
      for (int64_t l = 0; l < L; ++l) {
        const int64_t plane = p.heights[l] * p.widths[l];
        const int64_t e = cam * L + l;
        const scalar_t* base = level_data[l] + (bc * C + c0) * plane;
        acc_t* gbase = grad_data[l] + (bc * C + c0) * plane;
        const Bilinear<acc_t> bil = table.taps[k * L + l];  // a copy: the stores below cannot alias it
        if (kGather) {
          const scalar_t* row = go + (bq * E + e) * C + c0;
          for (int64_t c = 0; c < nc; ++c) g[c] = static_cast<acc_t>(row[c]);
        }
        const acc_t alpha = kGather ? acc_t(1) : table.weights[bq * E + e];
        acc_t g_alpha = acc_t(0), g_x = acc_t(0), g_y = acc_t(0);
        // Channel c's contributions to the three sums from its corner values; returns the scale
        // alpha * g of its feature-gradient scatter.
        auto accumulate = [&](const acc_t v[4], int64_t c) {
          acc_t dx, dy;
          if (!kGather) g_alpha += g[c] * camera::interpolate(bil, v);
          camera::interpolate_pixel_grad(bil, v, &dx, &dy);
          const acc_t gs = alpha * g[c];
          g_x += gs * dx;
          g_y += gs * dy;
          return gs;
        };
        if (bil.inside[0] && bil.inside[3]) {  // all four corners inside: no per-channel branches
          const int64_t top = bil.offset[0], bottom = bil.offset[2];
          int64_t c = 0;
#if LIVIP3D_MC_QUAD
          if constexpr (std::is_same_v<scalar_t, float> && std::is_same_v<acc_t, float>) {
            float sums[3];
            c = Quad::backward<!kGather>(bil, base, gbase, plane, nc, alpha, g, sums);
            g_alpha = sums[0];
            g_x = sums[1];
            g_y = sums[2];
          }
#endif
          for (; c < nc; ++c) {
            const scalar_t* pl = base + c * plane;
            const acc_t v[4] = {static_cast<acc_t>(pl[top]), static_cast<acc_t>(pl[top + 1]),
                                static_cast<acc_t>(pl[bottom]), static_cast<acc_t>(pl[bottom + 1])};
            const acc_t gs = accumulate(v, c);
            acc_t* gp = gbase + c * plane;
            gp[top] += bil.weight[0] * gs;
            gp[top + 1] += bil.weight[1] * gs;
            gp[bottom] += bil.weight[2] * gs;
            gp[bottom + 1] += bil.weight[3] * gs;
          }
        } else {
          for (int64_t c = 0; c < nc; ++c) {
            acc_t v[4];
            camera::corner_values(bil, base + c * plane, v);
            const acc_t gs = accumulate(v, c);
            acc_t* gp = gbase + c * plane;
            for (int j = 0; j < 4; ++j) {
              if (bil.inside[j]) gp[bil.offset[j]] += bil.weight[j] * gs;
            }
          }
        }
        acc_t* part = partial + ((block * pairs + k) * L + l) * 3;
        part[0] = g_alpha;
        part[1] = g_x * bil.scale_x;
        part[2] = g_y * bil.scale_y;
      }
    }
  });

  // 3. Logit and reference-point gradients: the partials reduced over blocks in block order.
  acc_t* gref = grad_ref.mutable_data_ptr<acc_t>();
  acc_t* glog = kGather ? nullptr : grad_logits->mutable_data_ptr<acc_t>();
  at::parallel_for(0, BQ, 64, [&](int64_t begin, int64_t end) {
    std::vector<acc_t> sums(E * 3);
    for (int64_t bq = begin; bq < end; ++bq) {
      const int64_t b = bq / p.queries;
      const bool* valid = reinterpret_cast<const bool*>(table.valid.data()) + bq * p.cams;
      std::fill(sums.begin(), sums.end(), acc_t(0));
      for (int64_t cam = 0; cam < p.cams; ++cam) {
        const int64_t k = table.pair_of[bq * p.cams + cam];
        if (k < 0) continue;
        acc_t* s = sums.data() + cam * L * 3;
        for (int64_t block = 0; block < blocks; ++block) {
          const acc_t* part = partial + (block * pairs + k) * L * 3;
          for (int64_t i = 0; i < L * 3; ++i) s[i] += part[i];
        }
      }
      if (!kGather) {
        acc_t* gl = glog + bq * E;
        for (int64_t e = 0; e < E; ++e) gl[e] = sums[e * 3];
        camera::entry_weights_backward(gl, table.weights.data() + bq * E, valid, p.cams, L, p.mode);
      }
      acc_t gpoint[3] = {acc_t(0), acc_t(0), acc_t(0)};
      for (int64_t cam = 0; cam < p.cams; ++cam) {
        if (!valid[cam]) continue;
        acc_t ggx = acc_t(0), ggy = acc_t(0);
        for (int64_t l = 0; l < L; ++l) {
          ggx += sums[(cam * L + l) * 3 + 1];
          ggy += sums[(cam * L + l) * 3 + 2];
        }
        const acc_t* hw = p.image_size + (b * p.cams + cam) * 2;
        camera::project_backward(table.proj[bq * p.cams + cam], p.lidar2img + (b * p.cams + cam) * 16, hw[0], hw[1],
                                 ggx, ggy, gpoint);
      }
      for (int axis = 0; axis < 3; ++axis) gref[bq * 3 + axis] = gpoint[axis] * p.range.extent[axis];
    }
  });
}

// The feature gradients (~190 MB at paper scale) must come zeroed, and getting that many zero bytes
// was most of the backward: fresh pages cost a page fault each, and faulted in one by one from
// inside the scatter's random updates they cost more than the scatter. So all levels share one
// mapping from cpu::MappingPool (runtime.h), reused (zeroed with streaming stores) by the next
// backward of the same size.
std::vector<at::Tensor> zero_level_grads(const std::vector<at::Tensor>& feats, const at::TensorOptions& options) {
  return cpu::pooled_zeros(feats, options);
}

std::vector<at::Tensor> contiguous_levels(at::TensorList mlvl_feats) {
  std::vector<at::Tensor> feats;
  for (const at::Tensor& f : mlvl_feats) feats.push_back(f.contiguous());
  return feats;
}

std::tuple<at::Tensor, at::Tensor> multi_camera_sample_cpu(at::TensorList mlvl_feats,
                                                           const at::Tensor& reference_points,
                                                           const at::Tensor& lidar2img, const at::Tensor& logits,
                                                           at::ArrayRef<double> pc_range,
                                                           const at::Tensor& image_size,
                                                           c10::string_view weight_mode, double eps) {
  const std::string mode_name(weight_mode);
  const camera::WeightMode mode = check_multi_camera_sample(mlvl_feats, reference_points, lidar2img, logits,
                                                            pc_range, image_size, mode_name, eps);
  const std::vector<at::Tensor> feats = contiguous_levels(mlvl_feats);
  const int64_t batch = feats[0].size(0), cams = feats[0].size(1), channels = feats[0].size(2);
  const int64_t queries = reference_points.size(1);
  at::Tensor out = at::empty({batch, queries, channels}, feats[0].options());
  at::Tensor mask = at::empty({batch, queries, cams}, feats[0].options().dtype(at::kBool));
  if (out.numel() == 0 && mask.numel() == 0) return {out, mask};
  const at::ScalarType compute = multi_camera_compute_dtype(mlvl_feats, reference_points, lidar2img, logits);
  dispatch_with_compute(feats[0].scalar_type(), compute, [&]<typename scalar_t, typename acc_t>() {
    const Problem<acc_t> p(feats, reference_points, lidar2img, logits, pc_range, image_size, mode, eps);
    forward_kernel<scalar_t, acc_t>(p, feats, out, mask);
  });
  return {out, mask};
}

std::tuple<std::vector<at::Tensor>, at::Tensor, at::Tensor> multi_camera_sample_backward_cpu(
    const at::Tensor& grad_out_in, at::TensorList mlvl_feats, const at::Tensor& reference_points,
    const at::Tensor& lidar2img, const at::Tensor& logits, at::ArrayRef<double> pc_range,
    const at::Tensor& image_size, c10::string_view weight_mode, double eps) {
  const std::string mode_name(weight_mode);
  const camera::WeightMode mode = check_multi_camera_sample_backward(
      grad_out_in, mlvl_feats, reference_points, lidar2img, logits, pc_range, image_size, mode_name, eps);
  const std::vector<at::Tensor> feats = contiguous_levels(mlvl_feats);
  const at::Tensor grad_out = grad_out_in.contiguous();
  const at::ScalarType compute = multi_camera_compute_dtype(mlvl_feats, reference_points, lidar2img, logits);
  const auto acc_opts = feats[0].options().dtype(compute);
  std::vector<at::Tensor> grad_levels = zero_level_grads(feats, acc_opts);
  at::Tensor grad_ref = at::empty(reference_points.sizes(), acc_opts);
  at::Tensor grad_logits = at::empty(logits.sizes(), acc_opts);
  dispatch_with_compute(feats[0].scalar_type(), compute, [&]<typename scalar_t, typename acc_t>() {
    const Problem<acc_t> p(feats, reference_points, lidar2img, logits, pc_range, image_size, mode, eps);
    backward_kernel<scalar_t, acc_t, false>(p, feats, grad_out, grad_levels, grad_ref, &grad_logits);
  });
  for (at::Tensor& g : grad_levels) g = g.to(feats[0].scalar_type());
  return {grad_levels, grad_ref.to(reference_points.scalar_type()), grad_logits.to(logits.scalar_type())};
}

std::tuple<at::Tensor, at::Tensor> multi_camera_gather_cpu(at::TensorList mlvl_feats,
                                                           const at::Tensor& reference_points,
                                                           const at::Tensor& lidar2img, at::ArrayRef<double> pc_range,
                                                           const at::Tensor& image_size, double eps) {
  check_multi_camera_inputs(mlvl_feats, reference_points, lidar2img, pc_range, image_size, eps);
  const std::vector<at::Tensor> feats = contiguous_levels(mlvl_feats);
  const int64_t batch = feats[0].size(0), cams = feats[0].size(1), channels = feats[0].size(2);
  const int64_t queries = reference_points.size(1), levels = static_cast<int64_t>(feats.size());
  at::Tensor sampled = at::empty({batch, queries, cams, levels, channels}, feats[0].options());
  at::Tensor mask = at::empty({batch, queries, cams}, feats[0].options().dtype(at::kBool));
  if (mask.numel() == 0) return {sampled, mask};
  const at::ScalarType compute = multi_camera_compute_dtype(mlvl_feats, reference_points, lidar2img, at::Tensor());
  dispatch_with_compute(feats[0].scalar_type(), compute, [&]<typename scalar_t, typename acc_t>() {
    const Problem<acc_t> p(feats, reference_points, lidar2img, at::Tensor(), pc_range, image_size,
                           camera::WeightMode::kSoftmax, eps);
    gather_kernel<scalar_t, acc_t>(p, feats, sampled, mask);
  });
  return {sampled, mask};
}

std::tuple<std::vector<at::Tensor>, at::Tensor> multi_camera_gather_backward_cpu(
    const at::Tensor& grad_sampled_in, at::TensorList mlvl_feats, const at::Tensor& reference_points,
    const at::Tensor& lidar2img, at::ArrayRef<double> pc_range, const at::Tensor& image_size, double eps) {
  check_multi_camera_gather_backward(grad_sampled_in, mlvl_feats, reference_points, lidar2img, pc_range, image_size,
                                     eps);
  const std::vector<at::Tensor> feats = contiguous_levels(mlvl_feats);
  const at::Tensor grad_sampled = grad_sampled_in.contiguous();
  const at::ScalarType compute = multi_camera_compute_dtype(mlvl_feats, reference_points, lidar2img, at::Tensor());
  const auto acc_opts = feats[0].options().dtype(compute);
  std::vector<at::Tensor> grad_levels = zero_level_grads(feats, acc_opts);
  at::Tensor grad_ref = at::empty(reference_points.sizes(), acc_opts);
  dispatch_with_compute(feats[0].scalar_type(), compute, [&]<typename scalar_t, typename acc_t>() {
    const Problem<acc_t> p(feats, reference_points, lidar2img, at::Tensor(), pc_range, image_size,
                           camera::WeightMode::kSoftmax, eps);
    backward_kernel<scalar_t, acc_t, true>(p, feats, grad_sampled, grad_levels, grad_ref, nullptr);
  });
  for (at::Tensor& g : grad_levels) g = g.to(feats[0].scalar_type());
  return {grad_levels, grad_ref.to(reference_points.scalar_type())};
}

}  // namespace

TORCH_LIBRARY_IMPL(livip3d, CPU, m) {
  m.impl("multi_camera_sample", &multi_camera_sample_cpu);
  m.impl("_multi_camera_sample_backward", &multi_camera_sample_backward_cpu);
  m.impl("multi_camera_gather", &multi_camera_gather_cpu);
  m.impl("_multi_camera_gather_backward", &multi_camera_gather_backward_cpu);
}

}  // namespace livip3d
