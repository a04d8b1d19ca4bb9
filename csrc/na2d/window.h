// NATTEN's neighbourhood rule along one axis of one dilation group (in-group coordinates), its inverse,
// and the spans an 8-position tile touches. Plain integer arithmetic with no CUDA types, compiled for the
// device by the kernels and for the host by a test that checks these very functions against the torch
// reference (tests/surge_ops/test_cuda_window_rule.py): the index math is verified without a GPU.
//
// Stride groups queries: positions [m * stride, (m + 1) * stride) use the window of their leader
// min(m * stride + stride / 2, length - 1); with stride 1 every query is its own leader.
#pragma once

#if defined(__CUDACC__)
#define SURGE_WINDOW_FN __host__ __device__ __forceinline__
#else
#define SURGE_WINDOW_FN inline
#endif

namespace surge::na2d {

constexpr int kTile = 8;  // positions per tile along each axis

SURGE_WINDOW_FN int imin(int a, int b) { return a < b ? a : b; }
SURGE_WINDOW_FN int imax(int a, int b) { return a > b ? a : b; }

// The query whose window query i uses (i < length).
// (Stride 1 skips the division: the dk/dv kernels evaluate this per score.)
SURGE_WINDOW_FN int leader(int i, int length, int stride) {
  return stride == 1 ? i : imin(i / stride * stride + stride / 2, length - 1);
}

// First key of the window of query i (non-causal): every query sees exactly `kernel` keys, windows
// shifted inward at the borders.
SURGE_WINDOW_FN int window_start(int i, int length, int kernel, int stride) {
  return imin(imax(leader(i, length, stride) - kernel / 2, 0), length - kernel);
}

// The leaders whose windows hold key c form the contiguous range [first_leader, last_leader] (the
// queries themselves when stride is 1).
SURGE_WINDOW_FN int first_leader(int c, int kernel) { return c - kernel + 1 <= 0 ? 0 : c - kernel + 1 + kernel / 2; }

SURGE_WINDOW_FN int last_leader(int c, int length, int kernel) {
  return c >= length - kernel ? length - 1 : imin(c + kernel / 2, length - 1);
}

// The queries that see key c form the contiguous range [first_query, last_query]: the stride groups
// whose leader lies in [first_leader, last_leader]. Leaders grow with the group and only the last group's
// can be clamped to length - 1, which is why the closed forms below hold. Empty (first > last) when no
// leader's window holds c, which NATTEN's stride <= kernel rules out but the kernels tolerate.
SURGE_WINDOW_FN int first_query(int c, int length, int kernel, int stride) {
  const int groups = (length + stride - 1) / stride;
  const int g = (imax(first_leader(c, kernel) - stride / 2, 0) + stride - 1) / stride;
  return g < groups ? g * stride : length;
}

SURGE_WINDOW_FN int last_query(int c, int length, int kernel, int stride) {
  const int groups = (length + stride - 1) / stride;
  const int last = last_leader(c, length, kernel);
  if (last >= length - 1) return length - 1;
  if (last < stride / 2) return -1;
  const int g = imin((last - stride / 2) / stride, groups - 1);
  return imin(g * stride + stride - 1, length - 1);
}

// A range of in-group positions [first, first + count).
struct Span {
  int first, count;
};

// The keys the windows of queries [first, last] touch.
SURGE_WINDOW_FN Span key_range(int first, int last, int length, int kernel, int stride) {
  const int start = window_start(first, length, kernel, stride);
  return {start, window_start(last, length, kernel, stride) + kernel - start};
}

// The queries that see some key of [first, last] (count 0 when none does).
SURGE_WINDOW_FN Span query_range(int first, int last, int length, int kernel, int stride) {
  const int start = first_query(first, length, kernel, stride);
  return {start, imax(last_query(last, length, kernel, stride) + 1 - start, 0)};
}

// Bounds on a tile's spans (sizing shared memory). A query's leader lies in [i - (stride - 1 - stride / 2),
// i + stride / 2], so a tile's windows start at most kTile + stride - 2 apart; a key tile's queries extend
// stride - 1 beyond the leaders that see it, whose spread is kTile + 2 (kernel - 1) at most (both border
// clamps can apply to one tile).
SURGE_WINDOW_FN int max_key_count(int kernel, int stride) { return kTile + kernel - 1 + stride - 1; }

SURGE_WINDOW_FN int max_query_count(int kernel, int stride, int length) {
  return imin(kTile + 2 * (kernel - 1) + stride - 1, length);
}

}  // namespace surge::na2d
