// bev_deformable_attention on the CPU, the host side: argument checks, the work plan, the dispatch
// to the kernels of the instruction set the CPU has, and the backward's deterministic reductions.
//
// One fused pass per (b, q, h) computes the bounded offsets, the grid, the bilinear border samples
// of the head's D channels, the attention MLP and the softmax over the P points, keeping the P x D
// samples in a per-thread scratch. The forward's work is cut into chunks the threads claim in turn
// (cpu::parallel_workers); on a channels-last map a chunk is a run of (b, q, h) tasks, on a
// channel-major (contiguous) map it is one head's queries, whose samples are gathered plane by plane
// in row order with the same per-sample arithmetic, so both layouts give the same bits. The backward
// recomputes that forward per (b, q, h) and backpropagates analytically; it runs in parallel over the
// (b, h) heads, which own disjoint channels of value, query and the outputs, so the value scatter
// needs no atomics. MLP weight gradients are summed per head task and then reduced in task order; the
// reference_xy gradient is kept per head and summed over heads in head order: the result does not
// depend on the thread count.
//
// The kernels (bev_deformable_attention/: simd.h, mlp.h, prefetch.h, task.h, forward.h, backward.h)
// are compiled twice: a portable build (16-byte vectors: SSE2 / NEON,
// bev_deformable_attention_portable.cpp) and, on x86-64 with GCC, an AVX2 + FMA build (32-byte
// vectors, bev_deformable_attention_avx2.cpp); use_avx2() picks one at run time. Every shape and
// dtype takes the same code on the CPU (no shape-specific fast path, unlike the CUDA kernels).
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
#include "bev_deformable_attention/plan.h"
#include "runtime.h"

namespace livip3d {
namespace bev_cpu {
namespace {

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
    cpu::parallel_workers(plan.chunks, [&](cpu::TaskQueue& chunks) {
#if LIVIP3D_BEV_X86
      if (avx2) {
        avx2::forward_chunks(s, mlp, pv, pr, po, pq, out_centre, out_context, plan, chunks);
        return;
      }
#endif
      portable::forward_chunks(s, mlp, pv, pr, po, pq, out_centre, out_context, plan, chunks);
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
    at::Tensor gv = cpu::zeros_like_map(value, acc_opts);  // the strides of value (dense: preserved)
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

}  // namespace bev_cpu
}  // namespace livip3d
