// Neighbourhood geometry shared by every na2d kernel: the problem (dilation groups, NATTEN's window rule
// per axis from window.h), tile decoding and the strided token views the kernels read and write.
#pragma once

#include "common/common.cuh"
#include "na2d/window.h"

namespace surge::na2d {

// Tokens are 8 x 8 tiles in dilation-group coordinates: one CTA = one tile of one (batch, head, group).
constexpr int kMaxKernel = limits::kMaxKernel;

// [B, X, Y, H, D] with the head dim contiguous; strides in elements.
struct TokenView {
  const void* ptr;
  int64_t sb, sx, sy, sh;
};

struct MutableTokenView {
  void* ptr;
  int64_t sb, sx, sy, sh;
};

// lse / delta: [B, X, Y, H] fp32, contiguous.
struct RowStats {
  int64_t sb, sx, sy;  // strides in elements; the head stride is 1
};

struct Geometry {
  int batch, X, Y, heads, kv_heads;
  int kx, ky, dx, dy;
  int sx, sy;            // query stride (NATTEN's): a group of sx x sy queries shares its leader's window
  int tiles_x, tiles_y;  // tiles per dilation group (the largest group) along each axis
  float scale;           // softmax scale
  float scale_log2;      // scale * log2(e): scores live in the log2 domain
};

__host__ __device__ __forceinline__ int group_length(int length, int dilation, int group) {
  return (length - group + dilation - 1) / dilation;
}

// One axis of a CTA's tile: dilation group, its length, and the tile's first in-group index.
struct AxisTile {
  int group, length, first, last;  // [first, last] are the tile's valid in-group indices
};

struct Tile {
  AxisTile x, y;
  int batch, head;
};

__device__ __forceinline__ Tile decode_tile(const Geometry& g) {
  int idx = blockIdx.x;
  const int ty = idx % g.tiles_y;
  idx /= g.tiles_y;
  const int gy = idx % g.dy;
  idx /= g.dy;
  const int tx = idx % g.tiles_x;
  const int gx = idx / g.tiles_x;
  Tile t;
  t.x.group = gx;
  t.x.length = group_length(g.X, g.dx, gx);
  t.x.first = tx * kTile;
  t.x.last = min(t.x.first + kTile - 1, t.x.length - 1);
  t.y.group = gy;
  t.y.length = group_length(g.Y, g.dy, gy);
  t.y.first = ty * kTile;
  t.y.last = min(t.y.first + kTile - 1, t.y.length - 1);
  t.head = blockIdx.y;
  t.batch = blockIdx.z;
  return t;
}

// A tile is empty when a smaller dilation group has fewer tiles than the largest one.
__device__ __forceinline__ bool tile_empty(const Tile& t) {
  return t.x.first >= t.x.length || t.y.first >= t.y.length;
}

template <typename T>
__device__ __forceinline__ const T* token_ptr(const TokenView& v, int b, int x, int y, int h) {
  return static_cast<const T*>(v.ptr) + b * v.sb + x * v.sx + y * v.sy + h * v.sh;
}

template <typename T>
__device__ __forceinline__ T* token_ptr(const MutableTokenView& v, int b, int x, int y, int h) {
  return static_cast<T*>(v.ptr) + b * v.sb + x * v.sx + y * v.sy + h * v.sh;
}

__device__ __forceinline__ int64_t stat_index(const RowStats& s, int b, int x, int y, int h) {
  return b * s.sb + x * s.sx + y * s.sy + h;
}

}  // namespace surge::na2d
