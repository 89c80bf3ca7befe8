// multi_camera_sample and multi_camera_gather on the GPU: one block per (b, q), threads over the
// channels. The levels are read in place through their strides (see Levels).
// Each block first projects its query into every camera, computes the entry weights and the
// bilinear corners of every valid (camera, level) entry into shared memory (once, not per
// channel); then every thread sums its channels over the valid entries in registers (opmath),
// camera-major, level-minor like the reference. Invalid cameras are never sampled.
// The backward block recomputes that set-up, scatters alpha * grad_out into the feature
// gradients with atomicAdd (float32 buffers for half / bfloat16, cast at the end), and reduces
// d(loss)/d(alpha) and d(loss)/d(pixel) of every entry over the channels (warp shuffles, then the
// warps in a fixed order) for the logit and reference-point gradients.
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/cuda/CUDAContext.h>
#include <c10/cuda/CUDAGuard.h>
#include <torch/library.h>

#include <type_traits>
#include <vector>

#include "../dispatch.h"
#include "../multi_camera_sample.h"
#include "cuda_helpers.cuh"

namespace livip3d {
namespace cuda {
namespace {

using camera::Bilinear;
using camera::Projection;

// Levels are passed by value in the kernel arguments; FPNs have 4 to 6.
constexpr int kMaxLevels = 8;
constexpr int kMaxThreads = 256;
constexpr int kLevelGroup = 4;  // levels whose reads the forward issues together (an FPN has 4)

// The levels are read through their strides (the gradients have the same strides): a contiguous
// (B, Ncam, C, H, W) level puts every channel of a tap in its own cache line, a channels-last one
// (C innermost) makes the block's channel reads of a tap one coalesced run.
struct LevelStrides {
  int64_t batch, cam, channel, row, col;
};

template <typename scalar_t>
struct Levels {
  const scalar_t* data[kMaxLevels];
  int64_t height[kMaxLevels], width[kMaxLevels];
  LevelStrides stride[kMaxLevels];

  // Start of the (b, cam, c) plane of level l.
  __device__ __forceinline__ int64_t plane(int l, int64_t b, int64_t cam, int64_t c) const {
    return b * stride[l].batch + cam * stride[l].cam + c * stride[l].channel;
  }
};

template <typename grad_t>
struct GradLevels {
  grad_t* data[kMaxLevels];
};

// The small inputs in the computation dtype (contiguous, on the device) and the sizes; logits is
// null for multi_camera_gather.
template <typename acc_t>
struct Inputs {
  const acc_t *ref, *lidar2img, *logits, *image_size;
  camera::Range<acc_t> range;
  acc_t eps;
  camera::WeightMode mode;
  int64_t cams, channels, queries, levels;
};

// Shared-memory layout of one block: projections, validity, weights and the bilinear corners of
// every entry (E = Ncam * L).
template <typename acc_t>
struct Shared {
  Projection<acc_t>* proj;
  bool* valid;
  acc_t* weights;
  Bilinear<acc_t>* bil;

