// Tensor-core neighbourhood attention: forward, dq and dk/dv. bf16/fp16 through mma.sync m16n8k16,
// fp32 through TF32 (m16n8k8, operands rounded to nearest by cvt.rna), always with fp32 accumulation.
//
// A CTA (4 warps) owns an 8 x 8 tile of tokens in dilation-group coordinates; warp w owns tile rows
// 2w and 2w + 1, i.e. 16 tokens = the 16 rows of an mma tile (row m <-> tile row 2w + m / 8, column
// m % 8). The neighbour rows the tile's windows touch are streamed through shared memory one row per
// pipeline stage (stage.cuh); a staged row is padded to a multiple of 16 tokens (zero-filled) and is
// multiplied densely in chunks of 16 tokens, and every score outside a token's k x k window is masked.
// With k = 9 a staged key row is exactly one 16-key chunk, so a query tile costs 10 chunks per warp.
// Staged tokens are padded by 16 bytes so that ldmatrix's eight row addresses hit distinct banks.
//
// One k-step of either mma is 32 bytes of a token (16 bf16 or 8 tf32), so the Q K^T fragments are
// loaded by the same ldmatrix addresses for both (an 8 x 8 b16 matrix is 8 rows x 4 fp32 words, and
// lane l receives word l % 4 of row l / 4: exactly the tf32 A/B fragment element). Only P V differs:
// see accumulate_tf32.
#pragma once

#include <type_traits>

#include "na2d/stage.cuh"

