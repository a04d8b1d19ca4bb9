// Backward launchers, tensor cores (bf16/fp16, fp32 as TF32): dq per query tile, dk/dv per key tile. One
// translation unit per dtype (backward_mma_{bf16,fp16,tf32}.cu) so that they build in parallel.
#pragma once

#include "na2d/launch.h"
#include "na2d/mma.cuh"

namespace surge::na2d::mma {

inline int round_up(int x, int m) { return (x + m - 1) / m * m; }

template <typename T, typename GradT, int D>
void backward_mma_typed(const Problem& p, const BackwardViews& v) {
  using S = Shape<T, D>;
  const BackwardArgs args{v.q, v.k, v.v, v.grad_out, v.lse, v.delta, v.stats, v.dq, v.dk, v.dv, p.g};
  const size_t tile = static_cast<size_t>(2 * kTile * kTile) * S::kStride;

  const int key_slots = round_up(max_key_count(p.g.ky, p.g.sy), kChunk);
  const size_t dq_smem = tile + static_cast<size_t>(kStages) * 2 * key_slots * S::kStride;
  auto dq = dq_kernel<T, GradT, D>;
  allow_dynamic_smem(dq, dq_smem);
  dq<<<tile_grid(p.g, p.g.heads), kThreads, dq_smem, p.stream>>>(args);
  C10_CUDA_KERNEL_LAUNCH_CHECK();

  const int query_slots = round_up(max_query_count(p.g.ky, p.g.sy, p.max_group_y), kChunk);
  const size_t dkdv_smem = tile + static_cast<size_t>(kStages) * (2 * query_slots * S::kStride + 2 * query_slots * sizeof(float));
  auto dkdv = dkdv_kernel<T, GradT, D>;
  allow_dynamic_smem(dkdv, dkdv_smem);
  dkdv<<<tile_grid(p.g, p.g.kv_heads), kThreads, dkdv_smem, p.stream>>>(args);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

template <typename T>
void launch_backward(const Problem& p, const BackwardViews& v) {
  dispatch_head_dim(limits::Na2dHeadDims{}, p.head_dim, "na2d backward", [&](auto dim) {
    constexpr int D = decltype(dim)::value;
    if (v.fp32_qk_grads) backward_mma_typed<T, float, D>(p, v);
    else backward_mma_typed<T, T, D>(p, v);
  });
}

}  // namespace surge::na2d::mma
