// Exact-fp32 (FMA) neighbourhood attention: forward, dq and dk/dv. Any dtype runs here (fp32 always
// does); bf16/fp16 normally take the tensor-core kernels in mma.cuh.
//
// A CTA owns an 8 x 8 tile of tokens; each token is handled by D / 16 consecutive lanes holding 16
// channels each (dot products are finished with shuffles inside that lane group). The neighbour
// rows are streamed through shared memory by stage.cuh. Staged tokens are padded so that the lane
// groups of one shared-memory phase hit distinct banks.
#pragma once

#include "na2d/stage.cuh"

namespace surge::na2d::simt {

template <typename T, int D>
struct Shape {
  static constexpr int kGroup = D / 16;  // lanes per token
  static constexpr int kThreads = kTile * kTile * kGroup;
  static constexpr int kVec = Vec16<T>::kSize;       // elements per 16-byte chunk
  static constexpr int kChunks = 16 / kVec;          // chunks per lane (16 channels)
  static constexpr int kStride = D * static_cast<int>(sizeof(T)) + (kGroup < 8 ? 16 * kGroup : 0);
};

// Lane `part` of a token's group owns the chunks part, part + G, part + 2G, ... of its head vector,
// so the group reads one contiguous run of bytes per load.
template <typename T, int D>
__device__ __forceinline__ void load_slice(const T* token, int part, float (&out)[16], float factor = 1.f) {
  using S = Shape<T, D>;
#pragma unroll
  for (int i = 0; i < S::kChunks; ++i) {
    float v[S::kVec];
    load16(token + (i * S::kGroup + part) * S::kVec, v);
#pragma unroll
    for (int e = 0; e < S::kVec; ++e) out[i * S::kVec + e] = v[e] * factor;
  }
}

// Writes a lane's 16 channels (laid out as load_slice<T> read them) as OutT (T, or fp32 gradients).
template <typename T, typename OutT, int D>
__device__ __forceinline__ void store_slice(OutT* token, int part, const float (&in)[16], float factor) {
  using S = Shape<T, D>;
  constexpr int kOutVec = Vec16<OutT>::kSize;
  static_assert(S::kVec % kOutVec == 0, "gradients are stored in T or in fp32");
#pragma unroll
  for (int i = 0; i < S::kChunks; ++i)
#pragma unroll
    for (int sub = 0; sub < S::kVec / kOutVec; ++sub) {
      float v[kOutVec];
#pragma unroll
      for (int e = 0; e < kOutVec; ++e) v[e] = in[i * S::kVec + sub * kOutVec + e] * factor;
      store16(token + (i * S::kGroup + part) * S::kVec + sub * kOutVec, v);
    }
}

template <typename T, int D>
__device__ __forceinline__ float dot_slice(const T* token, int part, const float (&x)[16]) {
  float v[16];
  load_slice<T, D>(token, part, v);
  float acc = 0.f;
#pragma unroll
  for (int e = 0; e < 16; ++e) acc = fmaf(x[e], v[e], acc);
  return acc;
}

template <typename T, int D>
__device__ __forceinline__ void axpy_slice(const T* token, int part, float w, float (&acc)[16]) {
  float v[16];
  load_slice<T, D>(token, part, v);
#pragma unroll
  for (int e = 0; e < 16; ++e) acc[e] = fmaf(w, v[e], acc[e]);
}

// The token a thread works on, in-group coordinates (clamped so that spare lanes read valid memory).
struct Lane {
  int part, i, j;
  bool active;
};

template <int Group>
__device__ __forceinline__ Lane lane_of(const Tile& t) {
  const int token = threadIdx.x / Group;
  Lane l;
  l.part = threadIdx.x % Group;
  const int i = t.x.first + token / kTile, j = t.y.first + token % kTile;
  l.active = i < t.x.length && j < t.y.length;
  l.i = min(i, t.x.length - 1);
  l.j = min(j, t.y.length - 1);
  return l;
}

struct ForwardArgs {
  TokenView q, k, v;
  MutableTokenView out;
  float* lse;
  RowStats stats;
  Geometry g;
};

template <typename T, int D>
__global__ void __launch_bounds__(Shape<T, D>::kThreads) forward_kernel(ForwardArgs a) {
  using S = Shape<T, D>;
  extern __shared__ __align__(16) char smem[];
  const Geometry& g = a.g;
  const Tile t = decode_tile(g);
  if (tile_empty(t)) return;
  const int kv_head = t.head / (g.heads / g.kv_heads);
  const Lane lane = lane_of<S::kGroup>(t);
  const int qx = t.x.group + g.dx * lane.i, qy = t.y.group + g.dy * lane.j;
  const int wx = window_start(lane.i, t.x.length, g.kx, g.sx), wy = window_start(lane.j, t.y.length, g.ky, g.sy);
  const RowSpan span = key_span(t, g);
  const int slots = span.cols;

  float q[16], acc[16];
  load_slice<T, D>(token_ptr<T>(a.q, t.batch, qx, qy, t.head), lane.part, q, g.scale_log2);
#pragma unroll
  for (int e = 0; e < 16; ++e) acc[e] = 0.f;
  float m = -INFINITY, l = 0.f;

  auto load = [&](int step, int buf) {
    stage_pair<T, D, S::kStride>(smem + buf * 2 * slots * S::kStride, a.k, a.v, t.batch, kv_head, t.x, t.y, g,
                                 span.row0 + step, span, slots);
  };
  auto compute = [&](int step, int buf) {
    const int row = span.row0 + step;
    const bool used = lane.active && row >= wx && row < wx + g.kx;
    if (!__any_sync(0xffffffffu, used)) return;
    const char* keys = smem + buf * 2 * slots * S::kStride + (wy - span.col0) * S::kStride;
    const char* values = keys + slots * S::kStride;
    float s[kMaxKernel];
    float row_max = -INFINITY;
#pragma unroll
    for (int c = 0; c < kMaxKernel; ++c) {
      if (c < g.ky) {
        s[c] = group_sum<S::kGroup>(dot_slice<T, D>(reinterpret_cast<const T*>(keys + c * S::kStride), lane.part, q));
        row_max = fmaxf(row_max, s[c]);
      }
    }
    if (!used) return;
    const float m_new = fmaxf(m, row_max);
    const float rescale = exp2f(m - m_new);
    l *= rescale;
#pragma unroll
    for (int e = 0; e < 16; ++e) acc[e] *= rescale;
#pragma unroll
    for (int c = 0; c < kMaxKernel; ++c) {
      if (c < g.ky) {
        const float p = exp2f(s[c] - m_new);
        l += p;
        axpy_slice<T, D>(reinterpret_cast<const T*>(values + c * S::kStride), lane.part, p, acc);
      }
    }
    m = m_new;
  };
  pipeline(span.rows, load, compute);

  if (!lane.active) return;
  store_slice<T, T, D>(token_ptr<T>(a.out, t.batch, qx, qy, t.head), lane.part, acc, 1.f / l);
  if (lane.part == 0) a.lse[stat_index(a.stats, t.batch, qx, qy, t.head)] = (m + log2f(l)) * kLn2;
}

struct BackwardArgs {
  TokenView q, k, v, grad_out;
  const float* lse;    // natural log
  const float* delta;  // rowsum(grad_out * out)
  RowStats stats;
  MutableTokenView dq, dk, dv;
  Geometry g;
};

template <typename T, typename OutT, int D>
__global__ void __launch_bounds__(Shape<T, D>::kThreads) dq_kernel(BackwardArgs a) {
  using S = Shape<T, D>;
  extern __shared__ __align__(16) char smem[];
  const Geometry& g = a.g;
  const Tile t = decode_tile(g);
  if (tile_empty(t)) return;
  const int kv_head = t.head / (g.heads / g.kv_heads);
  const Lane lane = lane_of<S::kGroup>(t);
  const int qx = t.x.group + g.dx * lane.i, qy = t.y.group + g.dy * lane.j;
  const int wx = window_start(lane.i, t.x.length, g.kx, g.sx), wy = window_start(lane.j, t.y.length, g.ky, g.sy);
  const RowSpan span = key_span(t, g);
  const int slots = span.cols;

  float q[16], dout[16], dq[16];
  load_slice<T, D>(token_ptr<T>(a.q, t.batch, qx, qy, t.head), lane.part, q, g.scale_log2);
  load_slice<T, D>(token_ptr<T>(a.grad_out, t.batch, qx, qy, t.head), lane.part, dout);
#pragma unroll
  for (int e = 0; e < 16; ++e) dq[e] = 0.f;
  const int64_t stat = stat_index(a.stats, t.batch, qx, qy, t.head);
  const float lse2 = a.lse[stat] * kLog2e, delta = a.delta[stat];

  auto load = [&](int step, int buf) {
    stage_pair<T, D, S::kStride>(smem + buf * 2 * slots * S::kStride, a.k, a.v, t.batch, kv_head, t.x, t.y, g,
                                 span.row0 + step, span, slots);
  };
  auto compute = [&](int step, int buf) {
    const int row = span.row0 + step;
    const bool used = lane.active && row >= wx && row < wx + g.kx;
    if (!__any_sync(0xffffffffu, used)) return;
    const char* keys = smem + buf * 2 * slots * S::kStride + (wy - span.col0) * S::kStride;
    const char* values = keys + slots * S::kStride;
    for (int c = 0; c < g.ky; ++c) {
      const T* key = reinterpret_cast<const T*>(keys + c * S::kStride);
      const float s = group_sum<S::kGroup>(dot_slice<T, D>(key, lane.part, q));
      const float dp = group_sum<S::kGroup>(
          dot_slice<T, D>(reinterpret_cast<const T*>(values + c * S::kStride), lane.part, dout));
      const float ds = used ? exp2f(s - lse2) * (dp - delta) : 0.f;
      axpy_slice<T, D>(key, lane.part, ds, dq);
    }
  };
  pipeline(span.rows, load, compute);

  if (!lane.active) return;
  store_slice<T, OutT, D>(token_ptr<OutT>(a.dq, t.batch, qx, qy, t.head), lane.part, dq, g.scale);
}

// Key-centric: a CTA owns a tile of keys of one kv head and streams the query rows of its inverse
// neighbourhood (for every query head sharing that kv head), so dk and dv are sums without atomics.
template <typename T, typename OutT, int D>
__global__ void __launch_bounds__(Shape<T, D>::kThreads) dkdv_kernel(BackwardArgs a) {
  using S = Shape<T, D>;
  extern __shared__ __align__(16) char smem[];
  const Geometry& g = a.g;
  const Tile t = decode_tile(g);  // t.head is the kv head
  if (tile_empty(t)) return;
  const int group_heads = g.heads / g.kv_heads;
  const Lane lane = lane_of<S::kGroup>(t);
  const int kx = t.x.group + g.dx * lane.i, ky = t.y.group + g.dy * lane.j;
  const RowSpan span = query_span(t, g);
  const int slots = span.cols;
  const int stat_slots = (slots + 3) & ~3;  // keeps every stage 16-byte aligned
  const int stage_bytes = 2 * slots * S::kStride + 2 * stat_slots * static_cast<int>(sizeof(float));
  // The query columns that see this key, relative to the staged row.
  const int col_first = first_query(lane.j, t.y.length, g.ky, g.sy) - span.col0;
  const int col_count = last_query(lane.j, t.y.length, g.ky, g.sy) - span.col0 + 1 - col_first;
  const int warp_cols = __reduce_max_sync(0xffffffffu, col_count);

  float key[16], value[16], dk[16], dv[16];
  load_slice<T, D>(token_ptr<T>(a.k, t.batch, kx, ky, t.head), lane.part, key, g.scale_log2);
  load_slice<T, D>(token_ptr<T>(a.v, t.batch, kx, ky, t.head), lane.part, value);
#pragma unroll
  for (int e = 0; e < 16; ++e) dk[e] = dv[e] = 0.f;

  auto load = [&](int step, int buf) {
    const int head = t.head * group_heads + step / span.rows;
    const int row = span.row0 + step % span.rows;
    char* base = smem + buf * stage_bytes;
    stage_pair<T, D, S::kStride>(base, a.q, a.grad_out, t.batch, head, t.x, t.y, g, row, span, slots);
    float* stats = reinterpret_cast<float*>(base + 2 * slots * S::kStride);
    stage_stats(stats, a.lse, a.stats, t.batch, head, t.x, t.y, g, row, span);
    stage_stats(stats + stat_slots, a.delta, a.stats, t.batch, head, t.x, t.y, g, row, span);
  };
  auto compute = [&](int step, int buf) {
    const int row = span.row0 + step % span.rows;
    const int wx = window_start(row, t.x.length, g.kx, g.sx);
    const bool row_used = lane.active && lane.i >= wx && lane.i < wx + g.kx;
    if (!__any_sync(0xffffffffu, row_used)) return;
    const char* base = smem + buf * stage_bytes;
    const float* lse = reinterpret_cast<const float*>(base + 2 * slots * S::kStride);
    const float* delta = lse + stat_slots;
    for (int c = 0; c < warp_cols; ++c) {
      const bool used = row_used && c < col_count;
      const int col = col_first + min(c, col_count - 1);
      const T* query = reinterpret_cast<const T*>(base + col * S::kStride);
      const T* dout = reinterpret_cast<const T*>(base + (slots + col) * S::kStride);
      const float s = group_sum<S::kGroup>(dot_slice<T, D>(query, lane.part, key));
      const float dp = group_sum<S::kGroup>(dot_slice<T, D>(dout, lane.part, value));
      const float p = used ? exp2f(s - lse[col] * kLog2e) : 0.f;
      const float ds = p * (dp - delta[col]);
      axpy_slice<T, D>(dout, lane.part, p, dv);
      axpy_slice<T, D>(query, lane.part, ds, dk);
    }
  };
  pipeline(span.rows * group_heads, load, compute);

  if (!lane.active) return;
  store_slice<T, OutT, D>(token_ptr<OutT>(a.dk, t.batch, kx, ky, t.head), lane.part, dk, g.scale);
  store_slice<T, T, D>(token_ptr<T>(a.dv, t.batch, kx, ky, t.head), lane.part, dv, 1.f);
}

// delta = rowsum(grad_out * out) per (token, head), fp32; one lane group of D / 16 lanes per row.
struct DeltaArgs {
  TokenView out, grad_out;
  float* delta;
  RowStats stats;
  int batch, X, Y, heads;
};

template <typename T, int D>
__global__ void __launch_bounds__(256) delta_kernel(DeltaArgs a) {
  using S = Shape<T, D>;
  const int64_t rows = static_cast<int64_t>(a.batch) * a.X * a.Y * a.heads;
  const int64_t row = (static_cast<int64_t>(blockIdx.x) * blockDim.x + threadIdx.x) / S::kGroup;
  const int part = threadIdx.x % S::kGroup;
  if (row >= rows) return;  // whole lane groups leave together: rows are group-aligned
  int64_t r = row;
  const int h = r % a.heads;
  r /= a.heads;
  const int y = r % a.Y;
  r /= a.Y;
  const int x = r % a.X;
  const int b = r / a.X;
  float o[16];
  load_slice<T, D>(token_ptr<T>(a.out, b, x, y, h), part, o);
  const float partial = dot_slice<T, D>(token_ptr<T>(a.grad_out, b, x, y, h), part, o);
  const unsigned mask = S::kGroup == 32 ? 0xffffffffu : (((1u << S::kGroup) - 1) << (threadIdx.x % 32 / S::kGroup * S::kGroup));
  float sum = partial;
#pragma unroll
  for (int offset = S::kGroup / 2; offset > 0; offset /= 2) sum += __shfl_xor_sync(mask, sum, offset);
  if (part == 0) a.delta[stat_index(a.stats, b, x, y, h)] = sum;
}

}  // namespace surge::na2d::simt
