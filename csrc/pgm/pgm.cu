// Point gradient matching loss (SurGe eq. 3): loss partials and d loss / d pred in one pass.
//
// Three launches, all from this op:
//   1. count_pairs: pairs per sample and direction from the masks alone (2 bytes a pixel; integer
//      atomics, exact and order-free), so the main kernel knows each direction's normaliser.
//   2. loss_grad: one block per 16 x 32 tile. It stages the tile plus a one-pixel halo of pred and gt
//      in shared memory (16-byte vector loads when the rows allow: [B,H,W,3] rows are 3W contiguous
//      elements), evaluates for every pixel the four pairs touching it (left, right, up, down), writes
//      the pixel's gradient once (no atomics) and the tile's residual sum (pairs owned by their
//      left/upper pixel) into a per-tile partial.
//   3. sum_partials: each sample's partials summed in a fixed order (deterministic, no float atomics).
// Accumulation is fp32 for fp32, bf16 and fp16 inputs. A NaN/inf point in a counted pair propagates.

#include <ATen/ATen.h>
#include <c10/util/BFloat16.h>
#include <c10/util/Half.h>
#include <torch/library.h>

#include "common/common.cuh"

#include <cstdint>
#include <optional>
#include <tuple>
#include <type_traits>

namespace surge_ops {
namespace pgm {

constexpr int kTileH = 16;
constexpr int kTileW = 32;
constexpr int kThreads = 256;  // 8 warps: a warp spans a tile row, each thread two pixels
constexpr int kHaloH = kTileH + 2;
constexpr int kHaloW = kTileW + 2;
constexpr int kVectorBytes = surge::limits::kAlignmentBytes;

// A staged row holds elements [3*w0 - VW, 3*(w0 + TW) + VW) of the global row: the tile's pixels plus
// the neighbours on both sides, padded to whole vectors. Pixel w sits at element 3*(w - w0) + VW.
template <typename T>
struct Layout {
  static constexpr int kVec = kVectorBytes / sizeof(T);
  static constexpr int kRow = 3 * kTileW + 2 * kVec;
  static constexpr int kVecsPerRow = kRow / kVec;
  static_assert((3 * kTileW) % kVec == 0, "tile rows must be whole vectors");
};

struct PairTerms {
  float residual;    // weighted residual norm, 0 when the pair does not count
  float v[3];        // a's gradient gets -v, b's gets +v
  float ta, tb;      // extra z gradient of a and b through min(z_a, z_b)
};

__device__ __forceinline__ PairTerms pair_terms(const float* pa, const float* pb, const float* ga, const float* gb,
                                                bool counted, float weight, float eps) {
  PairTerms t{0.f, {0.f, 0.f, 0.f}, 0.f, 0.f};
  const float nearest = fminf(pa[2], pb[2]);
  const float scale = fmaxf(nearest, eps);
  const float gt_scale = fmaxf(fminf(ga[2], gb[2]), eps);
  float d[3], r[3];
#pragma unroll
  for (int c = 0; c < 3; ++c) {
    d[c] = (pb[c] - pa[c]) / scale;
    r[c] = d[c] - (gb[c] - ga[c]) / gt_scale;
  }
  const float norm = sqrtf(r[0] * r[0] + r[1] * r[1] + r[2] * r[2]);
  if (!counted) return t;
  t.residual = norm * weight;
  if (!(norm > 0.f)) return t;  // torch's norm has a zero gradient at 0
  const float inv = weight / (norm * scale);
#pragma unroll
  for (int c = 0; c < 3; ++c) t.v[c] = r[c] * inv;
  if (nearest >= eps) {  // clamp_min passes the gradient at and above eps only
    const float d_scale = -(t.v[0] * d[0] + t.v[1] * d[1] + t.v[2] * d[2]);
    const float share_a = pa[2] < pb[2] ? 1.f : (pa[2] == pb[2] ? 0.5f : 0.f);  // torch.minimum splits ties
    t.ta = d_scale * share_a;
    t.tb = d_scale * (1.f - share_a);
  }
  return t;
}

__device__ __forceinline__ bool usable_at(const uint8_t* valid, const uint8_t* edge, int64_t pix) {
  return valid[pix] != 0 && (edge == nullptr || edge[pix] == 0);
}

template <int N>
__device__ __forceinline__ int block_sum_int(int value, int* scratch) {
  for (int offset = 16; offset > 0; offset >>= 1) value += __shfl_down_sync(0xffffffffu, value, offset);
  const int warp = threadIdx.x / 32, lane = threadIdx.x % 32;
  if (lane == 0) scratch[warp] = value;
  __syncthreads();
  int total = 0;
  if (threadIdx.x == 0)
    for (int w = 0; w < N / 32; ++w) total += scratch[w];
  __syncthreads();
  return total;
}

// Fixed shuffle pattern then warps in order: the same inputs give the same bits every run.
template <int N>
__device__ __forceinline__ float block_sum_float(float value, float* scratch) {
  for (int offset = 16; offset > 0; offset >>= 1) value += __shfl_down_sync(0xffffffffu, value, offset);
  const int warp = threadIdx.x / 32, lane = threadIdx.x % 32;
  if (lane == 0) scratch[warp] = value;
  __syncthreads();
  float total = 0.f;
  if (threadIdx.x == 0)
    for (int w = 0; w < N / 32; ++w) total += scratch[w];
  __syncthreads();
  return total;
}

struct Tile {
  int h0, w0, tile, n_tiles;
  __device__ Tile(int W, int H) {
    const int n_tiles_w = (W + kTileW - 1) / kTileW;
    tile = blockIdx.x;
    n_tiles = gridDim.x;
    h0 = (tile / n_tiles_w) * kTileH;
    w0 = (tile % n_tiles_w) * kTileW;
  }
};

__global__ void __launch_bounds__(kThreads) count_pairs_kernel(const uint8_t* __restrict__ valid,
                                                               const uint8_t* __restrict__ edge, int* __restrict__ counts,
                                                               int H, int W) {
  __shared__ int scratch[kThreads / 32];
  const Tile t(W, H);
  const int64_t b = blockIdx.y;
  valid += b * H * W;
  if (edge != nullptr) edge += b * H * W;
  int horizontal = 0, vertical = 0;
  for (int i = threadIdx.x; i < kTileH * kTileW; i += kThreads) {
    const int h = t.h0 + i / kTileW, w = t.w0 + i % kTileW;
    if (h >= H || w >= W) continue;
    const int64_t pix = int64_t(h) * W + w;
    if (!usable_at(valid, edge, pix)) continue;
    horizontal += (w + 1 < W) && usable_at(valid, edge, pix + 1);
    vertical += (h + 1 < H) && usable_at(valid, edge, pix + W);
  }
  horizontal = block_sum_int<kThreads>(horizontal, scratch);
  vertical = block_sum_int<kThreads>(vertical, scratch);
  if (threadIdx.x == 0) {
    if (horizontal) atomicAdd(counts + 2 * b, horizontal);
    if (vertical) atomicAdd(counts + 2 * b + 1, vertical);
  }
}

// Stages rows h0-1 .. h0+TH of one [B,H,W,3] sample into shared memory as fp32 (1.0 outside the image).
template <typename T, bool kVectorized>
__device__ __forceinline__ void stage_points(const T* __restrict__ points, float* __restrict__ rows, int h0, int w0,
                                             int H, int W) {
  using L = Layout<T>;
  const int64_t row_elems = int64_t(3) * W;
  const int64_t first = int64_t(3) * w0 - L::kVec;
  if constexpr (kVectorized) {
    for (int i = threadIdx.x; i < kHaloH * L::kVecsPerRow; i += kThreads) {
      const int r = i / L::kVecsPerRow, v = i % L::kVecsPerRow;
      const int h = h0 - 1 + r;
      const int64_t e = first + int64_t(v) * L::kVec;
      float* dst = rows + r * L::kRow + v * L::kVec;
      if (h >= 0 && h < H && e >= 0 && e + L::kVec <= row_elems) {
        const uint4 raw = __ldg(reinterpret_cast<const uint4*>(points + h * row_elems + e));
        const T* items = reinterpret_cast<const T*>(&raw);
#pragma unroll
        for (int k = 0; k < L::kVec; ++k) dst[k] = static_cast<float>(items[k]);
      } else {
#pragma unroll
        for (int k = 0; k < L::kVec; ++k) dst[k] = 1.f;
      }
    }
  } else {
    for (int i = threadIdx.x; i < kHaloH * L::kRow; i += kThreads) {
      const int r = i / L::kRow, k = i % L::kRow;
      const int h = h0 - 1 + r;
      const int64_t e = first + k;
      rows[i] = (h >= 0 && h < H && e >= 0 && e < row_elems) ? static_cast<float>(points[h * row_elems + e]) : 1.f;
    }
  }
}

// Writes the tile's staged gradient rows (fp32, starting at element 3*w0) to grad in T.
template <typename T, bool kVectorized>
__device__ __forceinline__ void store_grad(const float* __restrict__ rows, T* __restrict__ grad, int h0, int w0, int H,
                                           int W) {
  using L = Layout<T>;
  constexpr int kRowElems = 3 * kTileW;
  const int64_t row_elems = int64_t(3) * W;
  const int64_t first = int64_t(3) * w0;
  if constexpr (kVectorized) {
    constexpr int kVecs = kRowElems / L::kVec;
    for (int i = threadIdx.x; i < kTileH * kVecs; i += kThreads) {
      const int r = i / kVecs, v = i % kVecs;
      const int h = h0 + r;
      const int64_t e = first + int64_t(v) * L::kVec;
      if (h >= H || e + L::kVec > row_elems) continue;
      uint4 raw;
      T* items = reinterpret_cast<T*>(&raw);
#pragma unroll
      for (int k = 0; k < L::kVec; ++k) items[k] = static_cast<T>(rows[r * kRowElems + v * L::kVec + k]);
      *reinterpret_cast<uint4*>(grad + h * row_elems + e) = raw;
    }
  } else {
    for (int i = threadIdx.x; i < kTileH * kRowElems; i += kThreads) {
      const int r = i / kRowElems, k = i % kRowElems;
      const int h = h0 + r;
      const int64_t e = first + k;
      if (h < H && e < row_elems) grad[h * row_elems + e] = static_cast<T>(rows[i]);
    }
  }
}

template <typename T, bool kVectorized, bool kComputeGrad>
__global__ void __launch_bounds__(kThreads)
    loss_grad_kernel(const T* __restrict__ pred, const T* __restrict__ gt, const uint8_t* __restrict__ valid,
                     const uint8_t* __restrict__ edge, const int* __restrict__ counts, float* __restrict__ partials,
                     T* __restrict__ grad, int B, int H, int W, float eps, bool per_sample) {
  using L = Layout<T>;
  __shared__ float pred_rows[kHaloH * L::kRow];
  __shared__ float gt_rows[kHaloH * L::kRow];
  __shared__ float grad_rows[kComputeGrad ? kTileH * 3 * kTileW : 1];
  __shared__ uint8_t usable[kHaloH][kHaloW];
  __shared__ float weights[2];
  __shared__ float scratch[kThreads / 32];

  const Tile t(W, H);
  const int64_t b = blockIdx.y;
  const int64_t offset = b * H * W;
  pred += offset * 3;
  gt += offset * 3;
  valid += offset;
  if (edge != nullptr) edge += offset;

  if (threadIdx.x == 0) {
    // The per-direction mean and the average of the two directions: weight = 1 / (2 * pairs).
    int64_t count[2] = {0, 0};
    for (int64_t s = per_sample ? b : 0; s < (per_sample ? b + 1 : B); ++s) {
      count[0] += counts[2 * s];
      count[1] += counts[2 * s + 1];
    }
    weights[0] = 0.5f / float(count[0] > 0 ? count[0] : 1);
    weights[1] = 0.5f / float(count[1] > 0 ? count[1] : 1);
  }
  stage_points<T, kVectorized>(pred, pred_rows, t.h0, t.w0, H, W);
  stage_points<T, kVectorized>(gt, gt_rows, t.h0, t.w0, H, W);
  for (int i = threadIdx.x; i < kHaloH * kHaloW; i += kThreads) {
    const int r = i / kHaloW, c = i % kHaloW;
    const int h = t.h0 - 1 + r, w = t.w0 - 1 + c;
    usable[r][c] = (h >= 0 && h < H && w >= 0 && w < W) && usable_at(valid, edge, int64_t(h) * W + w);
  }
  __syncthreads();

  const float weight_x = weights[0], weight_y = weights[1];
  const int c = threadIdx.x % kTileW;
  float residual = 0.f;
  for (int r = threadIdx.x / kTileW; r < kTileH; r += kThreads / kTileW) {
    const int sr = r + 1, sc = c + 1;  // position in the haloed tile
    const auto point = [&](const float* rows, int dr, int dc) { return rows + (sr + dr) * L::kRow + 3 * (c + dc) + L::kVec; };
    const bool here = usable[sr][sc];
    const PairTerms right = pair_terms(point(pred_rows, 0, 0), point(pred_rows, 0, 1), point(gt_rows, 0, 0), point(gt_rows, 0, 1),
                                       here && usable[sr][sc + 1], weight_x, eps);
    const PairTerms down = pair_terms(point(pred_rows, 0, 0), point(pred_rows, 1, 0), point(gt_rows, 0, 0), point(gt_rows, 1, 0),
                                      here && usable[sr + 1][sc], weight_y, eps);
    residual += right.residual + down.residual;  // out-of-image pixels are never usable: they add 0
    if constexpr (kComputeGrad) {
      const PairTerms left = pair_terms(point(pred_rows, 0, -1), point(pred_rows, 0, 0), point(gt_rows, 0, -1), point(gt_rows, 0, 0),
                                        here && usable[sr][sc - 1], weight_x, eps);
      const PairTerms up = pair_terms(point(pred_rows, -1, 0), point(pred_rows, 0, 0), point(gt_rows, -1, 0), point(gt_rows, 0, 0),
                                      here && usable[sr - 1][sc], weight_y, eps);
      float* g = grad_rows + r * 3 * kTileW + 3 * c;
#pragma unroll
      for (int k = 0; k < 3; ++k) g[k] = left.v[k] + up.v[k] - right.v[k] - down.v[k];
      g[2] += right.ta + down.ta + left.tb + up.tb;
    }
  }
  if constexpr (kComputeGrad) {
    __syncthreads();
    store_grad<T, kVectorized>(grad_rows, grad + offset * 3, t.h0, t.w0, H, W);
  }
  residual = block_sum_float<kThreads>(residual, scratch);
  if (threadIdx.x == 0) partials[b * t.n_tiles + t.tile] = residual;
}

__global__ void __launch_bounds__(kThreads) sum_partials_kernel(const float* __restrict__ partials,
                                                                float* __restrict__ loss, int n_tiles) {
  __shared__ float scratch[kThreads / 32];
  const int64_t b = blockIdx.x;
  float sum = 0.f;
  for (int i = threadIdx.x; i < n_tiles; i += kThreads) sum += partials[b * n_tiles + i];
  sum = block_sum_float<kThreads>(sum, scratch);
  if (threadIdx.x == 0) loss[b] = sum;
}

template <typename T, bool kVectorized, bool kComputeGrad>
void launch_loss_grad(dim3 grid, cudaStream_t stream, const at::Tensor& pred, const at::Tensor& gt,
                      const uint8_t* valid, const uint8_t* edge, const at::Tensor& counts, at::Tensor& partials,
                      at::Tensor& grad, float eps, bool per_sample) {
  const int B = pred.size(0), H = pred.size(1), W = pred.size(2);
  loss_grad_kernel<T, kVectorized, kComputeGrad><<<grid, kThreads, 0, stream>>>(
      reinterpret_cast<const T*>(pred.data_ptr()), reinterpret_cast<const T*>(gt.data_ptr()), valid, edge,
      counts.data_ptr<int>(), partials.data_ptr<float>(), kComputeGrad ? reinterpret_cast<T*>(grad.data_ptr()) : nullptr,
      B, H, W, eps, per_sample);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

template <typename T>
void launch_for_dtype(dim3 grid, cudaStream_t stream, const at::Tensor& pred, const at::Tensor& gt,
                      const uint8_t* valid, const uint8_t* edge, const at::Tensor& counts, at::Tensor& partials,
                      at::Tensor& grad, float eps, bool per_sample, bool compute_grad) {
  const auto aligned = [](const at::Tensor& x) { return reinterpret_cast<uintptr_t>(x.data_ptr()) % kVectorBytes == 0; };
  // Whole-vector rows: 3W elements divisible by the vector width (3 is coprime to it).
  const bool vectorized = pred.size(2) % Layout<T>::kVec == 0 && aligned(pred) && aligned(gt) &&
                          (!compute_grad || aligned(grad));
  const auto go = [&](auto vec, auto with_grad) {
    launch_loss_grad<T, decltype(vec)::value, decltype(with_grad)::value>(grid, stream, pred, gt, valid, edge, counts,
                                                                          partials, grad, eps, per_sample);
  };
  using Yes = std::true_type;
  using No = std::false_type;
  if (vectorized && compute_grad) go(Yes{}, Yes{});
  else if (vectorized) go(Yes{}, No{});
  else if (compute_grad) go(No{}, Yes{});
  else go(No{}, No{});
}

void check_inputs(const at::Tensor& pred, const at::Tensor& gt, const at::Tensor& valid,
                  const std::optional<at::Tensor>& edge_mask) {
  TORCH_CHECK(pred.is_cuda(), "pgm_forward: pred must be a CUDA tensor");
  TORCH_CHECK(pred.dim() == 4 && pred.size(3) == 3, "pgm_forward: pred must be [B, H, W, 3], got ", pred.sizes());
  TORCH_CHECK(gt.sizes() == pred.sizes(), "pgm_forward: gt must have pred's shape ", pred.sizes(), ", got ", gt.sizes());
  TORCH_CHECK(gt.scalar_type() == pred.scalar_type(), "pgm_forward: gt must have pred's dtype");
  const auto dtype = pred.scalar_type();
  TORCH_CHECK(dtype == at::kFloat || dtype == at::kBFloat16 || dtype == at::kHalf,
              "pgm_forward: pred must be float32, bfloat16 or float16, got ", dtype);
  TORCH_CHECK(pred.is_contiguous() && gt.is_contiguous(), "pgm_forward: pred and gt must be contiguous");
  TORCH_CHECK(pred.numel() < (int64_t(1) << 31), "pgm_forward: pred has more than 2^31 elements");
  const auto check_mask = [&](const at::Tensor& m, const char* name) {
    TORCH_CHECK(m.scalar_type() == at::kBool, "pgm_forward: ", name, " must be bool");
    TORCH_CHECK(m.sizes() == pred.sizes().slice(0, 3), "pgm_forward: ", name, " must be [B, H, W]");
    TORCH_CHECK(m.is_contiguous() && m.device() == pred.device(), "pgm_forward: ", name,
                " must be contiguous and on pred's device");
  };
  TORCH_CHECK(gt.device() == pred.device(), "pgm_forward: gt must be on pred's device");
  check_mask(valid, "valid");
  if (edge_mask.has_value()) check_mask(*edge_mask, "edge_mask");
}

std::tuple<at::Tensor, at::Tensor> pgm_forward_cuda(const at::Tensor& pred, const at::Tensor& gt,
                                                    const at::Tensor& valid, const std::optional<at::Tensor>& edge_mask,
                                                    double eps, bool per_sample, bool compute_grad) {
  check_inputs(pred, gt, valid, edge_mask);
  const c10::DeviceGuard guard(pred.device());
  const int B = pred.size(0), H = pred.size(1), W = pred.size(2);
  at::Tensor grad = compute_grad ? at::empty_like(pred) : at::empty({0}, pred.options());
  at::Tensor loss = at::zeros({B}, pred.options().dtype(at::kFloat));
  if (pred.numel() == 0) {
    grad.zero_();
    return {loss, grad};
  }
  const int n_tiles = ((H + kTileH - 1) / kTileH) * ((W + kTileW - 1) / kTileW);
  const dim3 grid(n_tiles, B);
  cudaStream_t stream = surge::current_stream(pred.device());
  const auto* valid_bytes = reinterpret_cast<const uint8_t*>(valid.data_ptr());
  const uint8_t* edge_bytes = edge_mask.has_value() ? reinterpret_cast<const uint8_t*>(edge_mask->data_ptr()) : nullptr;

  at::Tensor counts = at::zeros({B, 2}, pred.options().dtype(at::kInt));
  count_pairs_kernel<<<grid, kThreads, 0, stream>>>(valid_bytes, edge_bytes, counts.data_ptr<int>(), H, W);
  C10_CUDA_KERNEL_LAUNCH_CHECK();

  at::Tensor partials = at::empty({B, n_tiles}, pred.options().dtype(at::kFloat));
  const auto run = [&](auto tag) {
    using T = decltype(tag);
    launch_for_dtype<T>(grid, stream, pred, gt, valid_bytes, edge_bytes, counts, partials, grad, float(eps),
                        per_sample, compute_grad);
  };
  switch (pred.scalar_type()) {
    case at::kFloat: run(float{}); break;
    case at::kBFloat16: run(c10::BFloat16{}); break;
    default: run(c10::Half{}); break;
  }

  sum_partials_kernel<<<B, kThreads, 0, stream>>>(partials.data_ptr<float>(), loss.data_ptr<float>(), n_tiles);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  return {loss, grad};
}

}  // namespace pgm
}  // namespace surge_ops

TORCH_LIBRARY_FRAGMENT(surge_ops_C, m) {
  m.def(
      "pgm_forward(Tensor pred, Tensor gt, Tensor valid, Tensor? edge_mask, float eps, bool per_sample, "
      "bool compute_grad) -> (Tensor, Tensor)");
}

TORCH_LIBRARY_IMPL(surge_ops_C, CUDA, m) { m.impl("pgm_forward", &surge_ops::pgm::pgm_forward_cuda); }
