// bev_deformable_attention on the CPU: one fused pass per (b, q, h) computes the bounded offsets,
// the grid, the bilinear border samples of the head's D channels, the attention MLP and the softmax
// over the P points, keeping the P x D samples in a per-thread scratch. The backward recomputes that
// forward per (b, q, h) and backpropagates analytically; it runs in parallel over the (b, h) heads,
// which own disjoint channels of value, query and the outputs, so the value scatter needs no atomics.
// MLP weight gradients are summed per head task and then reduced in task order; the reference_xy
// gradient is kept per head and summed over heads in head order: the result does not depend on the
// thread count.
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <cstring>
#include <type_traits>
#include <utility>
#include <vector>

#include "../bev_deformable_attention.h"
#include "../common/bev_math.h"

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

// The MLP parameters in opmath, contiguous.
template <typename acc_t>
struct Mlp {
  at::Tensor w1, w1t, b1, w2, b2;
  const acc_t *pw1, *pw1t, *pb1, *pw2;
  acc_t b2v;
  Mlp(const at::Tensor& w1_in, const at::Tensor& b1_in, const at::Tensor& w2_in, const at::Tensor& b2_in) {
    const auto t = c10::CppTypeToScalarType<acc_t>::value;
    w1 = w1_in.to(t).contiguous();
    w1t = w1.t().contiguous();
    b1 = b1_in.to(t).contiguous();
    w2 = w2_in.to(t).contiguous();
    b2 = b2_in.to(t).contiguous();
    pw1 = w1.const_data_ptr<acc_t>();
    pw1t = w1t.const_data_ptr<acc_t>();
    pb1 = b1.const_data_ptr<acc_t>();
    pw2 = w2.const_data_ptr<acc_t>();
    b2v = b2.const_data_ptr<acc_t>()[0];
  }
};

// Per-thread scratch of one (b, q, h): everything the backward needs of the forward.
template <typename acc_t>
struct Scratch {
  std::vector<acc_t> query, base, samples, pre, weights, tx, ty, dx, dy, gux, guy;
  std::vector<bev::Bilinear<acc_t>> points;
  bev::Bilinear<acc_t> centre;
  acc_t cx, cy;
  explicit Scratch(const Sizes<acc_t>& s)
      : query(s.head_dim), base(s.hidden), samples(s.num_points * s.head_dim), pre(s.num_points * s.hidden),
        weights(s.num_points), tx(s.num_points), ty(s.num_points), dx(s.num_points), dy(s.num_points),
        gux(s.num_points), guy(s.num_points), points(s.num_points) {}
};

// 16-byte vectors (GCC / Clang vector extension; SSE2 / NEON, the baseline of x86-64 and arm64):
// accumulators that stay in registers across the reduction loops below, where a plain loop would
// load and store its output every iteration.
template <typename T>
struct Simd {
  typedef T Vec __attribute__((vector_size(16)));
  static constexpr int64_t kWidth = 16 / sizeof(T);
  static Vec load(const T* p) {
    Vec v;
    std::memcpy(&v, p, sizeof(Vec));
    return v;
  }
  static void store(T* p, Vec v) { std::memcpy(p, &v, sizeof(Vec)); }
};

// The D channels of one head at one bilinear sample: out[d] = sum over the valid neighbours k (in
// order) of weight[k] * value, the order of bev::sample_channel. vh points at the head's first
// channel; with a unit channel stride (channels-last) the channels are contiguous and vectorized.
template <typename scalar_t, typename acc_t>
void sample_head(const bev::Bilinear<acc_t>& bil, const scalar_t* vh, int64_t channel_stride, int64_t d_n,
                 acc_t* out) {
  int64_t d0 = 0;
  if constexpr (std::is_same_v<scalar_t, acc_t>) {
    using V = Simd<acc_t>;
    if (channel_stride == 1) {
      for (; d0 + V::kWidth <= d_n; d0 += V::kWidth) {
        typename V::Vec acc = {};
        for (int k = 0; k < 4; ++k) {
          if (bil.valid[k]) acc += bil.weight[k] * V::load(vh + bil.offset[k] + d0);
        }
        V::store(out + d0, acc);
      }
    }
  }
  for (int64_t d = d0; d < d_n; ++d) out[d] = bev::sample_channel(bil, vh + d * channel_stride);
}

