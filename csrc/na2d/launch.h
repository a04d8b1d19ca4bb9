// Host-side entry points of the na2d kernels (one translation unit per kernel family so that they
// compile in parallel). The ops in ops.cu and qknorm_rope.cu build a Problem and call these.
#pragma once

#include "na2d/stage.cuh"

namespace surge::na2d {

struct Problem {
  Geometry g;
  int head_dim;
  at::ScalarType dtype;
  bool simt;          // exact FMA kernels (fp32 without TF32) instead of tensor cores
  int max_group_y;    // length of the longest dilation group along Y (sizes the dk/dv staging)
  cudaStream_t stream;
};

struct ForwardViews {
  TokenView q, k, v;
  MutableTokenView out;
  float* lse;
  RowStats stats;
};

// `dq`, `dk` are written in fp32 when `fp32_qk_grads`, else in the input dtype; `dv` always in it.
struct BackwardViews {
  TokenView q, k, v, out, grad_out;
  const float* lse;
  float* delta;  // scratch [B, X, Y, H]
  RowStats stats;
  MutableTokenView dq, dk, dv;
  bool fp32_qk_grads;
};

void launch_forward(const Problem& p, const ForwardViews& v);
void launch_backward_mma_bf16(const Problem& p, const BackwardViews& v);
void launch_backward_mma_fp16(const Problem& p, const BackwardViews& v);
void launch_backward_mma_tf32(const Problem& p, const BackwardViews& v);
void launch_backward_simt(const Problem& p, const BackwardViews& v);
void launch_delta(const Problem& p, const BackwardViews& v);

inline dim3 tile_grid(const Geometry& g, int heads) {
  return dim3(static_cast<unsigned>(g.dx * g.tiles_x * g.dy * g.tiles_y), static_cast<unsigned>(heads),
              static_cast<unsigned>(g.batch));
}

}  // namespace surge::na2d
