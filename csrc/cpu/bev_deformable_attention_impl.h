// The hot loops of bev_deformable_attention on the CPU, written once over GCC / Clang vector
// extension types of LIVIP3D_BEV_VEC_BYTES bytes and included once per instruction set by
// bev_deformable_attention_kernel.cpp (no include guard on purpose): a portable build (16-byte
// vectors: SSE2 / NEON) and, on x86-64 with GCC, an AVX2 + FMA build (32-byte vectors) chosen at run
// time. LIVIP3D_BEV_FMA selects explicit fused multiply-adds (the including file turns automatic
// contraction off, so every rounding below is the one written). Everything the including file
// declares before it (Sizes, MlpPacked, the bev:: math) is used from here; this file includes nothing.
//
// Layouts (MlpPacked): the hidden units are padded to hp (a multiple of 64 bytes) and the head's
// channels to dp; the padding weights are zero and the padding units' ReLU is masked to 0 (live),
// so they contribute nothing, even where an infinite sample makes their pre-activation NaN.

template <typename T>
struct Vecs {
  typedef T Vec __attribute__((vector_size(LIVIP3D_BEV_VEC_BYTES)));
  static constexpr int64_t kWidth = LIVIP3D_BEV_VEC_BYTES / static_cast<int64_t>(sizeof(T));
  static inline Vec load(const T* p) {
    Vec v;
    std::memcpy(&v, p, sizeof(Vec));
    return v;
  }
  static inline void store(T* p, Vec v) { std::memcpy(p, &v, sizeof(Vec)); }
  static inline Vec splat(T x) { return x - Vec{}; }  // x - 0 is x (also -0 and NaN)
  // bev::relu lane by lane: NaN passes (as torch.relu), -0 and every other v <= 0 give +0.
  static inline Vec relu(Vec v) { return v <= Vec{} ? Vec{} : v; }
  // relu of a hidden unit's lanes, 0 where live is 0 (MlpPacked's padding units).
  static inline Vec relu_live(Vec v, Vec live) { return (v <= Vec{}) | (live == Vec{}) ? Vec{} : v; }
  // a * b + c
  static inline Vec madd(Vec a, Vec b, Vec c) {
#if LIVIP3D_BEV_FMA && LIVIP3D_BEV_VEC_BYTES == 64
    if constexpr (std::is_same_v<T, float>) {
      return reinterpret_cast<Vec>(_mm512_fmadd_ps(reinterpret_cast<__m512>(a), reinterpret_cast<__m512>(b),
                                                   reinterpret_cast<__m512>(c)));
    } else {
      return reinterpret_cast<Vec>(_mm512_fmadd_pd(reinterpret_cast<__m512d>(a), reinterpret_cast<__m512d>(b),
                                                   reinterpret_cast<__m512d>(c)));
    }
#elif LIVIP3D_BEV_FMA && LIVIP3D_BEV_VEC_BYTES == 32
    if constexpr (std::is_same_v<T, float>) {
      return reinterpret_cast<Vec>(_mm256_fmadd_ps(reinterpret_cast<__m256>(a), reinterpret_cast<__m256>(b),
                                                   reinterpret_cast<__m256>(c)));
    } else {
      return reinterpret_cast<Vec>(_mm256_fmadd_pd(reinterpret_cast<__m256d>(a), reinterpret_cast<__m256d>(b),
                                                   reinterpret_cast<__m256d>(c)));
    }
#else
    return a * b + c;
#endif
  }
  static inline T hsum(Vec v) {
    T s = v[0];
    for (int64_t i = 1; i < kWidth; ++i) s += v[i];
    return s;
  }
};

// Scalar a * b + c with the rounding of Vecs::madd (one rounding where FMA is used).
template <typename T>
inline T madd1(T a, T b, T c) {
#if LIVIP3D_BEV_FMA
  if constexpr (std::is_same_v<T, float>) {
    return __builtin_fmaf(a, b, c);
  } else {
    return __builtin_fma(a, b, c);
  }
#else
  return a * b + c;
#endif
}