// bev::mlp_query_part, kWidth hidden units at a time in registers (same order per unit).
template <typename acc_t>
void mlp_query_part_cpu(const acc_t* w1t, const acc_t* b1, const acc_t* query, int64_t head_dim, int64_t hidden,
                        acc_t* base) {
  using V = Simd<acc_t>;
  const acc_t* rows = w1t + head_dim * hidden;
  int64_t j0 = 0;
  for (; j0 + V::kWidth <= hidden; j0 += V::kWidth) {
    typename V::Vec a = V::load(b1 + j0);
    for (int64_t d = 0; d < head_dim; ++d) a += V::load(rows + d * hidden + j0) * query[d];
    V::store(base + j0, a);
  }
  for (int64_t j = j0; j < hidden; ++j) {
    acc_t a = b1[j];
    for (int64_t d = 0; d < head_dim; ++d) a += rows[d * hidden + j] * query[d];
    base[j] = a;
  }
}

// bev::mlp_logit with the pre-activations of kWidth hidden units at a time held in registers (same
// summation order per unit, so the same bits).
template <typename acc_t>
acc_t mlp_logit_cpu(const acc_t* w1t, const acc_t* base, const acc_t* w2, acc_t b2, const acc_t* sample, acc_t dx,
                    acc_t dy, int64_t head_dim, int64_t hidden, acc_t* pre) {
  using V = Simd<acc_t>;
  const acc_t* cx = w1t + 2 * head_dim * hidden;
  const acc_t* cy = cx + hidden;
  constexpr int64_t kBlock = 4 * V::kWidth;  // hidden units per pass: 4 registers
  int64_t j0 = 0;
  for (; j0 + kBlock <= hidden; j0 += kBlock) {
    typename V::Vec a[4];
    for (int r = 0; r < 4; ++r) a[r] = V::load(base + j0 + r * V::kWidth);
    for (int64_t d = 0; d < head_dim; ++d) {
      const acc_t v = sample[d];
      const acc_t* row = w1t + d * hidden + j0;
      for (int r = 0; r < 4; ++r) a[r] += V::load(row + r * V::kWidth) * v;
    }
    for (int r = 0; r < 4; ++r) a[r] += V::load(cx + j0 + r * V::kWidth) * dx;
    for (int r = 0; r < 4; ++r) a[r] += V::load(cy + j0 + r * V::kWidth) * dy;
    for (int r = 0; r < 4; ++r) V::store(pre + j0 + r * V::kWidth, a[r]);
  }
  for (int64_t j = j0; j < hidden; ++j) {
    acc_t a = base[j];
    for (int64_t d = 0; d < head_dim; ++d) a += w1t[d * hidden + j] * sample[d];
    a += cx[j] * dx;
    a += cy[j] * dy;
    pre[j] = a;
  }
  acc_t logit = b2;
  for (int64_t j = 0; j < hidden; ++j) logit += w2[j] * (pre[j] > acc_t(0) ? pre[j] : acc_t(0));
  return logit;
}

// Asks the cache for the value lines a bilinear sample of the head's D channels will read.
template <typename scalar_t, typename acc_t>
void prefetch_sample(const bev::Bilinear<acc_t>& bil, const scalar_t* vh, int64_t channel_stride, int64_t d_n) {
  constexpr int64_t kLine = 64 / sizeof(scalar_t);
  for (int c = 0; c < 4; ++c) {
    if (!bil.valid[c]) continue;
    const scalar_t* src = vh + bil.offset[c];
    if (channel_stride == 1) {
      for (int64_t d = 0; d < d_n; d += kLine) __builtin_prefetch(src + d);
      __builtin_prefetch(src + d_n - 1);
    } else {
      for (int64_t d = 0; d < d_n; ++d) __builtin_prefetch(src + d * channel_stride);
    }
  }
}

