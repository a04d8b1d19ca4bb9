// QK-LayerNorm + 2-D RoPE of the fused NAD attention core (DESIGN section 2): the row passes of
// qknorm_rope.cu. (Until 2026-12-24 the tensor-core forward also applied it to its query tile and staged
// key rows in shared memory, the "staged" and "key-prepass" variants; the row pass won, docs/kernels.md.)
//
// Rounding follows the torch reference: LayerNorm in fp32, rounded to the input dtype (F.layer_norm
// returns it), the rotation of those rounded values in fp32, rounded again.
#pragma once

#include "na2d/geometry.cuh"

namespace surge::na2d {

struct NormArgs {
  const float* params = nullptr;  // [4, D] fp32: q weight, q bias, k weight, k bias; nullptr: no normalisation
  const float* freqs = nullptr;   // [D / 4] rotation frequencies; nullptr: no RoPE
  float eps = 0.f;
};

// Rotation angle of the pair holding channel c of the token at map position (x, y): the first D / 4
// pairs turn with the row, the rest with the column.
template <int D>
__device__ __forceinline__ float rope_angle(const float* freqs, int c, int x, int y) {
  const int pair = c / 2, bands = D / 4;
  return pair < bands ? static_cast<float>(x) * freqs[pair] : static_cast<float>(y) * freqs[pair - bands];
}

// 8 consecutive channels as fp32 (16-bit types: one 16-byte access; fp32: two); 16-byte aligned.
template <typename T>
__device__ __forceinline__ void load_eight(const T* src, float (&v)[8]) {
  alignas(16) T raw[8];
#pragma unroll
  for (int c = 0; c < 8 * static_cast<int>(sizeof(T)) / 16; ++c)
    reinterpret_cast<uint4*>(raw)[c] = reinterpret_cast<const uint4*>(src)[c];
#pragma unroll
  for (int e = 0; e < 8; ++e) v[e] = to_float(raw[e]);
}

template <typename T>
__device__ __forceinline__ void store_eight(T* dst, const float (&v)[8]) {
  alignas(16) T raw[8];
#pragma unroll
  for (int e = 0; e < 8; ++e) raw[e] = from_float<T>(v[e]);
#pragma unroll
  for (int c = 0; c < 8 * static_cast<int>(sizeof(T)) / 16; ++c)
    reinterpret_cast<uint4*>(dst)[c] = reinterpret_cast<const uint4*>(raw)[c];
}

// Mean and 1 / sqrt(var + eps) of a D-channel row held N channels a thread by `Group` consecutive threads.
template <int Group, int D, int N>
__device__ __forceinline__ void group_moments(const float (&v)[N], float eps, float& mean, float& rstd) {
  float sum = 0.f;
#pragma unroll
  for (int e = 0; e < N; ++e) sum += v[e];
  mean = group_sum<Group>(sum) / D;
  float sq = 0.f;
#pragma unroll
  for (int e = 0; e < N; ++e) sq += (v[e] - mean) * (v[e] - mean);
  rstd = rsqrtf(group_sum<Group>(sq) / D + eps);
}

// Normalises (and rotates) `count` tokens: token r is read from `src(r)` and written to `dst(r)` (16-byte
// aligned pointers, possibly the same place), with the q (`which` = 0) or k (1) parameters;
// `position(r, x, y)` gives token r's map coordinates. D / 8 consecutive threads own a token, 8 channels
// (4 rotation pairs, one or two 16-byte chunks) each, so 128 threads do 16 tokens of D = 64 per pass.
// Every thread of the block must call it (warp shuffles over full warps).
template <typename T, int D, typename Src, typename Dst, typename Position>
__device__ __forceinline__ void normalize_tokens(int count, const NormArgs& n, int which, Src&& src, Dst&& dst,
                                                 Position&& position) {
  constexpr int kGroup = D / 8;
  static_assert(kGroup >= 2 && kGroup <= 32 && 32 % kGroup == 0, "normalize_tokens: D must be 16..256, a power of two");
  const int part = threadIdx.x % kGroup;
  const float* weight = n.params + 2 * which * D + part * 8;
  const float* bias = weight + D;
  for (int base = 0; base < count; base += static_cast<int>(blockDim.x) / kGroup) {
    const int r = base + static_cast<int>(threadIdx.x) / kGroup;
    const bool live = r < count;  // idle groups still join the shuffles, with zeros
    float v[8] = {};
    if (live) load_eight(reinterpret_cast<const T*>(src(r)) + part * 8, v);
    float mean, rstd;
    group_moments<kGroup, D>(v, n.eps, mean, rstd);
    int px = 0, py = 0;
    if (live) position(r, px, py);
#pragma unroll
    for (int e = 0; e < 8; e += 2) {
      const float a = to_float(from_float<T>((v[e] - mean) * rstd * weight[e] + bias[e]));
      const float b = to_float(from_float<T>((v[e + 1] - mean) * rstd * weight[e + 1] + bias[e + 1]));
      float s = 0.f, c = 1.f;
      if (n.freqs != nullptr) sincosf(rope_angle<D>(n.freqs, part * 8 + e, px, py), &s, &c);
      v[e] = a * c - b * s;
      v[e + 1] = b * c + a * s;
    }
    if (live) store_eight(reinterpret_cast<T*>(dst(r)) + part * 8, v);
  }
}

}  // namespace surge::na2d
