// bev_deformable_attention on the CPU: one fused pass per (b, q, h) computes the bounded offsets,
// the grid, the bilinear border samples of the head's D channels, the attention MLP and the softmax
// over the P points, keeping the P x D samples in a per-thread scratch. The forward's work is cut into
// chunks the threads claim in turn; on a channels-last map a chunk is a run of (b, q, h) tasks, on a
// channel-major (contiguous) map it is one head's queries, whose samples are gathered plane by plane
// in row order (forward_planar) with the same per-sample arithmetic, so both layouts give the same
// bits. The backward recomputes that forward per (b, q, h) and backpropagates analytically; it runs in
// parallel over the (b, h) heads, which own disjoint channels of value, query and the outputs, so the
// value scatter needs no atomics.
// MLP weight gradients are summed per head task and then reduced in task order; the reference_xy
// gradient is kept per head and summed over heads in head order: the result does not depend on the
// thread count. The hot loops live in bev_deformable_attention_impl.h, compiled here twice on x86-64
// with GCC (portable 16-byte vectors, and AVX2 + FMA with 32-byte vectors) and picked at run time.
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>
#include <ATen/ops/zeros_like.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/zeros.h>
#include <torch/library.h>

#include <algorithm>
#include <atomic>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <type_traits>
#include <utility>
#include <vector>

#include "../bev_deformable_attention.h"
#include "../common/bev_math.h"
#include "os_zeros.h"

#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__)
#define LIVIP3D_BEV_X86 1
#include <immintrin.h>
#else
#define LIVIP3D_BEV_X86 0
#endif