  C10_HOST_DEVICE static size_t bytes(int64_t cams, int64_t entries) {
    // Bilinear first: it has the strictest alignment.
    return entries * sizeof(Bilinear<acc_t>) + cams * sizeof(Projection<acc_t>) + entries * sizeof(acc_t) +
           cams * sizeof(bool);
  }
  __device__ Shared(unsigned char* raw, int64_t cams, int64_t entries) {
    bil = reinterpret_cast<Bilinear<acc_t>*>(raw);
    proj = reinterpret_cast<Projection<acc_t>*>(raw + entries * sizeof(Bilinear<acc_t>));
    weights = reinterpret_cast<acc_t*>(reinterpret_cast<unsigned char*>(proj) + cams * sizeof(Projection<acc_t>));
    valid = reinterpret_cast<bool*>(weights + entries);
  }
};

// The per-query set-up both kernels share; ends with a __syncthreads().
template <typename scalar_t, typename acc_t>
__device__ void setup_query(const Inputs<acc_t>& in, const Levels<scalar_t>& lv, int64_t b, int64_t bq,
                            Shared<acc_t>& s, acc_t* point, bool* finite) {
  const int64_t E = in.cams * in.levels;
  // Every thread computes the point (three multiply-adds) rather than waiting on one that does.
  *finite = camera::denormalize(in.ref + bq * 3, in.range, point);
  for (int64_t cam = threadIdx.x; cam < in.cams; cam += blockDim.x) {
    const acc_t* hw = in.image_size + (b * in.cams + cam) * 2;
    s.proj[cam] = camera::project(point, *finite, in.lidar2img + (b * in.cams + cam) * 16, in.eps, hw[0], hw[1]);
    s.valid[cam] = s.proj[cam].valid;
  }
  // The logits in one coalesced load, alongside the projections (thread 0 alone would wait on
  // one load after another).
  if (in.logits != nullptr) {
    for (int64_t e = threadIdx.x; e < E; e += blockDim.x) s.weights[e] = in.logits[bq * E + e];
  }
  __syncthreads();
  if (threadIdx.x == 0 && in.logits != nullptr) camera::entry_weights(s.weights, s.valid, in.cams, in.levels, in.mode);
  for (int64_t e = threadIdx.x; e < E; e += blockDim.x) {
    const int64_t cam = e / in.levels, l = e % in.levels;
    if (s.valid[cam]) {
      s.bil[e] = camera::bilinear_zeros(s.proj[cam].gx, s.proj[cam].gy, lv.height[l], lv.width[l],
                                        lv.stride[l].row, lv.stride[l].col);
    }
  }
  __syncthreads();
}

template <typename scalar_t, typename acc_t>
__global__ void __launch_bounds__(kMaxThreads)
    forward_kernel(Inputs<acc_t> in, Levels<scalar_t> lv, scalar_t* __restrict__ out, bool* __restrict__ mask) {
  extern __shared__ __align__(16) unsigned char shared_raw[];
  const int64_t bq = blockIdx.x, b = bq / in.queries;
  const int64_t E = in.cams * in.levels, C = in.channels;
  Shared<acc_t> s(shared_raw, in.cams, E);
  acc_t point[3];
  bool finite;
  setup_query(in, lv, b, bq, s, point, &finite);
  for (int64_t cam = threadIdx.x; cam < in.cams; cam += blockDim.x) mask[bq * in.cams + cam] = s.valid[cam];
  for (int64_t c = threadIdx.x; c < C; c += blockDim.x) {
    acc_t acc = acc_t(0);
    for (int64_t cam = 0; cam < in.cams; ++cam) {
      if (!s.valid[cam]) continue;
      // Levels unrolled in groups of kLevelGroup: a group's corner reads are in flight together (a
      // loop over a run-time level count waits on each level's reads in turn). Summed level-minor.
      for (int l0 = 0; l0 < in.levels; l0 += kLevelGroup) {
        acc_t v[kLevelGroup][4];
#pragma unroll
        for (int k = 0; k < kLevelGroup; ++k) {
          const int l = l0 + k;
          if (l < in.levels) {
            camera::corner_values(s.bil[cam * in.levels + l], lv.data[l] + lv.plane(l, b, cam, c), v[k]);
          }
        }
#pragma unroll
        for (int k = 0; k < kLevelGroup; ++k) {
          const int l = l0 + k;
          if (l < in.levels) {
            const int64_t e = cam * in.levels + l;
            acc += s.weights[e] * camera::interpolate(s.bil[e], v[k]);
          }
        }
      }
    }
    out[bq * C + c] = static_cast<scalar_t>(acc);
  }
}

// multi_camera_gather: every entry's sample, zeros for the invalid cameras; out is
// (B * Nq, Ncam, L, C).
template <typename scalar_t, typename acc_t>
__global__ void __launch_bounds__(kMaxThreads)
    gather_kernel(Inputs<acc_t> in, Levels<scalar_t> lv, scalar_t* __restrict__ out, bool* __restrict__ mask) {
  extern __shared__ __align__(16) unsigned char shared_raw[];
  const int64_t bq = blockIdx.x, b = bq / in.queries;
  const int64_t E = in.cams * in.levels, C = in.channels;
  Shared<acc_t> s(shared_raw, in.cams, E);
  acc_t point[3];
  bool finite;
  setup_query(in, lv, b, bq, s, point, &finite);
  for (int64_t cam = threadIdx.x; cam < in.cams; cam += blockDim.x) mask[bq * in.cams + cam] = s.valid[cam];
  for (int64_t c = threadIdx.x; c < C; c += blockDim.x) {
    for (int64_t e = 0; e < E; ++e) {
      const int64_t cam = e / in.levels, l = e % in.levels;
      acc_t value = acc_t(0);
      if (s.valid[cam]) {
        acc_t v[4];
        camera::corner_values(s.bil[e], lv.data[l] + lv.plane(l, b, cam, c), v);
        value = camera::interpolate(s.bil[e], v);
      }
      out[(bq * E + e) * C + c] = static_cast<scalar_t>(value);
    }
  }
}

template <typename acc_t>
__device__ inline acc_t warp_sum(acc_t x) {
  for (int offset = 16; offset > 0; offset >>= 1) x += __shfl_down_sync(0xffffffffu, x, offset);
  return x;
}

// The backward of both ops: upstream is grad_out (B, Nq, C) of multi_camera_sample, or (kGather)
// grad_sampled (B, Nq, Ncam, L, C) of multi_camera_gather (no weights, no logit gradient).
template <typename scalar_t, typename acc_t, typename grad_t, bool kGather>
__global__ void __launch_bounds__(kMaxThreads)
    backward_kernel(Inputs<acc_t> in, Levels<scalar_t> lv, const scalar_t* __restrict__ upstream,
                    GradLevels<grad_t> grad_levels, acc_t* __restrict__ grad_ref, acc_t* __restrict__ grad_logits) {
  extern __shared__ __align__(16) unsigned char shared_raw[];
  const int64_t bq = blockIdx.x, b = bq / in.queries;
  const int64_t E = in.cams * in.levels, C = in.channels;
  Shared<acc_t> s(shared_raw, in.cams, E);
  // Per-warp partial sums, (warps, E, 3): d/d alpha, d/d pixel x, d/d pixel y.
  acc_t* partial = reinterpret_cast<acc_t*>(shared_raw + Shared<acc_t>::bytes(in.cams, E));
  partial = reinterpret_cast<acc_t*>((reinterpret_cast<uintptr_t>(partial) + 15) & ~uintptr_t(15));
  acc_t point[3];
  bool finite;
  setup_query(in, lv, b, bq, s, point, &finite);
  const int warp = threadIdx.x / 32, lane = threadIdx.x % 32, warps = blockDim.x / 32;
  for (int64_t cam = 0; cam < in.cams; ++cam) {
    if (!s.valid[cam]) continue;  // uniform over the block
    for (int64_t l = 0; l < in.levels; ++l) {
      const int64_t e = cam * in.levels + l;
      const Bilinear<acc_t>& bil = s.bil[e];
      const acc_t alpha = kGather ? acc_t(1) : s.weights[e];
      acc_t g_alpha = acc_t(0), g_x = acc_t(0), g_y = acc_t(0);
      // Every thread of the block runs the same number of iterations (the shuffles need the full
      // warp); channels past C contribute zero.
      for (int64_t c0 = 0; c0 < C; c0 += blockDim.x) {
        const int64_t c = c0 + threadIdx.x;
        if (c >= C) continue;
        const int64_t offset = lv.plane(l, b, cam, c);
        acc_t v[4], dx, dy;
        camera::corner_values(bil, lv.data[l] + offset, v);
        const acc_t g = static_cast<acc_t>(upstream[(kGather ? bq * E + e : bq) * C + c]);
        if (!kGather) g_alpha += g * camera::interpolate(bil, v);
        camera::interpolate_pixel_grad(bil, v, &dx, &dy);
        const acc_t gs = alpha * g;
        g_x += gs * dx;
        g_y += gs * dy;
        grad_t* gp = grad_levels.data[l] + offset;
        for (int k = 0; k < 4; ++k) {
          if (bil.inside[k]) atomicAdd(gp + bil.offset[k], static_cast<grad_t>(bil.weight[k] * gs));
        }
      }
      g_alpha = warp_sum(g_alpha);
      g_x = warp_sum(g_x);
      g_y = warp_sum(g_y);
      if (lane == 0) {
        acc_t* part = partial + (warp * E + e) * 3;
        part[0] = g_alpha;
        part[1] = g_x * bil.scale_x;
        part[2] = g_y * bil.scale_y;
      }
    }
  }
  __syncthreads();
  if (threadIdx.x != 0) return;
  // Warps reduced in warp order: the logit and point gradients do not depend on scheduling.
  acc_t* gl = kGather ? nullptr : grad_logits + bq * E;
  acc_t grad_point[3] = {acc_t(0), acc_t(0), acc_t(0)};
  for (int64_t cam = 0; cam < in.cams; ++cam) {
    acc_t ggx = acc_t(0), ggy = acc_t(0);
    for (int64_t l = 0; l < in.levels; ++l) {
      const int64_t e = cam * in.levels + l;
      acc_t sums[3] = {acc_t(0), acc_t(0), acc_t(0)};
      if (s.valid[cam]) {
        for (int w = 0; w < warps; ++w) {
          for (int k = 0; k < 3; ++k) sums[k] += partial[(w * E + e) * 3 + k];
        }
      }
      if (!kGather) gl[e] = sums[0];
      ggx += sums[1];
      ggy += sums[2];
    }
    if (s.valid[cam]) {
      const acc_t* hw = in.image_size + (b * in.cams + cam) * 2;
      camera::project_backward(s.proj[cam], in.lidar2img + (b * in.cams + cam) * 16, hw[0], hw[1], ggx, ggy,
                               grad_point);
    }
  }
  if (!kGather) camera::entry_weights_backward(gl, s.weights, s.valid, in.cams, in.levels, in.mode);
  for (int axis = 0; axis < 3; ++axis) grad_ref[bq * 3 + axis] = grad_point[axis] * in.range.extent[axis];
}

void check_cuda(const at::Tensor& t, const char* name) {
  TORCH_CHECK_VALUE(t.is_cuda(), name, " must be a CUDA tensor here, got ", t.device());
}

// Host-side preparation shared by both entry points.
template <typename acc_t>
struct Prepared {
  at::Tensor ref, lidar2img, logits, image_size;
  Inputs<acc_t> in;
  Prepared(at::TensorList feats, const at::Tensor& reference_points, const at::Tensor& lidar2img_in,
           const at::Tensor& logits_in, at::ArrayRef<double> pc_range, const at::Tensor& image_size_in,
           camera::WeightMode mode, double eps) {
    const auto t = c10::CppTypeToScalarType<acc_t>::value;
    ref = reference_points.to(t).contiguous();
    lidar2img = lidar2img_in.to(t).contiguous();
    logits = logits_in.defined() ? logits_in.to(t).contiguous() : at::Tensor();
    image_size = image_size_in.to(t).contiguous();
    in.ref = ref.const_data_ptr<acc_t>();
    in.lidar2img = lidar2img.const_data_ptr<acc_t>();
    in.logits = logits.defined() ? logits.const_data_ptr<acc_t>() : nullptr;
    in.image_size = image_size.const_data_ptr<acc_t>();
    for (int axis = 0; axis < 3; ++axis) {
      in.range.extent[axis] = static_cast<acc_t>(pc_range[axis + 3] - pc_range[axis]);
      in.range.low[axis] = static_cast<acc_t>(pc_range[axis]);
    }
    in.eps = static_cast<acc_t>(eps);
    in.mode = mode;
    in.cams = feats[0].size(1);
    in.channels = feats[0].size(2);
    in.queries = reference_points.size(1);
    in.levels = static_cast<int64_t>(feats.size());
  }
};

template <typename scalar_t>
Levels<scalar_t> levels_of(const std::vector<at::Tensor>& feats) {
  Levels<scalar_t> lv{};
  for (size_t l = 0; l < feats.size(); ++l) {
    lv.data[l] = feats[l].const_data_ptr<scalar_t>();
    lv.height[l] = feats[l].size(3);
    lv.width[l] = feats[l].size(4);
    lv.stride[l] = {feats[l].stride(0), feats[l].stride(1), feats[l].stride(2), feats[l].stride(3),
                    feats[l].stride(4)};
  }
  return lv;
}

// The set-up lives in the default 48 KiB of shared memory; that covers far more cameras x levels
// than any rig has (6 x 8 entries take ~10 KiB in float64).
void check_shared_memory(size_t bytes, int64_t cams, int64_t levels) {
  TORCH_CHECK_VALUE(bytes <= 48 * 1024, "multi_camera_sample on CUDA: Ncam * L = ", cams, " * ", levels,
                    " entries need ", bytes, " bytes of shared memory per block, more than the 48 KiB the kernel uses");
}

int threads_for(int64_t channels) {
  const int64_t rounded = (channels + 31) / 32 * 32;
  return static_cast<int>(std::max<int64_t>(32, std::min<int64_t>(kMaxThreads, rounded)));
}

std::vector<at::Tensor> prepare_levels(at::TensorList mlvl_feats, const at::Tensor& reference_points,
                                       const at::Tensor& lidar2img, const at::Tensor& logits,
                                       const at::Tensor& image_size) {
  std::vector<at::Tensor> feats;
  for (size_t l = 0; l < mlvl_feats.size(); ++l) {
    check_cuda(mlvl_feats[l], "mlvl_feats");
    // Read in place when dense in any dimension order (contiguous, channels-last, ...).
    const at::Tensor& f = mlvl_feats[l];
    feats.push_back(f.is_non_overlapping_and_dense() ? f : f.contiguous());
  }
  TORCH_CHECK_VALUE(mlvl_feats.size() <= static_cast<size_t>(kMaxLevels), "mlvl_feats has ", mlvl_feats.size(),
                    " levels; the CUDA kernel takes at most ", kMaxLevels);
  check_cuda(reference_points, "reference_points");
  check_cuda(lidar2img, "lidar2img");
  if (logits.defined()) check_cuda(logits, "logits");
  check_cuda(image_size, "image_size");
  return feats;
}

// Zeroed gradient buffers shaped and strided like the levels (dense). One allocation each: an
// op's outputs must not alias each other (one buffer with views would save three memset launches).
std::vector<at::Tensor> zeroed_like(const std::vector<at::Tensor>& feats, at::ScalarType dtype) {
  std::vector<at::Tensor> out;
  for (const at::Tensor& f : feats) {
    out.push_back(at::empty_strided(f.sizes(), f.strides(), f.options().dtype(dtype)).zero_());
  }
  return out;
}

std::tuple<at::Tensor, at::Tensor> multi_camera_sample_cuda(at::TensorList mlvl_feats,
                                                            const at::Tensor& reference_points,
                                                            const at::Tensor& lidar2img, const at::Tensor& logits,
                                                            at::ArrayRef<double> pc_range,
                                                            const at::Tensor& image_size,
                                                            c10::string_view weight_mode, double eps) {
  const std::string mode_name(weight_mode);
  const camera::WeightMode mode = check_multi_camera_sample(mlvl_feats, reference_points, lidar2img, logits,
                                                            pc_range, image_size, mode_name, eps);
  const c10::cuda::CUDAGuard guard(mlvl_feats[0].device());
  const std::vector<at::Tensor> feats = prepare_levels(mlvl_feats, reference_points, lidar2img, logits, image_size);
  const int64_t batch = feats[0].size(0), cams = feats[0].size(1), channels = feats[0].size(2);
  const int64_t queries = reference_points.size(1);
  at::Tensor out = at::empty({batch, queries, channels}, feats[0].options());
  at::Tensor mask = at::empty({batch, queries, cams}, feats[0].options().dtype(at::kBool));
  if (batch * queries == 0) return {out, mask};
  const at::ScalarType compute = multi_camera_compute_dtype(mlvl_feats, reference_points, lidar2img, logits);
  cudaStream_t stream = at::cuda::getCurrentCUDAStream();
  dispatch_with_compute(feats[0].scalar_type(), compute, [&]<typename scalar_t, typename acc_t>() {
    const Prepared<acc_t> prep(feats, reference_points, lidar2img, logits, pc_range, image_size, mode, eps);
    const size_t shared = Shared<acc_t>::bytes(cams, cams * prep.in.levels);
    check_shared_memory(shared, cams, static_cast<int64_t>(feats.size()));
    forward_kernel<scalar_t, acc_t><<<static_cast<unsigned int>(batch * queries), threads_for(channels), shared,
                                      stream>>>(prep.in, levels_of<scalar_t>(feats),
                                                out.mutable_data_ptr<scalar_t>(), mask.mutable_data_ptr<bool>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return {out, mask};
}

std::tuple<std::vector<at::Tensor>, at::Tensor, at::Tensor> multi_camera_sample_backward_cuda(
    const at::Tensor& grad_out_in, at::TensorList mlvl_feats, const at::Tensor& reference_points,
    const at::Tensor& lidar2img, const at::Tensor& logits, at::ArrayRef<double> pc_range,
    const at::Tensor& image_size, c10::string_view weight_mode, double eps) {
  const std::string mode_name(weight_mode);
  const camera::WeightMode mode = check_multi_camera_sample_backward(
      grad_out_in, mlvl_feats, reference_points, lidar2img, logits, pc_range, image_size, mode_name, eps);
  alert_atomic_backward("livip3d.ops.multi_camera_sample backward (CUDA)");
  const c10::cuda::CUDAGuard guard(mlvl_feats[0].device());
  const std::vector<at::Tensor> feats = prepare_levels(mlvl_feats, reference_points, lidar2img, logits, image_size);
  check_cuda(grad_out_in, "grad_out");
  const at::Tensor grad_out = grad_out_in.contiguous();
  const at::ScalarType compute = multi_camera_compute_dtype(mlvl_feats, reference_points, lidar2img, logits);
  const at::ScalarType feat_dtype = feats[0].scalar_type();
  // atomicAdd targets: float32 for half / bfloat16 (cast at the end), the levels' dtype otherwise.
  const at::ScalarType grad_dtype = feat_dtype == at::kDouble ? at::kDouble : at::kFloat;
  std::vector<at::Tensor> grad_levels = zeroed_like(feats, grad_dtype);
  // Written whole by the kernel.
  at::Tensor grad_ref = at::empty(reference_points.sizes(), feats[0].options().dtype(compute));
  at::Tensor grad_logits = at::empty(logits.sizes(), feats[0].options().dtype(compute));
  const int64_t batch = feats[0].size(0), cams = feats[0].size(1), channels = feats[0].size(2);
  const int64_t queries = reference_points.size(1);
  if (batch * queries > 0) {
    cudaStream_t stream = at::cuda::getCurrentCUDAStream();
    dispatch_with_compute(feat_dtype, compute, [&]<typename scalar_t, typename acc_t>() {
      using grad_t = std::conditional_t<std::is_same_v<scalar_t, double>, double, float>;
      const Prepared<acc_t> prep(feats, reference_points, lidar2img, logits, pc_range, image_size, mode, eps);
      const int64_t entries = cams * prep.in.levels;
      const int threads = threads_for(channels);
      const size_t shared = Shared<acc_t>::bytes(cams, entries) + 16 + (threads / 32) * entries * 3 * sizeof(acc_t);
      check_shared_memory(shared, cams, static_cast<int64_t>(feats.size()));
      GradLevels<grad_t> grads{};
      for (size_t l = 0; l < grad_levels.size(); ++l) grads.data[l] = grad_levels[l].mutable_data_ptr<grad_t>();
      backward_kernel<scalar_t, acc_t, grad_t, false><<<static_cast<unsigned int>(batch * queries), threads, shared,
                                                 stream>>>(prep.in, levels_of<scalar_t>(feats),
                                                           grad_out.const_data_ptr<scalar_t>(), grads,
                                                           grad_ref.mutable_data_ptr<acc_t>(),
                                                           grad_logits.mutable_data_ptr<acc_t>());
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    });
  }
  for (at::Tensor& g : grad_levels) g = g.to(feat_dtype);
  return {grad_levels, grad_ref.to(reference_points.scalar_type()), grad_logits.to(logits.scalar_type())};
}

std::tuple<at::Tensor, at::Tensor> multi_camera_gather_cuda(at::TensorList mlvl_feats,
                                                            const at::Tensor& reference_points,
                                                            const at::Tensor& lidar2img, at::ArrayRef<double> pc_range,
                                                            const at::Tensor& image_size, double eps) {
  check_multi_camera_inputs(mlvl_feats, reference_points, lidar2img, pc_range, image_size, eps);
  const c10::cuda::CUDAGuard guard(mlvl_feats[0].device());
  const std::vector<at::Tensor> feats =
      prepare_levels(mlvl_feats, reference_points, lidar2img, at::Tensor(), image_size);
  const int64_t batch = feats[0].size(0), cams = feats[0].size(1), channels = feats[0].size(2);
  const int64_t queries = reference_points.size(1), levels = static_cast<int64_t>(feats.size());
  at::Tensor sampled = at::empty({batch, queries, cams, levels, channels}, feats[0].options());
  at::Tensor mask = at::empty({batch, queries, cams}, feats[0].options().dtype(at::kBool));
  if (batch * queries == 0) return {sampled, mask};
  const at::ScalarType compute = multi_camera_compute_dtype(mlvl_feats, reference_points, lidar2img, at::Tensor());
  cudaStream_t stream = at::cuda::getCurrentCUDAStream();
  dispatch_with_compute(feats[0].scalar_type(), compute, [&]<typename scalar_t, typename acc_t>() {
    const Prepared<acc_t> prep(feats, reference_points, lidar2img, at::Tensor(), pc_range, image_size,
                               camera::WeightMode::kSoftmax, eps);
    const size_t shared = Shared<acc_t>::bytes(cams, cams * levels);
    check_shared_memory(shared, cams, static_cast<int64_t>(feats.size()));
    gather_kernel<scalar_t, acc_t><<<static_cast<unsigned int>(batch * queries), threads_for(channels), shared,
                                     stream>>>(prep.in, levels_of<scalar_t>(feats),
                                               sampled.mutable_data_ptr<scalar_t>(), mask.mutable_data_ptr<bool>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return {sampled, mask};
}

std::tuple<std::vector<at::Tensor>, at::Tensor> multi_camera_gather_backward_cuda(
    const at::Tensor& grad_sampled_in, at::TensorList mlvl_feats, const at::Tensor& reference_points,
    const at::Tensor& lidar2img, at::ArrayRef<double> pc_range, const at::Tensor& image_size, double eps) {
  check_multi_camera_gather_backward(grad_sampled_in, mlvl_feats, reference_points, lidar2img, pc_range, image_size,
                                     eps);
  alert_atomic_backward("livip3d.ops.multi_camera_gather backward (CUDA)");
  const c10::cuda::CUDAGuard guard(mlvl_feats[0].device());
  const std::vector<at::Tensor> feats =
      prepare_levels(mlvl_feats, reference_points, lidar2img, at::Tensor(), image_size);
  check_cuda(grad_sampled_in, "grad_sampled");
  const at::Tensor grad_sampled = grad_sampled_in.contiguous();
  const at::ScalarType compute = multi_camera_compute_dtype(mlvl_feats, reference_points, lidar2img, at::Tensor());
  const at::ScalarType feat_dtype = feats[0].scalar_type();
  const at::ScalarType grad_dtype = feat_dtype == at::kDouble ? at::kDouble : at::kFloat;
  std::vector<at::Tensor> grad_levels = zeroed_like(feats, grad_dtype);
  at::Tensor grad_ref = at::empty(reference_points.sizes(), feats[0].options().dtype(compute));  // written whole
  const int64_t batch = feats[0].size(0), cams = feats[0].size(1), channels = feats[0].size(2);
  const int64_t queries = reference_points.size(1);
  if (batch * queries > 0) {
    cudaStream_t stream = at::cuda::getCurrentCUDAStream();
    dispatch_with_compute(feat_dtype, compute, [&]<typename scalar_t, typename acc_t>() {
      using grad_t = std::conditional_t<std::is_same_v<scalar_t, double>, double, float>;
      const Prepared<acc_t> prep(feats, reference_points, lidar2img, at::Tensor(), pc_range, image_size,
                                 camera::WeightMode::kSoftmax, eps);
      const int64_t entries = cams * prep.in.levels;
      const int threads = threads_for(channels);
      const size_t shared = Shared<acc_t>::bytes(cams, entries) + 16 + (threads / 32) * entries * 3 * sizeof(acc_t);
      check_shared_memory(shared, cams, static_cast<int64_t>(feats.size()));
      GradLevels<grad_t> grads{};
      for (size_t l = 0; l < grad_levels.size(); ++l) grads.data[l] = grad_levels[l].mutable_data_ptr<grad_t>();
      backward_kernel<scalar_t, acc_t, grad_t, true><<<static_cast<unsigned int>(batch * queries), threads, shared,
                                                       stream>>>(prep.in, levels_of<scalar_t>(feats),
                                                                 grad_sampled.const_data_ptr<scalar_t>(), grads,
                                                                 grad_ref.mutable_data_ptr<acc_t>(), nullptr);
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    });
  }
  for (at::Tensor& g : grad_levels) g = g.to(feat_dtype);
  return {grad_levels, grad_ref.to(reference_points.scalar_type())};
}

}  // namespace
}  // namespace cuda

TORCH_LIBRARY_IMPL(livip3d, CUDA, m) {
  m.impl("multi_camera_sample", &cuda::multi_camera_sample_cuda);
  m.impl("_multi_camera_sample_backward", &cuda::multi_camera_sample_backward_cuda);
  m.impl("multi_camera_gather", &cuda::multi_camera_gather_cuda);
  m.impl("_multi_camera_gather_backward", &cuda::multi_camera_gather_backward_cuda);
}

}  // namespace livip3d