// Vectors per pass over the hidden units (or channels): the most, up to kMaxPass, that divide n / W.
template <typename T>
inline int pass_vectors(int64_t n) {
  constexpr int kMaxPass = LIVIP3D_BEV_VEC_BYTES >= 64 ? 4 : 2;
  const int64_t v = n / Vecs<T>::kWidth;
  for (int r = kMaxPass; r > 1; r /= 2) {
    if (v % r == 0) return r;
  }
  return 1;
}

// tanh in the precision of acc_t (float: tanhf, not the double function).
template <typename acc_t>
inline acc_t tanh_acc(acc_t x) {
  return std::tanh(x);
}

// tanh of n floats, computed in double precision W / 2 at a time: 1 - 2 / (exp(2|x|) + 1) with the
// sign of x, |x| capped at 10 (tanh is 1 in float beyond 9.1), exp(y) = 2^k * exp(r) with
// |r| <= ln 2 / 2 and a degree-11 Taylor polynomial (relative error < 1e-14), and the series
// x - x^3 / 3 + 2 x^5 / 15 below |x| = 1e-3, where the subtraction would cancel; error well under
// the final rounding to float (libm's tanhf took a fifth of the forward).
inline void tanh_floats(const float* x, float* out, int64_t n) {
  typedef double Vd __attribute__((vector_size(LIVIP3D_BEV_VEC_BYTES)));
  typedef int64_t Vl __attribute__((vector_size(LIVIP3D_BEV_VEC_BYTES)));
  constexpr int64_t kW = LIVIP3D_BEV_VEC_BYTES / 8;
  const Vd zero = {}, one = 1.0 - zero, cap = 10.0 - zero, small = 1e-3 - zero;
  const Vd magic = 6755399441055744.0 - zero;  // 1.5 * 2^52: adding it rounds to an integer
  for (int64_t i0 = 0; i0 < n; i0 += kW) {
    Vd v = {};
    for (int64_t i = 0; i < kW && i0 + i < n; ++i) v[i] = static_cast<double>(x[i0 + i]);
    Vd a = v < zero ? -v : v;
    a = a > cap ? cap : a;
    const Vd y = a * 2.0;
    const Vd kd = y * 1.4426950408889634 + magic;
    const Vd k = kd - magic;
    const Vd r = (y - k * 0.693147180369123816490) - k * 1.90821492927058770002e-10;
    Vd p = 1.0 / 39916800.0 - zero;
    p = p * r + 1.0 / 3628800.0;
    p = p * r + 1.0 / 362880.0;
    p = p * r + 1.0 / 40320.0;
    p = p * r + 1.0 / 5040.0;
    p = p * r + 1.0 / 720.0;
    p = p * r + 1.0 / 120.0;
    p = p * r + 1.0 / 24.0;
    p = p * r + 1.0 / 6.0;
    p = p * r + 0.5;
    p = p * r + 1.0;
    p = p * r + 1.0;
    const Vl ki = reinterpret_cast<Vl>(kd) - reinterpret_cast<Vl>(magic);
    const Vd e = p * reinterpret_cast<Vd>((ki + 1023) << 52);
    Vd t = one - 2.0 / (e + one);
    const Vd a2 = a * a;
    const Vd series = a * (one + a2 * (a2 * (2.0 / 15.0) - 1.0 / 3.0));
    t = a < small ? series : t;
    t = v < zero ? -t : t;
    for (int64_t i = 0; i < kW && i0 + i < n; ++i) out[i0 + i] = static_cast<float>(t[i]);
  }
}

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

