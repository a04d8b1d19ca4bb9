// QK-LayerNorm + 2-D RoPE of the fused NAD attention core (DESIGN section 2), shared by the row passes
// of qknorm_rope.cu and by the tensor-core forward, which applies it to the query tile and to each
// staged key row in shared memory, so that the normalised q and k never go to global memory.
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
  bool keys = true;  // false: k arrives normalised (a row pass wrote it) and only the query tile is normalised
};

// Rotation angle of the pair holding channel c of the token at map position (x, y): the first D / 4
// pairs turn with the row, the rest with the column.
template <int D>
__device__ __forceinline__ float rope_angle(const float* freqs, int c, int x, int y) {
  const int pair = c / 2, bands = D / 4;
  return pair < bands ? static_cast<float>(x) * freqs[pair] : static_cast<float>(y) * freqs[pair - bands];
}

// Normalises (and rotates) in place `count` staged 16-bit tokens, token r at `tokens + r * stride_bytes`,
// with the q (`which` = 0) or k (1) parameters; `position(r, x, y)` gives token r's map coordinates.
// D / 8 consecutive threads own a token, 8 channels (4 rotation pairs) each, so a 128-thread CTA does
// 16 tokens of D = 64 per pass. Every thread of the CTA must call it (warp shuffles over full warps);
// the caller synchronises before the tokens are read.
template <typename T, int D, typename Position>
__device__ __forceinline__ void normalize_staged(char* tokens, int stride_bytes, int count, const NormArgs& n,
                                                 int which, Position&& position) {
  constexpr int kGroup = D / 8;
  static_assert(sizeof(T) == 2, "normalize_staged: 16-bit tokens (8 channels = one 16-byte chunk per thread)");
  static_assert(kGroup >= 2 && kGroup <= 32 && 32 % kGroup == 0, "normalize_staged: D must be 16..256, a power of two");
  const int part = threadIdx.x % kGroup;
  const float* weight = n.params + 2 * which * D + part * 8;
  const float* bias = weight + D;
  for (int base = 0; base < count; base += static_cast<int>(blockDim.x) / kGroup) {
    const int r = base + static_cast<int>(threadIdx.x) / kGroup;
    const bool live = r < count;  // idle groups still join the shuffles, with zeros
    uint4* chunk = reinterpret_cast<uint4*>(tokens + (live ? r : 0) * stride_bytes) + part;  // 8 channels
    alignas(16) T raw[8];
    *reinterpret_cast<uint4*>(raw) = live ? *chunk : make_uint4(0, 0, 0, 0);
    float v[8];
#pragma unroll
    for (int e = 0; e < 8; ++e) v[e] = to_float(raw[e]);
    float sum = 0.f;
#pragma unroll
    for (int e = 0; e < 8; ++e) sum += v[e];
    const float mean = group_sum<kGroup>(sum) / D;
    float sq = 0.f;
#pragma unroll
    for (int e = 0; e < 8; ++e) sq += (v[e] - mean) * (v[e] - mean);
    const float rstd = rsqrtf(group_sum<kGroup>(sq) / D + n.eps);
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
#pragma unroll
    for (int e = 0; e < 8; ++e) raw[e] = from_float<T>(v[e]);
    if (live) *chunk = *reinterpret_cast<const uint4*>(raw);
  }
}

}  // namespace surge::na2d