// First half of the forward of one (b, q, h): the sampling locations (centre and P points) and
// their deltas, and a prefetch of the value they read. It runs one task ahead of head_finish so
// the gathers of the next task overlap the MLP of this one: the op is bound by memory latency.
template <typename scalar_t, typename acc_t>
void head_locate(const Sizes<acc_t>& s, const scalar_t* value, const scalar_t* ref, const scalar_t* offsets, int64_t b,
                 int64_t q, int64_t h, Scratch<acc_t>& k) {
  const acc_t limit = bev::grid_clamp_limit<acc_t>();
  const int64_t d_n = s.head_dim, p_n = s.num_points;
  const scalar_t* r = ref + (b * s.num_query + q) * 2;
  const scalar_t* vh = value + b * s.map.batch + h * d_n * s.map.channel;
  k.cx = acc_t(2) * static_cast<acc_t>(r[0]) - acc_t(1);
  k.cy = acc_t(2) * static_cast<acc_t>(r[1]) - acc_t(1);
  k.centre = bev::bilinear_border(bev::clamp(k.cx, -limit, limit), bev::clamp(k.cy, -limit, limit), s.height,
                                  s.width, s.map.row, s.map.col);
  prefetch_sample(k.centre, vh, s.map.channel, d_n);
  const scalar_t* off = offsets + ((b * s.num_query + q) * s.num_heads + h) * p_n * 2;
  for (int64_t p = 0; p < p_n; ++p) {
    k.dx[p] = bev::bounded_offset(static_cast<acc_t>(off[2 * p]), s.offset_scale, s.per_axis_x, &k.tx[p]);
    k.dy[p] = bev::bounded_offset(static_cast<acc_t>(off[2 * p + 1]), s.offset_scale, s.per_axis_y, &k.ty[p]);
    k.gux[p] = k.cx + k.dx[p];
    k.guy[p] = k.cy + k.dy[p];
    k.points[p] = bev::bilinear_border(bev::clamp(k.gux[p], -limit, limit), bev::clamp(k.guy[p], -limit, limit),
                                       s.height, s.width, s.map.row, s.map.col);
    prefetch_sample(k.points[p], vh, s.map.channel, d_n);
  }
}

// Second half: the P samples, the MLP pre-activations and the softmax weights.
template <typename scalar_t, typename acc_t>
void head_finish(const Sizes<acc_t>& s, const Mlp<acc_t>& mlp, const scalar_t* value, const scalar_t* query,
                 int64_t b, int64_t q, int64_t h, Scratch<acc_t>& k) {
  const int64_t d_n = s.head_dim, p_n = s.num_points;
  const scalar_t* qh = query + (b * s.num_query + q) * s.channels + h * d_n;
  for (int64_t d = 0; d < d_n; ++d) k.query[d] = static_cast<acc_t>(qh[d]);
  mlp_query_part_cpu(mlp.pw1t, mlp.pb1, k.query.data(), d_n, s.hidden, k.base.data());
  const scalar_t* vh = value + b * s.map.batch + h * d_n * s.map.channel;
  for (int64_t p = 0; p < p_n; ++p) {
    acc_t* sp = k.samples.data() + p * d_n;
    sample_head(k.points[p], vh, s.map.channel, d_n, sp);
    k.weights[p] = mlp_logit_cpu(mlp.pw1t, k.base.data(), mlp.pw2, mlp.b2v, sp, k.dx[p], k.dy[p], d_n, s.hidden,
                                  k.pre.data() + p * s.hidden);
  }
  bev::softmax_t(k.weights.data(), p_n, s.temperature);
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
    const Mlp<acc_t> mlp(w1, b1, w2, b2);
    const scalar_t* pv = value.const_data_ptr<scalar_t>();
    const scalar_t* pr = ref.const_data_ptr<scalar_t>();
    const scalar_t* po = offsets.const_data_ptr<scalar_t>();
    const scalar_t* pq = query.const_data_ptr<scalar_t>();
    scalar_t* out_centre = centre.mutable_data_ptr<scalar_t>();
    scalar_t* out_context = context.mutable_data_ptr<scalar_t>();
    const int64_t d_n = s.head_dim;
    at::parallel_for(0, s.batch * s.num_query, 8, [&](int64_t begin, int64_t end) {
      Scratch<acc_t> now(s), next(s);
      std::vector<acc_t> centre_sample(d_n);
      const int64_t first = begin * s.num_heads, last = end * s.num_heads;  // tasks (b, q, h)
      auto locate = [&](int64_t t, Scratch<acc_t>& k) {
        const int64_t bq = t / s.num_heads;
        head_locate(s, pv, pr, po, bq / s.num_query, bq % s.num_query, t % s.num_heads, k);
      };
      if (first < last) locate(first, next);
      for (int64_t t = first; t < last; ++t) {
        std::swap(now, next);
        if (t + 1 < last) locate(t + 1, next);
        const Scratch<acc_t>& k = now;
        const int64_t bq = t / s.num_heads, b = bq / s.num_query, q = bq % s.num_query, h = t % s.num_heads;
        head_finish(s, mlp, pv, pq, b, q, h, now);
        sample_head(k.centre, pv + b * s.map.batch + h * d_n * s.map.channel, s.map.channel, d_n,
                    centre_sample.data());
        scalar_t* oc = out_centre + bq * s.channels + h * d_n;
        scalar_t* ox = out_context + bq * s.channels + h * d_n;
        for (int64_t d = 0; d < d_n; ++d) {
          oc[d] = static_cast<scalar_t>(centre_sample[d]);
          acc_t sum = acc_t(0);
          for (int64_t p = 0; p < s.num_points; ++p) sum += k.weights[p] * k.samples[p * d_n + d];
          ox[d] = static_cast<scalar_t>(sum);
        }
      }
    });
  });
  return {centre, context};
}