namespace surge::na2d::mma {

constexpr int kWarps = 4;
constexpr int kThreads = 32 * kWarps;
constexpr int kChunk = 16;

template <typename T, int D>
struct Shape {
  static constexpr int kStride = D * static_cast<int>(sizeof(T)) + 16;  // bytes per staged token
  static constexpr int kSlices = D * static_cast<int>(sizeof(T)) / 32;   // 32-byte k-steps over the head dim
  static constexpr int kTiles = D / 8;                                    // n-tiles over the head dim
};

// The tile's own 64 tokens of two tensors (zeros for tokens past the map's edge), row-major.
template <typename T, int D, int Tensors>
__device__ __forceinline__ void stage_tile(char* smem, const TokenView& a, const TokenView& b, const Tile& t,
                                           int head, const Geometry& g) {
  using S = Shape<T, D>;
  constexpr int kChunks = D * static_cast<int>(sizeof(T)) / 16;
  constexpr int kPerTensor = kTile * kTile * kChunks;
  for (int i = threadIdx.x; i < Tensors * kPerTensor; i += blockDim.x) {
    const int which = i >= kPerTensor;
    const int rem = i - which * kPerTensor;
    const int token = rem / kChunks, c = rem % kChunks;
    const int ti = t.x.first + token / kTile, tj = t.y.first + token % kTile;
    const bool ok = ti < t.x.length && tj < t.y.length;
    const int x = t.x.group + g.dx * min(ti, t.x.length - 1), y = t.y.group + g.dy * min(tj, t.y.length - 1);
    const char* src = reinterpret_cast<const char*>(token_ptr<T>(which ? b : a, t.batch, x, y, head)) + c * 16;
    cp_async_16(smem + (which * kTile * kTile + token) * S::kStride + c * 16, src, ok);
  }
}

template <typename T, int D>
using Fragments = uint32_t[Shape<T, D>::kSlices][4];

// Operand registers as the mma wants them: 16-bit pairs as loaded, fp32 rounded to tf32.
template <typename T, int N>
__device__ __forceinline__ void as_operands(uint32_t (&r)[N]) {
  if constexpr (std::is_same_v<T, float>) {
#pragma unroll
    for (int i = 0; i < N; ++i) r[i] = to_tf32(r[i]);
  }
}

// One 32-byte k-step: D[16 x 8] += A[16 x k] * B[k x 8].
template <typename T>
__device__ __forceinline__ void mma_step(float (&d)[4], const uint32_t (&a)[4], uint32_t b0, uint32_t b1) {
  if constexpr (std::is_same_v<T, float>) mma_1688_tf32(d, a, b0, b1);
  else mma_16816<T>(d, a, b0, b1);
}

// A-operand fragments (16 rows x D) of warp `warp`'s 16 tile tokens.
template <typename T, int D>
__device__ __forceinline__ void load_a_fragments(Fragments<T, D>& frag, const char* tile, int warp) {
  using S = Shape<T, D>;
  const int lane = threadIdx.x % 32;
  const int row = 16 * warp + lane % 8 + 8 * (lane / 8 % 2);
#pragma unroll
  for (int ks = 0; ks < S::kSlices; ++ks) {
    ldmatrix_x4(frag[ks], tile + row * S::kStride + ks * 32 + 16 * (lane / 16));
    as_operands<T>(frag[ks]);
  }
}

// acc[16 x 16 tokens of a chunk] = A[16 x D] * B^T, B = 16 staged tokens (row-major, D contiguous).
template <typename T, int D>
__device__ __forceinline__ void scores(float (&acc)[2][4], const Fragments<T, D>& a, const char* chunk) {
  using S = Shape<T, D>;
  const int lane = threadIdx.x % 32;
  const char* row = chunk + (lane % 8 + 8 * (lane / 16)) * S::kStride + 8 * (lane / 8 % 2) * 2;
#pragma unroll
  for (int n = 0; n < 2; ++n)
#pragma unroll
    for (int e = 0; e < 4; ++e) acc[n][e] = 0.f;
#pragma unroll
  for (int ks = 0; ks < S::kSlices; ++ks) {
    uint32_t b[4];
    ldmatrix_x4(b, row + ks * 32);
    as_operands<T>(b);
    mma_step<T>(acc[0], a[ks], b[0], b[1]);
    mma_step<T>(acc[1], a[ks], b[2], b[3]);
  }
}

// TF32 P V. ldmatrix.trans moves 16-bit elements, so it cannot transpose fp32 V; and the tf32 A
// fragment (lane (g, t) holds columns t and t + 4) is not the accumulator's (columns 2t, 2t + 1). The
// contraction order is free, so k-index t of an 8-key step stands for key 2t and t + 4 for key 2t + 1:
// P's accumulator registers are then the A fragment as they are, and B is two scalar shared-memory
// reads per mma (rows 2t / 2t + 1, column g: distinct banks with the 16-byte row padding).
template <int D>
__device__ __forceinline__ void accumulate_tf32(float (&acc)[D / 8][4], const float (&p)[2][4], const char* chunk) {
  using S = Shape<float, D>;
  const int g = threadIdx.x % 32 / 4, t = threadIdx.x % 4;
#pragma unroll
  for (int n = 0; n < 2; ++n) {
    const uint32_t a[4] = {to_tf32(p[n][0]), to_tf32(p[n][2]), to_tf32(p[n][1]), to_tf32(p[n][3])};
    const float* even = reinterpret_cast<const float*>(chunk + (8 * n + 2 * t) * S::kStride) + g;
    const float* odd = reinterpret_cast<const float*>(chunk + (8 * n + 2 * t + 1) * S::kStride) + g;
#pragma unroll
    for (int dt = 0; dt < D / 8; ++dt) mma_1688_tf32(acc[dt], a, to_tf32(even[8 * dt]), to_tf32(odd[8 * dt]));
  }
}

// acc[16 x D] += P[16 x 16 tokens] * B, B = the same 16 staged tokens (rows of D); 16-bit P and B.
template <typename T, int D>
__device__ __forceinline__ void accumulate_16bit(float (&acc)[D / 8][4], const float (&p)[2][4], const char* chunk) {
  using S = Shape<T, D>;
  const int lane = threadIdx.x % 32;
  const uint32_t a[4] = {pack2<T>(p[0][0], p[0][1]), pack2<T>(p[0][2], p[0][3]), pack2<T>(p[1][0], p[1][1]),
                         pack2<T>(p[1][2], p[1][3])};
  const char* row = chunk + (lane % 8 + 8 * (lane / 8 % 2)) * S::kStride + 8 * (lane / 16) * 2;
#pragma unroll
  for (int dp = 0; dp < S::kSlices; ++dp) {
    uint32_t b[4];
    ldmatrix_x4_trans(b, row + dp * 32);
    mma_16816<T>(acc[2 * dp], a, b[0], b[1]);
    mma_16816<T>(acc[2 * dp + 1], a, b[2], b[3]);
  }
}

template <typename T, int D>
__device__ __forceinline__ void accumulate(float (&acc)[D / 8][4], const float (&p)[2][4], const char* chunk) {
  if constexpr (std::is_same_v<T, float>) accumulate_tf32<D>(acc, p, chunk);
  else accumulate_16bit<T, D>(acc, p, chunk);
}

// Column (0..15) inside a chunk of accumulator element (n-tile n, element e) of this lane.
__device__ __forceinline__ int chunk_col(int n, int e) { return 8 * n + 2 * (threadIdx.x % 4) + (e & 1); }

// Rows of this lane inside its warp's 16: lane / 4 (elements 0, 1) and lane / 4 + 8 (elements 2, 3).
struct WarpRows {
  int i[2];      // in-group tile rows of the lane's two accumulator rows (clamped)
  bool valid[2]; // token exists
  int j;         // in-group column (shared by both rows), clamped
  bool live;     // the warp has at least one real token
};

__device__ __forceinline__ WarpRows warp_rows(const Tile& t, int warp) {
  WarpRows w;
  const int j = t.y.first + (threadIdx.x % 32) / 4;
#pragma unroll
  for (int r = 0; r < 2; ++r) {
    const int i = t.x.first + 2 * warp + r;
    w.valid[r] = i < t.x.length && j < t.y.length;
    w.i[r] = min(i, t.x.length - 1);
  }
  w.j = min(j, t.y.length - 1);
  w.live = t.x.first + 2 * warp < t.x.length;
  return w;
}

template <typename T>
__device__ __forceinline__ void store_pair(T* p, float a, float b) {
  *reinterpret_cast<uint32_t*>(p) = pack2<T>(a, b);
}

__device__ __forceinline__ void store_pair(float* p, float a, float b) { *reinterpret_cast<float2*>(p) = make_float2(a, b); }

// Writes the lane's part of a 16 x D accumulator tile, times `factor[row]`.
template <typename OutT, int D>
__device__ __forceinline__ void store_rows(const MutableTokenView& view, const Tile& t, const WarpRows& w, int head,
                                           const float (&acc)[D / 8][4], const float (&factor)[2], const Geometry& g) {
#pragma unroll
  for (int r = 0; r < 2; ++r) {
    if (!w.valid[r]) continue;
    OutT* token = token_ptr<OutT>(view, t.batch, t.x.group + g.dx * w.i[r], t.y.group + g.dy * w.j, head);
#pragma unroll
    for (int n = 0; n < D / 8; ++n)
      store_pair(token + 8 * n + 2 * (threadIdx.x % 4), acc[n][2 * r] * factor[r], acc[n][2 * r + 1] * factor[r]);
  }
}

struct ForwardArgs {
  TokenView q, k, v;
  MutableTokenView out;
  float* lse;
  RowStats stats;
  Geometry g;
};

template <typename T, int D>
__global__ void __launch_bounds__(kThreads) forward_kernel(ForwardArgs a) {
  using S = Shape<T, D>;
  extern __shared__ __align__(16) char smem[];
  const Geometry& g = a.g;
  const Tile t = decode_tile(g);
  if (tile_empty(t)) return;
  const int warp = threadIdx.x / 32;
  const int kv_head = t.head / (g.heads / g.kv_heads);
  const RowSpan span = key_span(t, g);
  const int chunks = (span.cols + kChunk - 1) / kChunk;
  const int slots = chunks * kChunk;
  char* tile = smem;  // the query tile
  char* stages = smem + kTile * kTile * S::kStride;
  const int stage_bytes = 2 * slots * S::kStride;

  const WarpRows w = warp_rows(t, warp);
  int win_x[2];
#pragma unroll
  for (int r = 0; r < 2; ++r) win_x[r] = window_start(w.i[r], t.x.length, g.kx, g.sx);
  const int win_y = window_start(w.j, t.y.length, g.ky, g.sy) - span.col0;

  Fragments<T, D> qf;
  float acc[S::kTiles][4];
#pragma unroll
  for (int n = 0; n < S::kTiles; ++n)
#pragma unroll
    for (int e = 0; e < 4; ++e) acc[n][e] = 0.f;
  float m[2] = {-INFINITY, -INFINITY}, l[2] = {0.f, 0.f};

  stage_tile<T, D, 1>(tile, a.q, a.q, t, t.head, g);
  auto load = [&](int step, int buf) {
    stage_pair<T, D, S::kStride>(stages + buf * stage_bytes, a.k, a.v, t.batch, kv_head, t.x, t.y, g,
                                 span.row0 + step, span, slots);
  };
  auto compute = [&](int step, int buf) {
    const int row = span.row0 + step;
    char* keys = stages + buf * stage_bytes;
    if (step == 0) load_a_fragments<T, D>(qf, tile, warp);
    bool row_used[2];
#pragma unroll
    for (int r = 0; r < 2; ++r) row_used[r] = row >= win_x[r] && row < win_x[r] + g.kx;
    if (!w.live || !(row_used[0] || row_used[1])) return;
    const char* values = keys + slots * S::kStride;
    for (int ch = 0; ch < chunks; ++ch) {
      float s[2][4];
      scores<T, D>(s, qf, keys + ch * kChunk * S::kStride);
      float row_max[2] = {-INFINITY, -INFINITY};
#pragma unroll
      for (int n = 0; n < 2; ++n)
#pragma unroll
        for (int e = 0; e < 4; ++e) {
          const int col = ch * kChunk + chunk_col(n, e) - win_y;
          const bool ok = row_used[e >> 1] && col >= 0 && col < g.ky;
          s[n][e] = ok ? s[n][e] * g.scale_log2 : -INFINITY;
          row_max[e >> 1] = fmaxf(row_max[e >> 1], s[n][e]);
        }
      float base[2], rescale[2];
#pragma unroll
      for (int r = 0; r < 2; ++r) {
        row_max[r] = group_max<4>(row_max[r]);
        const float m_new = fmaxf(m[r], row_max[r]);
        base[r] = m_new == -INFINITY ? 0.f : m_new;
        rescale[r] = exp2f(m[r] - base[r]);
        m[r] = m_new;
        l[r] *= rescale[r];
      }
#pragma unroll
      for (int n = 0; n < 2; ++n)
#pragma unroll
        for (int e = 0; e < 4; ++e) {
          s[n][e] = exp2f(s[n][e] - base[e >> 1]);
          l[e >> 1] += s[n][e];
        }
#pragma unroll
      for (int n = 0; n < S::kTiles; ++n)
#pragma unroll
        for (int e = 0; e < 4; ++e) acc[n][e] *= rescale[e >> 1];
      accumulate<T, D>(acc, s, values + ch * kChunk * S::kStride);
    }
  };
  pipeline(span.rows, load, compute);

  float inv[2];
#pragma unroll
  for (int r = 0; r < 2; ++r) {
    l[r] = group_sum<4>(l[r]);
    inv[r] = 1.f / l[r];
  }
  store_rows<T, D>(a.out, t, w, t.head, acc, inv, g);
  if (threadIdx.x % 4 == 0) {
#pragma unroll
    for (int r = 0; r < 2; ++r)
      if (w.valid[r])
        a.lse[stat_index(a.stats, t.batch, t.x.group + g.dx * w.i[r], t.y.group + g.dy * w.j, t.head)] =
            (m[r] + log2f(l[r])) * kLn2;
  }
}

struct BackwardArgs {
  TokenView q, k, v, grad_out;
  const float* lse;
  const float* delta;
  RowStats stats;
  MutableTokenView dq, dk, dv;
  Geometry g;
};

template <typename T, typename OutT, int D>
__global__ void __launch_bounds__(kThreads) dq_kernel(BackwardArgs a) {
  using S = Shape<T, D>;
  extern __shared__ __align__(16) char smem[];
  const Geometry& g = a.g;
  const Tile t = decode_tile(g);
  if (tile_empty(t)) return;
  const int warp = threadIdx.x / 32;
  const int kv_head = t.head / (g.heads / g.kv_heads);
  const RowSpan span = key_span(t, g);
  const int chunks = (span.cols + kChunk - 1) / kChunk;
  const int slots = chunks * kChunk;
  char* tile = smem;  // q tile, then grad_out tile
  char* stages = smem + 2 * kTile * kTile * S::kStride;
  const int stage_bytes = 2 * slots * S::kStride;

  const WarpRows w = warp_rows(t, warp);
  int win_x[2];
  float lse2[2], delta[2];
#pragma unroll
  for (int r = 0; r < 2; ++r) {
    win_x[r] = window_start(w.i[r], t.x.length, g.kx, g.sx);
    const int64_t stat = stat_index(a.stats, t.batch, t.x.group + g.dx * w.i[r], t.y.group + g.dy * w.j, t.head);
    lse2[r] = a.lse[stat] * kLog2e;
    delta[r] = a.delta[stat];
  }
  const int win_y = window_start(w.j, t.y.length, g.ky, g.sy) - span.col0;

  Fragments<T, D> qf, of;
  float acc[S::kTiles][4];
#pragma unroll
  for (int n = 0; n < S::kTiles; ++n)
#pragma unroll
    for (int e = 0; e < 4; ++e) acc[n][e] = 0.f;

  stage_tile<T, D, 2>(tile, a.q, a.grad_out, t, t.head, g);
  auto load = [&](int step, int buf) {
    stage_pair<T, D, S::kStride>(stages + buf * stage_bytes, a.k, a.v, t.batch, kv_head, t.x, t.y, g,
                                 span.row0 + step, span, slots);
  };
  auto compute = [&](int step, int buf) {
    if (step == 0) {
      load_a_fragments<T, D>(qf, tile, warp);
      load_a_fragments<T, D>(of, tile + kTile * kTile * S::kStride, warp);
    }
    const int row = span.row0 + step;
    bool row_used[2];
#pragma unroll
    for (int r = 0; r < 2; ++r) row_used[r] = row >= win_x[r] && row < win_x[r] + g.kx;
    if (!w.live || !(row_used[0] || row_used[1])) return;
    const char* keys = stages + buf * stage_bytes;
    const char* values = keys + slots * S::kStride;
    for (int ch = 0; ch < chunks; ++ch) {
      float s[2][4], dp[2][4];
      scores<T, D>(s, qf, keys + ch * kChunk * S::kStride);
      scores<T, D>(dp, of, values + ch * kChunk * S::kStride);
#pragma unroll
      for (int n = 0; n < 2; ++n)
#pragma unroll
        for (int e = 0; e < 4; ++e) {
          const int col = ch * kChunk + chunk_col(n, e) - win_y;
          const bool ok = row_used[e >> 1] && col >= 0 && col < g.ky;
          const float p = exp2f(s[n][e] * g.scale_log2 - lse2[e >> 1]);
          s[n][e] = ok ? p * (dp[n][e] - delta[e >> 1]) : 0.f;
        }
      accumulate<T, D>(acc, s, keys + ch * kChunk * S::kStride);
    }
  };
  pipeline(span.rows, load, compute);

  const float factor[2] = {g.scale, g.scale};
  store_rows<OutT, D>(a.dq, t, w, t.head, acc, factor, g);
}

// Key-centric: a CTA owns a tile of keys of one kv head and streams the query rows of its inverse
// neighbourhood (for every query head sharing that kv head): dk and dv are plain sums, no atomics.
template <typename T, typename OutT, int D>
__global__ void __launch_bounds__(kThreads) dkdv_kernel(BackwardArgs a) {
  using S = Shape<T, D>;
  extern __shared__ __align__(16) char smem[];
  const Geometry& g = a.g;
  const Tile t = decode_tile(g);  // t.head is the kv head
  if (tile_empty(t)) return;
  const int warp = threadIdx.x / 32;
  const int group_heads = g.heads / g.kv_heads;
  const RowSpan span = query_span(t, g);
  const int chunks = (span.cols + kChunk - 1) / kChunk;
  const int slots = chunks * kChunk;
  char* tile = smem;  // k tile, then v tile
  char* stages = smem + 2 * kTile * kTile * S::kStride;
  const int stage_bytes = 2 * slots * S::kStride + 2 * slots * static_cast<int>(sizeof(float));

  const WarpRows w = warp_rows(t, warp);  // rows = keys here

  Fragments<T, D> kf, vf;
  float dk[S::kTiles][4], dv[S::kTiles][4];
#pragma unroll
  for (int n = 0; n < S::kTiles; ++n)
#pragma unroll
    for (int e = 0; e < 4; ++e) dk[n][e] = dv[n][e] = 0.f;

  stage_tile<T, D, 2>(tile, a.k, a.v, t, t.head, g);
  auto load = [&](int step, int buf) {
    const int head = t.head * group_heads + step / span.rows;
    const int row = span.row0 + step % span.rows;
    char* base = stages + buf * stage_bytes;
    stage_pair<T, D, S::kStride>(base, a.q, a.grad_out, t.batch, head, t.x, t.y, g, row, span, slots);
    float* stats = reinterpret_cast<float*>(base + 2 * slots * S::kStride);
    stage_stats(stats, a.lse, a.stats, t.batch, head, t.x, t.y, g, row, span);
    stage_stats(stats + slots, a.delta, a.stats, t.batch, head, t.x, t.y, g, row, span);
  };
  auto compute = [&](int step, int buf) {
    if (step == 0) {
      load_a_fragments<T, D>(kf, tile, warp);
      load_a_fragments<T, D>(vf, tile + kTile * kTile * S::kStride, warp);
    }
    const int row = span.row0 + step % span.rows;
    const int wx = window_start(row, t.x.length, g.kx, g.sx);
    bool row_used[2];
#pragma unroll
    for (int r = 0; r < 2; ++r) row_used[r] = w.i[r] >= wx && w.i[r] < wx + g.kx;
    if (!w.live || !(row_used[0] || row_used[1])) return;
    const char* queries = stages + buf * stage_bytes;
    const char* douts = queries + slots * S::kStride;
    const float* lse = reinterpret_cast<const float*>(douts + slots * S::kStride);
    const float* delta = lse + slots;
    for (int ch = 0; ch < chunks; ++ch) {
      float s[2][4], dp[2][4];
      scores<T, D>(s, kf, queries + ch * kChunk * S::kStride);
      scores<T, D>(dp, vf, douts + ch * kChunk * S::kStride);
#pragma unroll
      for (int n = 0; n < 2; ++n)
#pragma unroll
        for (int h = 0; h < 2; ++h) {
          // Both accumulator rows (keys) of the lane share its query column; row r is element 2r + h.
          const int col = ch * kChunk + chunk_col(n, h);
          const int staged = min(col, span.cols - 1);
          const int start = window_start(span.col0 + staged, t.y.length, g.ky, g.sy);
          const bool col_ok = col < span.cols && w.j >= start && w.j < start + g.ky;
          const float lse2 = lse[staged] * kLog2e, dl = delta[staged];
#pragma unroll
          for (int r = 0; r < 2; ++r) {
            const int el = 2 * r + h;
            const bool ok = col_ok && row_used[r];
            const float p = ok ? exp2f(s[n][el] * g.scale_log2 - lse2) : 0.f;
            dp[n][el] = ok ? p * (dp[n][el] - dl) : 0.f;
            s[n][el] = p;
          }
        }
      accumulate<T, D>(dv, s, douts + ch * kChunk * S::kStride);
      accumulate<T, D>(dk, dp, queries + ch * kChunk * S::kStride);
    }
  };
  pipeline(span.rows * group_heads, load, compute);

  const float dk_factor[2] = {g.scale, g.scale}, dv_factor[2] = {1.f, 1.f};
  store_rows<OutT, D>(a.dk, t, w, t.head, dk, dk_factor, g);
  store_rows<T, D>(a.dv, t, w, t.head, dv, dv_factor, g);
}

}  // namespace surge::na2d::mma