// Calls fn(line) for the value lines a bilinear sample of the head's D channels touches: every
// 64-byte line of the d_n contiguous channels (channels-last) or one address per channel plane,
// at each valid neighbour (a line two neighbours share comes twice).
template <typename T, typename acc_t, typename Fn>
inline void for_each_sample_line(const bev::Bilinear<acc_t>& bil, const T* vh, int64_t channel_stride, int64_t d_n,
                                 Fn&& fn) {
  for (int c = 0; c < 4; ++c) {
    if (!bil.valid[c]) continue;
    const T* src = vh + bil.offset[c];
    if (channel_stride == 1) {
      const uintptr_t last = reinterpret_cast<uintptr_t>(src + d_n - 1);
      for (uintptr_t a = reinterpret_cast<uintptr_t>(src) & ~uintptr_t(63); a <= last; a += 64) {
        fn(reinterpret_cast<const char*>(a));
      }
    } else {
      for (int64_t d = 0; d < d_n; ++d) fn(reinterpret_cast<const char*>(src + d * channel_stride));
    }
  }
}

// Asks the cache for the value lines a bilinear sample will read (and, in the backward, with
// write intent for the value-gradient lines it will update).
template <typename T, typename acc_t>
inline void prefetch_sample(const bev::Bilinear<acc_t>& bil, const T* vh, int64_t channel_stride, int64_t d_n) {
  for_each_sample_line(bil, vh, channel_stride, d_n, [](const char* line) { __builtin_prefetch(line); });
}

template <typename T, typename acc_t>
inline void prefetch_sample_write(const bev::Bilinear<acc_t>& bil, T* gh, int64_t channel_stride, int64_t d_n) {
  for_each_sample_line(bil, gh, channel_stride, d_n, [](const char* line) { __builtin_prefetch(line, 1); });
}

// The value lines of one task's samples (channels-last map), issued one per tick() during the MLP
// of an earlier task instead of all at once: a burst of ~40 prefetches fills the core's line fill
// buffers and the pipeline then stalls on the prefetches behind them (profiled: the time sat on the
// sample loads, and ahead 0 and ahead 8 measured the same), while one per MLP step lets the compute
// run between them. Prefetching into L2 (t1 / t2) measured no better.
struct LinePrefetch {
  static constexpr int kMax = 256;
  const char* line[kMax];
  int n = 0, i = 0;
  inline void operator()() {
    if (i < n) __builtin_prefetch(line[i++]);
  }
  // Issues whatever is still pending.
  inline void drain() {
    while (i < n) __builtin_prefetch(line[i++]);
  }
  // Queues the lines of a sample of d_n contiguous elements at each valid neighbour (the caller
  // drained the previous list), skipping a line equal to the one queued just before.
  template <typename T, typename acc_t>
  inline void add(const bev::Bilinear<acc_t>& bil, const T* vh, int64_t d_n) {
    for_each_sample_line(bil, vh, 1, d_n, [&](const char* a) {
      if (n == kMax) return;  // a prefetch is only a hint
      if (n > 0 && line[n - 1] == a) return;
      line[n++] = a;
    });
  }
};

// tanh of n values in the precision of acc_t (the float build's tanh_floats, else tanh_acc), for
// the raw offsets of many tasks at once: tanh_floats is a polynomial whose latency, one task's 2P
// values at a time, was a fifth of the forward.
template <typename acc_t>
inline void tanh_range(const acc_t* raw, acc_t* out, int64_t n) {
  if constexpr (std::is_same_v<acc_t, float>) {
    if (n > 0) tanh_floats(raw, out, n);
  } else {
    for (int64_t i = 0; i < n; ++i) out[i] = tanh_acc(raw[i]);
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

// One thread's share of the forward: the chunks of plan it claims from next until none is left.
template <typename scalar_t, typename acc_t>
void forward_chunks(const Sizes<acc_t>& s, const MlpPacked<acc_t>& m, const scalar_t* pv, const scalar_t* pr,
                    const scalar_t* po, const scalar_t* pq, scalar_t* out_centre, scalar_t* out_context,
                    const ForwardPlan& plan, std::atomic<int64_t>& next) {
  ForwardScratch<acc_t> fs(s, m, plan.planar ? 1 : plan.ahead + 1, plan.max_tasks, plan.planar);
  const int64_t total_tasks = s.batch * s.num_query * s.num_heads;
  for (int64_t c = next.fetch_add(1); c < plan.chunks; c = next.fetch_add(1)) {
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
