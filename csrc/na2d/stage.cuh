// Streams one row of neighbour tokens (two tensors, e.g. K and V) per pipeline stage into shared
// memory with cp.async. A CTA walks the rows its tile's windows touch; the row being computed on and
// the next STAGES - 1 rows in flight.
#pragma once

#include "na2d/geometry.cuh"

namespace surge::na2d {

// Rows in flight + the one being computed on. A build-time knob (SURGE_OPS_NA2D_STAGES=N when
// building) so that the depth can be timed without editing the source; 3 unless measured otherwise.
#ifndef SURGE_NA2D_STAGES
#define SURGE_NA2D_STAGES 3
#endif
constexpr int kStages = SURGE_NA2D_STAGES;
static_assert(kStages >= 2 && kStages <= 8, "SURGE_NA2D_STAGES must be 2..8");

// Where a CTA's neighbour rows start and how many tokens each holds.
struct RowSpan {
  int row0, rows;  // in-group rows [row0, row0 + rows)
  int col0, cols;  // in-group columns [col0, col0 + cols)
};

// Copies tokens [col0, col0 + cols) of in-group row `row` of `a` and `b` into `smem`
// (a's `slots` tokens, then b's); slots past `cols` are zero-filled so that masked lanes of a
// tensor-core product multiply zeros, never stale data.
template <typename T, int D, int StrideBytes>
__device__ __forceinline__ void stage_pair(char* smem, const TokenView& a, const TokenView& b, int batch, int head,
                                           const AxisTile& ax, const AxisTile& ay, const Geometry& g, int row,
                                           const RowSpan& span, int slots) {
  constexpr int kChunks = D * static_cast<int>(sizeof(T)) / 16;
  const int per_tensor = slots * kChunks;
  const int x = ax.group + g.dx * row;
  for (int i = threadIdx.x; i < 2 * per_tensor; i += blockDim.x) {
    const int which = i >= per_tensor;
    const int rem = i - which * per_tensor;
    const int j = rem / kChunks;
    const int c = rem - j * kChunks;
    const bool ok = j < span.cols;
    const int y = ay.group + g.dy * (span.col0 + (ok ? j : 0));
    const char* src = reinterpret_cast<const char*>(token_ptr<T>(which ? b : a, batch, x, y, head)) + c * 16;
    cp_async_16(smem + (which * slots + j) * StrideBytes + c * 16, src, ok);
  }
}

// Per-token fp32 scalars (lse, delta) of the same row.
__device__ __forceinline__ void stage_stats(float* smem, const float* stats, const RowStats& s, int batch, int head,
                                            const AxisTile& ax, const AxisTile& ay, const Geometry& g, int row,
                                            const RowSpan& span) {
  const int x = ax.group + g.dx * row;
  for (int j = threadIdx.x; j < span.cols; j += blockDim.x) {
    const int y = ay.group + g.dy * (span.col0 + j);
    cp_async_4(smem + j, stats + stat_index(s, batch, x, y, head), true);
  }
}

// Runs the classic multi-stage loop: `load(step, buffer)` issues the copies of a step, `compute(step,
// buffer)` consumes one. Every thread of the CTA must call it (it holds __syncthreads).
template <typename Load, typename Compute>
__device__ __forceinline__ void pipeline(int steps, Load&& load, Compute&& compute) {
#pragma unroll
  for (int s = 0; s < kStages - 1; ++s) {
    if (s < steps) load(s, s);
    cp_async_commit();
  }
  for (int step = 0; step < steps; ++step) {
    cp_async_wait<kStages - 2>();
    __syncthreads();
    const int next = step + kStages - 1;
    if (next < steps) load(next, next % kStages);
    cp_async_commit();
    compute(step, step % kStages);
  }
}

// The key rows/columns the windows of a query tile touch.
__device__ __forceinline__ RowSpan key_span(const Tile& t, const Geometry& g) {
  const Span rows = key_range(t.x.first, t.x.last, t.x.length, g.kx, g.sx);
  const Span cols = key_range(t.y.first, t.y.last, t.y.length, g.ky, g.sy);
  return {rows.first, rows.count, cols.first, cols.count};
}

// The query rows/columns whose windows hold some key of a key tile (the inverse neighbourhood).
__device__ __forceinline__ RowSpan query_span(const Tile& t, const Geometry& g) {
  const Span rows = query_range(t.x.first, t.x.last, t.x.length, g.kx, g.sx);
  const Span cols = query_range(t.y.first, t.y.last, t.y.length, g.ky, g.sy);
  return {rows.first, rows.count, cols.first, cols.count};
}

}  // namespace surge::na2d
