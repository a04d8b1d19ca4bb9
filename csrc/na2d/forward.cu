// Forward launchers: tensor cores for bf16/fp16 and for fp32 when TF32 is allowed, exact FMA otherwise.
#include "na2d/launch.h"
#include "na2d/mma.cuh"
#include "na2d/simt.cuh"

namespace surge::na2d {
namespace {

inline int round_up(int x, int m) { return (x + m - 1) / m * m; }

template <typename T, int D>
void forward_simt(const Problem& p, const ForwardViews& v) {
  using S = simt::Shape<T, D>;
  const size_t smem = static_cast<size_t>(kStages) * 2 * max_key_count(p.g.ky, p.g.sy) * S::kStride;
  auto kernel = simt::forward_kernel<T, D>;
  allow_dynamic_smem(kernel, smem);
  const simt::ForwardArgs args{v.q, v.k, v.v, v.out, v.lse, v.stats, p.g};
  kernel<<<tile_grid(p.g, p.g.heads), S::kThreads, smem, p.stream>>>(args);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

template <typename T, int D>
void forward_mma(const Problem& p, const ForwardViews& v) {
  using S = mma::Shape<T, D>;
  const int slots = round_up(max_key_count(p.g.ky, p.g.sy), mma::kChunk);
  const size_t smem = static_cast<size_t>(kTile * kTile) * S::kStride + static_cast<size_t>(kStages) * 2 * slots * S::kStride;
  auto kernel = mma::forward_kernel<T, D>;
  allow_dynamic_smem(kernel, smem);
  const mma::ForwardArgs args{v.q, v.k, v.v, v.out, v.lse, v.stats, p.g};
  kernel<<<tile_grid(p.g, p.g.heads), mma::kThreads, smem, p.stream>>>(args);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

template <typename T>
void forward_typed(const Problem& p, const ForwardViews& v) {
  dispatch_head_dim(limits::Na2dHeadDims{}, p.head_dim, "na2d forward", [&](auto dim) {
    constexpr int D = decltype(dim)::value;
    if constexpr (std::is_same_v<T, float>) p.simt ? forward_simt<T, D>(p, v) : forward_mma<T, D>(p, v);
    else forward_mma<T, D>(p, v);
  });
}

}  // namespace

void launch_forward(const Problem& p, const ForwardViews& v) {
  dispatch_floating(p.dtype, "na2d forward", [&](auto tag) { forward_typed<decltype(tag)>(p, v); });
}

}  // namespace surge::na2d
