// Backward launchers: delta (every dtype), and the exact-FMA dq and dk/dv (fp32).
#include "na2d/launch.h"
#include "na2d/simt.cuh"

namespace surge::na2d {
namespace {

template <typename T, typename GradT, int D>
void backward_simt_typed(const Problem& p, const BackwardViews& v) {
  using S = simt::Shape<T, D>;
  const simt::BackwardArgs args{v.q, v.k, v.v, v.grad_out, v.lse, v.delta, v.stats, v.dq, v.dk, v.dv, p.g};

  const size_t dq_smem = static_cast<size_t>(kStages) * 2 * max_key_count(p.g.ky, p.g.sy) * S::kStride;
  auto dq = simt::dq_kernel<T, GradT, D>;
  allow_dynamic_smem(dq, dq_smem);
  dq<<<tile_grid(p.g, p.g.heads), S::kThreads, dq_smem, p.stream>>>(args);
  C10_CUDA_KERNEL_LAUNCH_CHECK();

  const int query_cols = max_query_count(p.g.ky, p.g.sy, p.max_group_y);
  const int stat_slots = (query_cols + 3) & ~3;
  const size_t dkdv_smem = static_cast<size_t>(kStages) * (2 * query_cols * S::kStride + 2 * stat_slots * sizeof(float));
  auto dkdv = simt::dkdv_kernel<T, GradT, D>;
  allow_dynamic_smem(dkdv, dkdv_smem);
  dkdv<<<tile_grid(p.g, p.g.kv_heads), S::kThreads, dkdv_smem, p.stream>>>(args);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

template <typename T, int D>
void delta_typed(const Problem& p, const BackwardViews& v) {
  using S = simt::Shape<T, D>;
  const simt::DeltaArgs args{v.out, v.grad_out, v.delta, v.stats, p.g.batch, p.g.X, p.g.Y, p.g.heads};
  const int64_t threads = static_cast<int64_t>(p.g.batch) * p.g.X * p.g.Y * p.g.heads * S::kGroup;
  const unsigned blocks = static_cast<unsigned>((threads + 255) / 256);
  simt::delta_kernel<T, D><<<blocks, 256, 0, p.stream>>>(args);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

}  // namespace

void launch_backward_simt(const Problem& p, const BackwardViews& v) {
  dispatch_head_dim(limits::Na2dHeadDims{}, p.head_dim, "na2d backward", [&](auto dim) {
    constexpr int D = decltype(dim)::value;
    TORCH_CHECK(p.dtype == at::kFloat, "na2d backward: the FMA kernels take float32, got ", p.dtype);
    backward_simt_typed<float, float, D>(p, v);
  });
}

void launch_delta(const Problem& p, const BackwardViews& v) {
  dispatch_head_dim(limits::Na2dHeadDims{}, p.head_dim, "na2d delta", [&](auto dim) {
    constexpr int D = decltype(dim)::value;
    dispatch_floating(p.dtype, "na2d delta", [&](auto tag) { delta_typed<decltype(tag), D>(p, v); });
  });
}

}  // namespace surge::na2d