// Backward of one bilinear sample of the head's D channels: scatters grads[d] * weight into the value
// gradient and returns d(loss)/d(normalized grid) (zero along an axis where the border clamp
// is active).
template <typename scalar_t, typename acc_t>
void sample_backward(const bev::Bilinear<acc_t>& bil, const scalar_t* vh, acc_t* gvh, const acc_t* grads,
                     int64_t d_n, int64_t channel_stride, acc_t* ggx, acc_t* ggy) {
  acc_t gix = acc_t(0), giy = acc_t(0);
  for (int c = 0; c < 4; ++c) {
    if (!bil.valid[c]) continue;
    acc_t* gp = gvh + bil.offset[c];
    const acc_t w = bil.weight[c];
    for (int64_t d = 0; d < d_n; ++d) gp[d * channel_stride] += w * grads[d];
  }
  for (int64_t d = 0; d < d_n; ++d) {
    bev::sample_channel_pixel_grad(bil, vh + d * channel_stride, grads[d], &gix, &giy);
  }
  *ggx = gix * bil.ax.grad_mult;
  *ggy = giy * bil.ay.grad_mult;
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
    const Mlp<acc_t> mlp(w1, b1, w2, b2);
    const auto acc_opts = value.options().dtype(c10::CppTypeToScalarType<acc_t>::value);
    const int64_t d_n = s.head_dim, p_n = s.num_points, hid = s.hidden, width1 = 2 * d_n + 2;
    const int64_t tasks = s.batch * s.num_heads;
    const int64_t mlp_size = hid * width1 + hid + hid + 1;  // gw1, gb1, gw2, gb2
    at::Tensor gv = at::zeros_like(value, acc_opts);  // the strides of value (dense: preserved)
    TORCH_INTERNAL_ASSERT(gv.strides() == value.strides());
    at::Tensor gref_heads = at::zeros({s.batch, s.num_query, s.num_heads, 2}, acc_opts);
    at::Tensor goff = at::empty(offsets.sizes(), acc_opts);
    at::Tensor gq = at::empty(query.sizes(), acc_opts);
    at::Tensor gmlp = at::zeros({tasks, mlp_size}, acc_opts);
    const scalar_t* pv = value.const_data_ptr<scalar_t>();
    const scalar_t* pr = ref.const_data_ptr<scalar_t>();
    const scalar_t* po = offsets.const_data_ptr<scalar_t>();
    const scalar_t* pq = query.const_data_ptr<scalar_t>();
    const scalar_t* pgc = grad_centre.const_data_ptr<scalar_t>();
    const scalar_t* pgx = grad_context.const_data_ptr<scalar_t>();
    acc_t* pgv = gv.mutable_data_ptr<acc_t>();
    acc_t* pgref = gref_heads.mutable_data_ptr<acc_t>();
    acc_t* pgoff = goff.mutable_data_ptr<acc_t>();
    acc_t* pgq = gq.mutable_data_ptr<acc_t>();
    acc_t* pgmlp = gmlp.mutable_data_ptr<acc_t>();
    const acc_t limit = bev::grid_clamp_limit<acc_t>();
    at::parallel_for(0, tasks, 1, [&](int64_t begin, int64_t end) {
      Scratch<acc_t> k(s), next(s);
      std::vector<acc_t> gs(p_n * d_n), gctx(d_n), gcen(d_n), gqh(d_n), gw(p_n);
      for (int64_t task = begin; task < end; ++task) {
        const int64_t b = task / s.num_heads, h = task % s.num_heads;
        acc_t* gw1 = pgmlp + task * mlp_size;
        acc_t* gb1 = gw1 + hid * width1;
        acc_t* gw2 = gb1 + hid;
        acc_t* gb2 = gw2 + hid;
        const scalar_t* vh = pv + b * s.map.batch + h * d_n * s.map.channel;
        acc_t* gvh = pgv + b * s.map.batch + h * d_n * s.map.channel;
        if (s.num_query > 0) head_locate(s, pv, pr, po, b, 0, h, next);
        for (int64_t q = 0; q < s.num_query; ++q) {
          std::swap(k, next);
          if (q + 1 < s.num_query) head_locate(s, pv, pr, po, b, q + 1, h, next);
          head_finish(s, mlp, pv, pq, b, q, h, k);
          const int64_t row = (b * s.num_query + q) * s.channels + h * d_n;
          for (int64_t d = 0; d < d_n; ++d) {
            gctx[d] = static_cast<acc_t>(pgx[row + d]);
            gcen[d] = static_cast<acc_t>(pgc[row + d]);
            gqh[d] = acc_t(0);
          }
          // Weighted sum: d/d(weight) and the direct part of d/d(sample).
          acc_t dot = acc_t(0);
          for (int64_t p = 0; p < p_n; ++p) {
            acc_t g = acc_t(0);
            for (int64_t d = 0; d < d_n; ++d) {
              g += gctx[d] * k.samples[p * d_n + d];
              gs[p * d_n + d] = k.weights[p] * gctx[d];
            }
            gw[p] = g;
            dot += k.weights[p] * g;
          }
          acc_t gcx = acc_t(0), gcy = acc_t(0);
          acc_t* goff_h = pgoff + ((b * s.num_query + q) * s.num_heads + h) * p_n * 2;
          for (int64_t p = 0; p < p_n; ++p) {
            // Softmax of logit / T, then the MLP.
            const acc_t glogit = k.weights[p] * (gw[p] - dot) / s.temperature;
            *gb2 += glogit;
            acc_t* gsp = gs.data() + p * d_n;
            const acc_t* sp = k.samples.data() + p * d_n;
            const acc_t* pre = k.pre.data() + p * hid;
            acc_t gdx = acc_t(0), gdy = acc_t(0);
            for (int64_t j = 0; j < hid; ++j) {
              if (!(pre[j] > acc_t(0))) continue;
              gw2[j] += glogit * pre[j];
              const acc_t gp = glogit * mlp.pw2[j];
              gb1[j] += gp;
              const acc_t* w1r = mlp.pw1 + j * width1;
              acc_t* gw1r = gw1 + j * width1;
              for (int64_t d = 0; d < d_n; ++d) {
                gw1r[d] += gp * sp[d];
                gw1r[d_n + d] += gp * k.query[d];
                gsp[d] += gp * w1r[d];
                gqh[d] += gp * w1r[d_n + d];
              }
              gw1r[2 * d_n] += gp * k.dx[p];
              gw1r[2 * d_n + 1] += gp * k.dy[p];
              gdx += gp * w1r[2 * d_n];
              gdy += gp * w1r[2 * d_n + 1];
            }
            // The sample: value scatter and the grid, through the grid clamp.
            acc_t ggx, ggy;
            sample_backward(k.points[p], vh, gvh, gsp, d_n, s.map.channel, &ggx, &ggy);
            if (!bev::clamp_passes(k.gux[p], -limit, limit)) ggx = acc_t(0);
            if (!bev::clamp_passes(k.guy[p], -limit, limit)) ggy = acc_t(0);
            gcx += ggx;
            gcy += ggy;
            gdx += ggx;
            gdy += ggy;
            // delta = (tanh(raw) * scale) * per_axis.
            goff_h[2 * p] = ((gdx * s.per_axis_x) * s.offset_scale) * (acc_t(1) - k.tx[p] * k.tx[p]);
            goff_h[2 * p + 1] = ((gdy * s.per_axis_y) * s.offset_scale) * (acc_t(1) - k.ty[p] * k.ty[p]);
          }
          acc_t ggx, ggy;
          sample_backward(k.centre, vh, gvh, gcen.data(), d_n, s.map.channel, &ggx, &ggy);
          if (bev::clamp_passes(k.cx, -limit, limit)) gcx += ggx;
          if (bev::clamp_passes(k.cy, -limit, limit)) gcy += ggy;
          acc_t* gr = pgref + ((b * s.num_query + q) * s.num_heads + h) * 2;
          gr[0] = acc_t(2) * gcx;
          gr[1] = acc_t(2) * gcy;
          for (int64_t d = 0; d < d_n; ++d) pgq[row + d] = gqh[d];
        }
      }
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