namespace livip3d {
namespace {

template <typename acc_t>
struct Sizes {
  int64_t batch, channels, height, width, num_query, num_heads, head_dim, num_points, hidden;
  MapStrides map;  // of value and of its gradient
  acc_t offset_scale, temperature, per_axis_x, per_axis_y;
};

template <typename acc_t>
Sizes<acc_t> sizes_of(const at::Tensor& value, const at::Tensor& offsets, const at::Tensor& w1, int64_t num_heads,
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
// delta columns; ws / wq (hp x dp): the sample and query columns as rows (contiguous over channels).
template <typename acc_t>
struct MlpPacked {
  int64_t hidden, head_dim, hp, dp;
  std::vector<acc_t> ws_t, wq_t, wx, wy, b1, w2, ws, wq;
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
    }
    b2 = b2c.const_data_ptr<acc_t>()[0];
  }
};

// A zero tensor with the sizes and strides of the dense map value, for its gradient (os_zeros.h).
// It starts 512 bytes (mod 4 KiB) after value's address: the backward stores to the gradient and
// loads value at the same offsets, which would otherwise alias in the low 12 address bits
// (neighbours are 0 or +-1 KiB apart mod 4 KiB, channels 128 bytes).
at::Tensor zeros_like_map(const at::Tensor& value, const at::TensorOptions& options) {
  const uintptr_t shift = (reinterpret_cast<uintptr_t>(value.const_data_ptr()) + 512) & 4095;
  return cpu::os_zeros(value.sizes(), value.strides(), options, shift);
}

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
// fallback (the backward: 2 measured best on a 2-core Sapphire Rapids VM, 2026-12-12; the forward,
// whose prefetches are spread over the MLP (LinePrefetch): 4, against 1, 2 and 8).
int64_t bev_ahead(int64_t fallback = 2) {
  static const char* env = std::getenv("LIVIP3D_BEV_AHEAD");
  return env != nullptr ? std::max(0, std::atoi(env)) : fallback;
}

// The portable build of the kernels (16-byte vectors: SSE2 on x86-64, NEON on arm64).
namespace portable {
#define LIVIP3D_BEV_VEC_BYTES 16
#define LIVIP3D_BEV_FMA 0
#include "bev_deformable_attention_impl.h"
#undef LIVIP3D_BEV_FMA
#undef LIVIP3D_BEV_VEC_BYTES
}  // namespace portable

#if LIVIP3D_BEV_X86
// The AVX2 + FMA build (32-byte vectors, explicit fused multiply-adds; no automatic contraction, so
// the sampling arithmetic is the same for every layout of value).
#pragma GCC push_options
#pragma GCC target("avx2,fma")
#pragma GCC optimize("fp-contract=off")
namespace avx2 {
#define LIVIP3D_BEV_VEC_BYTES 32
#define LIVIP3D_BEV_FMA 1
#include "bev_deformable_attention_impl.h"
#undef LIVIP3D_BEV_FMA
#undef LIVIP3D_BEV_VEC_BYTES
}  // namespace avx2
#pragma GCC pop_options
#endif

// Which build runs: AVX2 + FMA where the CPU has both (checked once); LIVIP3D_CPU_ISA=portable in the
// environment forces the portable build (to test it on such a CPU).
bool use_avx2() {
#if LIVIP3D_BEV_X86
  static const bool yes = __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma") &&
                          !(std::getenv("LIVIP3D_CPU_ISA") != nullptr &&
                            std::strcmp(std::getenv("LIVIP3D_CPU_ISA"), "portable") == 0);
  return yes;
#else
  return false;
#endif
}

std::tuple<at::Tensor, at::Tensor> bev_deformable_attention_cpu(
    const at::Tensor& value_in, const at::Tensor& ref_in, const at::Tensor& offsets_in, const at::Tensor& query_in,
    const at::Tensor& w1, const at::Tensor& b1, const at::Tensor& w2, const at::Tensor& b2, int64_t num_heads,
    double offset_scale, double temperature) {
  check_bev_deformable_attention(value_in, ref_in, offsets_in, query_in, w1, b1, w2, b2, num_heads, offset_scale,
                                 temperature);
  const at::Tensor value = bev_map_layout(value_in), ref = ref_in.contiguous(), offsets = offsets_in.contiguous(),
                   query = query_in.contiguous();
  at::Tensor centre = at::empty(query.sizes(), query.options());
  at::Tensor context = at::empty(query.sizes(), query.options());
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, value.scalar_type(), "bev_deformable_attention_cpu", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    const Sizes<acc_t> s = sizes_of<acc_t>(value, offsets, w1, num_heads, offset_scale, temperature);
    const MlpPacked<acc_t> mlp(w1, b1, w2, b2, s.head_dim);
    const scalar_t* pv = value.const_data_ptr<scalar_t>();
    const scalar_t* pr = ref.const_data_ptr<scalar_t>();
    const scalar_t* po = offsets.const_data_ptr<scalar_t>();
    const scalar_t* pq = query.const_data_ptr<scalar_t>();
    scalar_t* out_centre = centre.mutable_data_ptr<scalar_t>();
    scalar_t* out_context = context.mutable_data_ptr<scalar_t>();
    const bool avx2 = use_avx2();
    // Work is cut into chunks that the threads claim one after another (not one equal share each): on
    // a shared machine a thread that loses its core for a while then delays the call by at most a
    // chunk. Chunks: kChunkTasks tasks (b, q, h) on a channels-last map; (b, h, up to kPlanarQueries
    // queries) on a channel-major one (forward_planar).
    constexpr int64_t kChunkTasks = 256, kPlanarQueries = 1024;
    ForwardPlan plan;
    plan.planar = s.map.channel != 1;
    plan.chunk_tasks = kChunkTasks;
    plan.planar_queries = kPlanarQueries;
    plan.query_chunks = (s.num_query + kPlanarQueries - 1) / kPlanarQueries;
    const int64_t total_tasks = s.batch * s.num_query * s.num_heads;
    plan.chunks = plan.planar ? s.batch * s.num_heads * plan.query_chunks : (total_tasks + kChunkTasks - 1) / kChunkTasks;
    plan.max_tasks = plan.planar ? std::min(s.num_query, kPlanarQueries) : std::min(total_tasks, kChunkTasks);
    plan.ahead = bev_ahead(4);
    std::atomic<int64_t> next_chunk{0};
    const int64_t workers = std::max<int64_t>(1, std::min<int64_t>(at::get_num_threads(), plan.chunks));
    at::parallel_for(0, workers, 1, [&](int64_t, int64_t) {
#if LIVIP3D_BEV_X86
      if (avx2) {
        avx2::forward_chunks(s, mlp, pv, pr, po, pq, out_centre, out_context, plan, next_chunk);
        return;
      }
#endif
      portable::forward_chunks(s, mlp, pv, pr, po, pq, out_centre, out_context, plan, next_chunk);
    });
  });
  return {centre, context};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor>
bev_deformable_attention_backward_cpu(const at::Tensor& grad_centre_in, const at::Tensor& grad_context_in,
                                      const at::Tensor& value_in, const at::Tensor& ref_in,
                                      const at::Tensor& offsets_in, const at::Tensor& query_in, const at::Tensor& w1,
                                      const at::Tensor& b1, const at::Tensor& w2, const at::Tensor& b2,
                                      int64_t num_heads, double offset_scale, double temperature) {
  check_bev_deformable_attention_backward(grad_centre_in, grad_context_in, value_in, ref_in, offsets_in, query_in,
                                          w1, b1, w2, b2, num_heads, offset_scale, temperature);
  const at::Tensor value = bev_map_layout(value_in), ref = ref_in.contiguous(), offsets = offsets_in.contiguous(),
                   query = query_in.contiguous(), grad_centre = grad_centre_in.contiguous(),
                   grad_context = grad_context_in.contiguous();
  const auto dtype = value.scalar_type();
  at::Tensor grad_value, grad_ref, grad_offsets, grad_query, grad_w1, grad_b1, grad_w2, grad_b2;
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, dtype, "bev_deformable_attention_backward_cpu", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    const Sizes<acc_t> s = sizes_of<acc_t>(value, offsets, w1, num_heads, offset_scale, temperature);
    const MlpPacked<acc_t> mlp(w1, b1, w2, b2, s.head_dim);
    const auto acc_opts = value.options().dtype(c10::CppTypeToScalarType<acc_t>::value);
    const int64_t hid = s.hidden, width1 = 2 * s.head_dim + 2;
    const int64_t tasks = s.batch * s.num_heads;
    const int64_t mlp_size = hid * width1 + hid + hid + 1;  // gw1, gb1, gw2, gb2
    at::Tensor gv = zeros_like_map(value, acc_opts);  // the strides of value (dense: preserved)
    TORCH_INTERNAL_ASSERT(gv.strides() == value.strides());
    at::Tensor gref_heads = at::zeros({s.batch, s.num_query, s.num_heads, 2}, acc_opts);
    at::Tensor goff = at::empty(offsets.sizes(), acc_opts);
    at::Tensor gq = at::empty(query.sizes(), acc_opts);
    at::Tensor gmlp = at::zeros({tasks, mlp_size}, acc_opts);
    BackwardArgs<scalar_t, acc_t> args;
    args.s = &s;
    args.m = &mlp;
    args.pv = value.const_data_ptr<scalar_t>();
    args.pr = ref.const_data_ptr<scalar_t>();
    args.po = offsets.const_data_ptr<scalar_t>();
    args.pq = query.const_data_ptr<scalar_t>();
    args.pgc = grad_centre.const_data_ptr<scalar_t>();
    args.pgx = grad_context.const_data_ptr<scalar_t>();
    args.pgv = gv.mutable_data_ptr<acc_t>();
    args.pgref = gref_heads.mutable_data_ptr<acc_t>();
    args.pgoff = goff.mutable_data_ptr<acc_t>();
    args.pgq = gq.mutable_data_ptr<acc_t>();
    args.pgmlp = gmlp.mutable_data_ptr<acc_t>();
    args.mlp_size = mlp_size;
    acc_t* pgref = args.pgref;
    acc_t* pgmlp = args.pgmlp;
    const bool avx2 = use_avx2();
    at::parallel_for(0, tasks, 1, [&](int64_t begin, int64_t end) {
#if LIVIP3D_BEV_X86
      if (avx2) {
        avx2::backward_range(args, begin, end);
        return;
      }
#endif
      portable::backward_range(args, begin, end);
    });
    // Deterministic reductions: reference_xy over heads in head order, MLP grads in task order.
    at::Tensor gref = at::empty({s.batch, s.num_query, 2}, acc_opts);
    acc_t* pgr = gref.mutable_data_ptr<acc_t>();
    for (int64_t bq = 0; bq < s.batch * s.num_query; ++bq) {
      for (int c = 0; c < 2; ++c) {
        acc_t sum = acc_t(0);
        for (int64_t h = 0; h < s.num_heads; ++h) sum += pgref[(bq * s.num_heads + h) * 2 + c];
        pgr[bq * 2 + c] = sum;
      }
    }
    at::Tensor total = at::zeros({mlp_size}, acc_opts);
    acc_t* pt = total.mutable_data_ptr<acc_t>();
    for (int64_t task = 0; task < tasks; ++task) {
      for (int64_t i = 0; i < mlp_size; ++i) pt[i] += pgmlp[task * mlp_size + i];
    }
    grad_value = gv.to(dtype);
    grad_ref = gref.to(dtype);
    grad_offsets = goff.to(dtype);
    grad_query = gq.to(dtype);
    grad_w1 = total.narrow(0, 0, hid * width1).reshape({hid, width1}).to(dtype).clone();
    grad_b1 = total.narrow(0, hid * width1, hid).to(dtype).clone();
    grad_w2 = total.narrow(0, hid * width1 + hid, hid).reshape({1, hid}).to(dtype).clone();
    grad_b2 = total.narrow(0, hid * width1 + 2 * hid, 1).to(dtype).clone();
  });
  return {grad_value, grad_ref, grad_offsets, grad_query, grad_w1, grad_b1, grad_w2, grad_b2};
}

}  // namespace

TORCH_LIBRARY_IMPL(livip3d, CPU, m) {
  m.impl("bev_deformable_attention", &bev_deformable_attention_cpu);
  m.impl("_bev_deformable_attention_backward", &bev_deformable_attention_backward_cpu);
}

}  // namespace livip3d
