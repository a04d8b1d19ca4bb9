// The fused NAD attention core (QK-LayerNorm + 2-D RoPE + na2d), forward and backward.
//
// Forward: a row pass (qk_norm.cuh's normalize_tokens, D / 8 threads a row) writes the normalised +
// rotated q and k, then the plain na2d kernel attends over them and v (every dtype).
// Backward: the normalised q/k are materialised by that pass, the na2d backward writes dv into dqkv's
// v slot and fp32 gradients of the normalised q/k, and one more pass inverts the rotation and the
// LayerNorm, writing dqkv's q/k slots: D / 8 threads a row, 8 channels (4 rotation pairs, one sincos
// each) per thread, 16-byte accesses, int32 indexing, as normalize_tokens; per-block partials of the
// parameter gradients reduced in shared memory in a fixed order. The row-to-block split is fixed by
// the row count alone, so the summation order, hence the result, is the same from run to run.
// Rounding is the reference's (see qk_norm.cuh).
//
// Deleted on 2026-12-24, their numbers in docs/kernels.md: the forward's "staged" (q and every staged key
// row normalised in the tensor-core kernel's shared memory) and "key-prepass" (a row pass over k only)
// variants, and the gradient pass's "warp-rows" (one warp a row); nothing selected them any more.
#include <torch/library.h>

#include "na2d/na2d_host.h"
#include "na2d/qk_norm.cuh"

namespace surge::na2d {
namespace {

struct RowPassArgs {
  const void* qkv;  // [B, X, Y, 3, H, D] contiguous
  NormArgs norm;
  int X, Y, heads;
  int64_t rows;     // B * X * Y * H
};

struct PrologueArgs {
  RowPassArgs r;
  void* q_out;  // [B, X, Y, H, D] contiguous (nullptr: k only)
  void* k_out;
};

struct GradArgs {
  RowPassArgs r;
  const float* dq_normed;  // [B, X, Y, H, D] fp32
  const float* dk_normed;
  void* dqkv;              // [B, X, Y, 3, H, D]
  float* partials;         // [blocks, 2 (q, k), 2 (weight, bias), D]
  int rows_per_worker;     // rows of one block
};

// LayerNorm's backward for one row of D channels held N a thread by `Group` consecutive threads (x the
// input, g the gradient of the normalised row, weight this thread's first channel): d x, and this
// row's shares of the weight and bias gradients (g normed, g) added to dweight / dbias.
template <int Group, int D, int N>
__device__ __forceinline__ void layer_norm_backward(const float (&x)[N], const float (&g)[N], const float* weight,
                                                    float eps, float (&dx)[N], float (&dweight)[N],
                                                    float (&dbias)[N]) {
  float mean, rstd;
  group_moments<Group, D>(x, eps, mean, rstd);
  float normed[N], dnormed[N], sum_dn = 0.f, sum_dn_n = 0.f;
#pragma unroll
  for (int e = 0; e < N; ++e) {
    normed[e] = (x[e] - mean) * rstd;
    dnormed[e] = g[e] * weight[e];
    sum_dn += dnormed[e];
    sum_dn_n += dnormed[e] * normed[e];
    dweight[e] += g[e] * normed[e];
    dbias[e] += g[e];
  }
  const float mean_dn = group_sum<Group>(sum_dn) / D, mean_dn_n = group_sum<Group>(sum_dn_n) / D;
#pragma unroll
  for (int e = 0; e < N; ++e) dx[e] = rstd * (dnormed[e] - mean_dn - normed[e] * mean_dn_n);
}

// The forward's row pass: D / 8 threads per (token, head) row with 16-byte loads and stores
// (qk_norm.cuh). Block (x, y): rows [x R, x R + R) of q (y = 0) or k (y = 1; k only where q_out is null,
// which no caller asks for since 2026-12-24: the kernel is kept as it ran).
constexpr int kPrologueThreads = 256;

template <typename T, int D>
__global__ void __launch_bounds__(kPrologueThreads) prologue_kernel(PrologueArgs a) {
  constexpr int kRowsPerBlock = kPrologueThreads / (D / 8);
  const int which = (a.q_out == nullptr ? 1 : 0) + static_cast<int>(blockIdx.y);  // 0: q, 1: k
  const int rows = static_cast<int>(a.r.rows), heads = a.r.heads;  // rows < 2^31: checked on the host
  const int block_first = static_cast<int>(blockIdx.x) * kRowsPerBlock;
  const int count = min(kRowsPerBlock, rows - block_first);
  const T* qkv = static_cast<const T*>(a.r.qkv);
  T* out = static_cast<T*>(which ? a.k_out : a.q_out);
  auto src = [&](int r) {
    const int row = block_first + r, token = row / heads;
    return qkv + (static_cast<int64_t>(token) * 3 * heads + which * heads + row % heads) * D;
  };
  auto dst = [&](int r) { return out + static_cast<int64_t>(block_first + r) * D; };
  auto position = [&](int r, int& x, int& y) {
    const int token = (block_first + r) / heads;
    y = token % a.r.Y;
    x = token / a.r.Y % a.r.X;
  };
  normalize_tokens<T, D>(count, a.r.norm, which, src, dst, position);
}

constexpr int kGradThreads = 256;

// The gradient pass: block (b, which) owns rows [b R, b R + R) of q (which = 0) or k; R is a multiple of
// the rows one step of the block covers, so every thread runs the same steps (full-warp shuffles).
template <typename T, int D>
__global__ void __launch_bounds__(kGradThreads) grad_groups_kernel(GradArgs a) {
  constexpr int kGroup = D / 8, kRowsPerStep = kGradThreads / kGroup;
  const int which = static_cast<int>(blockIdx.y);
  const int part = static_cast<int>(threadIdx.x) % kGroup, slot = static_cast<int>(threadIdx.x) / kGroup;
  const int rows = static_cast<int>(a.r.rows), heads = a.r.heads;  // rows < 2^31: checked on the host
  const int first = static_cast<int>(blockIdx.x) * a.rows_per_worker;
  const int last = min(first + a.rows_per_worker, rows);
  const float* weight = a.r.norm.params + 2 * which * D + part * 8;
  const float* grads = (which ? a.dk_normed : a.dq_normed) + part * 8;
  float dweight[8] = {}, dbias[8] = {};

  for (int base = first; base < last; base += kRowsPerStep) {
    const int row = base + slot;
    const bool live = row < last;  // idle groups join the shuffles with zeros, which add nothing
    const int token = row / heads;
    const int64_t offset = (static_cast<int64_t>(token) * 3 * heads + which * heads + row % heads) * D + part * 8;
    float g[8] = {}, x[8] = {};
    if (live) {
      load_eight(grads + static_cast<int64_t>(row) * D, g);
      load_eight(static_cast<const T*>(a.r.qkv) + offset, x);
    }
    if (a.r.norm.freqs != nullptr) {  // the rotation's transpose: rotate each pair by -angle
      const int py = token % a.r.Y, px = token / a.r.Y % a.r.X;
#pragma unroll
      for (int e = 0; e < 8; e += 2) {
        float s, c;
        sincosf(rope_angle<D>(a.r.norm.freqs, part * 8 + e, px, py), &s, &c);
        const float first_of_pair = g[e] * c + g[e + 1] * s;
        g[e + 1] = g[e + 1] * c - g[e] * s;
        g[e] = first_of_pair;
      }
    }
    float dx[8];
    layer_norm_backward<kGroup, D>(x, g, weight, a.r.norm.eps, dx, dweight, dbias);
    if (live) store_eight(static_cast<T*>(a.dqkv) + offset, dx);
  }
  // The block's parameter partials: each row slot's, then summed over the slots in slot order.
  __shared__ float slots[2][kRowsPerStep][D];  // 16 KB for every D
#pragma unroll
  for (int e = 0; e < 8; ++e) {
    slots[0][slot][part * 8 + e] = dweight[e];
    slots[1][slot][part * 8 + e] = dbias[e];
  }
  __syncthreads();
  float* out = a.partials + (static_cast<int64_t>(blockIdx.x) * 2 + which) * 2 * D;
  for (int i = static_cast<int>(threadIdx.x); i < 2 * D; i += kGradThreads) {
    float total = 0.f;
    for (int s = 0; s < kRowsPerStep; ++s) total += slots[i / D][s][i % D];
    out[i] = total;
  }
}

template <typename Body>
void dispatch_row_pass(at::ScalarType dtype, int head_dim, Body&& body) {
  dispatch_floating(dtype, "na2d_qknorm_rope", [&](auto tag) {
    dispatch_head_dim(limits::QkNormRopeHeadDims{}, head_dim, "na2d_qknorm_rope", [&](auto dim) {
      body(decltype(tag){}, std::integral_constant<int, decltype(dim)::value>{});
    });
  });
}

struct Fused {
  at::Tensor qkv, params, freqs;
  int64_t B, X, Y, heads, D;
  double eps;
};

Fused make_fused(const at::Tensor& qkv, const at::Tensor& qw, const at::Tensor& qb, const at::Tensor& kw,
                 const at::Tensor& kb, const c10::optional<at::Tensor>& freqs, int64_t heads, double eps) {
  SURGE_CHECK_CUDA_TENSOR(qkv);
  TORCH_CHECK(qkv.dim() == 4, "qkv must be [batch, X, Y, 3 * heads * head_dim], got ", qkv.sizes());
  TORCH_CHECK(heads > 0 && qkv.size(3) % (3 * heads) == 0, "qkv's last dim must be divisible by 3 * heads");
  Fused f;
  f.qkv = qkv.contiguous();
  TORCH_CHECK(reinterpret_cast<uintptr_t>(f.qkv.data_ptr()) % limits::kAlignmentBytes == 0, "qkv must be ",
              limits::kAlignmentBytes, "-byte aligned");
  f.B = qkv.size(0), f.X = qkv.size(1), f.Y = qkv.size(2), f.heads = heads, f.D = qkv.size(3) / (3 * heads);
  f.params = at::stack({qw, qb, kw, kb}).to(at::kFloat).contiguous();
  TORCH_CHECK(f.params.size(1) == f.D, "LayerNorm parameters must have shape (head_dim,)");
  if (freqs.has_value()) f.freqs = freqs->to(qkv.device(), at::kFloat).contiguous();
  f.eps = eps;
  return f;
}

NormArgs norm_args(const Fused& f) {
  return NormArgs{f.params.data_ptr<float>(), f.freqs.defined() ? f.freqs.data_ptr<float>() : nullptr,
                  static_cast<float>(f.eps)};
}

RowPassArgs row_pass_args(const Fused& f) {
  return RowPassArgs{f.qkv.data_ptr(), norm_args(f), static_cast<int>(f.X), static_cast<int>(f.Y),
                     static_cast<int>(f.heads), f.B * f.X * f.Y * f.heads};
}

// (normalised + rotated q, k), each [B, X, Y, H, D] in qkv's dtype.
std::pair<at::Tensor, at::Tensor> normalize_and_rotate(const Fused& f) {
  at::Tensor kn = new_output({f.B, f.X, f.Y, f.heads, f.D}, f.qkv.options());
  at::Tensor qn = new_output(kn.sizes(), kn.options());
  const PrologueArgs args{row_pass_args(f), qn.data_ptr(), kn.data_ptr()};
  TORCH_CHECK(args.r.rows < (int64_t{1} << 31), "na2d_qknorm_rope: batch * X * Y * heads must be < 2^31");
  const cudaStream_t stream = current_stream(f.qkv.device());
  dispatch_row_pass(f.qkv.scalar_type(), static_cast<int>(f.D), [&](auto tag, auto dim) {
    constexpr int kRowsPerBlock = kPrologueThreads / (decltype(dim)::value / 8);
    const dim3 grid(static_cast<unsigned>((args.r.rows + kRowsPerBlock - 1) / kRowsPerBlock), 2);
    prologue_kernel<decltype(tag), decltype(dim)::value><<<grid, kPrologueThreads, 0, stream>>>(args);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return {qn, kn};
}

at::Tensor slot(const at::Tensor& packed, const Fused& f, int which) {
  return packed.view({f.B, f.X, f.Y, 3, f.heads, f.D}).select(3, which);
}

std::tuple<at::Tensor, at::Tensor> qknorm_rope_fwd(const at::Tensor& qkv, const at::Tensor& qw, const at::Tensor& qb,
                                                   const at::Tensor& kw, const at::Tensor& kb,
                                                   const c10::optional<at::Tensor>& freqs, int64_t heads,
                                                   at::IntArrayRef kernel_size, at::IntArrayRef dilation, double eps,
                                                   double scale, bool allow_tf32) {
  const c10::DeviceGuard guard(qkv.device());
  const Fused f = make_fused(qkv, qw, qb, kw, kb, freqs, heads, eps);
  const at::Tensor v = slot(f.qkv, f, 2);
  auto [q, k] = normalize_and_rotate(f);
  const Problem p = make_problem(q, k, kernel_size, kUnitStride, dilation, scale, allow_tf32);
  auto [out, lse] = forward_into_new(q, k, v, p);
  return {out.view({f.B, f.X, f.Y, f.heads * f.D}), lse};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor> qknorm_rope_bwd(
    const at::Tensor& grad_out, const at::Tensor& qkv, const at::Tensor& qw, const at::Tensor& qb,
    const at::Tensor& kw, const at::Tensor& kb, const c10::optional<at::Tensor>& freqs, const at::Tensor& out,
    const at::Tensor& lse, int64_t heads, at::IntArrayRef kernel_size, at::IntArrayRef dilation, double eps,
    double scale, bool allow_tf32) {
  const c10::DeviceGuard guard(qkv.device());
  const Fused f = make_fused(qkv, qw, qb, kw, kb, freqs, heads, eps);
  auto [qn, kn] = normalize_and_rotate(f);
  const at::Tensor v = slot(f.qkv, f, 2);
  const Problem p = make_problem(qn, kn, kernel_size, kUnitStride, dilation, scale, allow_tf32);

  at::Tensor dqkv = new_output(f.qkv.sizes(), f.qkv.options());
  at::Tensor dq_normed = new_output({f.B, f.X, f.Y, f.heads, f.D}, f.qkv.options().dtype(at::kFloat));
  at::Tensor dk_normed = new_output(dq_normed.sizes(), dq_normed.options());
  at::Tensor dv = slot(dqkv, f, 2);
  const at::Tensor grad5 = grad_out.contiguous().view({f.B, f.X, f.Y, f.heads, f.D});
  const at::Tensor out5 = out.contiguous().view({f.B, f.X, f.Y, f.heads, f.D});
  backward_into(grad5, qn, kn, v, out5, lse.contiguous(), dq_normed, dk_normed, dv, p);

  GradArgs args{row_pass_args(f), dq_normed.data_ptr<float>(), dk_normed.data_ptr<float>(), dqkv.data_ptr(),
                nullptr, 0};
  // Blocks enough to fill the GPU; their number is fixed, so the summation order is too.
  const int64_t target_blocks = 1024;
  const int64_t rows_per_step = kGradThreads / (f.D / 8);
  const int64_t per_block = std::max<int64_t>(1, (args.r.rows + target_blocks - 1) / target_blocks);
  args.rows_per_worker = static_cast<int>((per_block + rows_per_step - 1) / rows_per_step * rows_per_step);
  const int64_t blocks = (args.r.rows + args.rows_per_worker - 1) / args.rows_per_worker;
  // Every block of the grid writes its slot (zeros when it has no rows), so no zero-fill is needed.
  at::Tensor partials = new_output({blocks, 2, 2, f.D}, f.qkv.options().dtype(at::kFloat));
  args.partials = partials.data_ptr<float>();
  const cudaStream_t stream = current_stream(f.qkv.device());
  const dim3 grid(static_cast<unsigned>(blocks), 2);
  dispatch_row_pass(f.qkv.scalar_type(), static_cast<int>(f.D), [&](auto tag, auto dim) {
    grad_groups_kernel<decltype(tag), decltype(dim)::value><<<grid, kGradThreads, 0, stream>>>(args);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  const at::Tensor sums = partials.sum(0);  // [2, 2, D]
  // Separate tensors (custom-op outputs must not alias one another).
  auto grad = [&](int which, int kind, const at::Tensor& param) {
    return sums[which][kind].to(param.scalar_type(), /*non_blocking=*/false, /*copy=*/true);
  };
  return {dqkv, grad(0, 0, qw), grad(0, 1, qb), grad(1, 0, kw), grad(1, 1, kb)};
}

}  // namespace
}  // namespace surge::na2d

TORCH_LIBRARY_FRAGMENT(surge_ops_C, m) {
  m.def(
      "na2d_qknorm_rope_fwd(Tensor qkv, Tensor q_norm_weight, Tensor q_norm_bias, Tensor k_norm_weight, "
      "Tensor k_norm_bias, Tensor? rope_freqs, int heads, int[] kernel_size, int[] dilation, float eps, float scale, "
      "bool allow_tf32) -> (Tensor, Tensor)");
  m.def(
      "na2d_qknorm_rope_bwd(Tensor grad_out, Tensor qkv, Tensor q_norm_weight, Tensor q_norm_bias, "
      "Tensor k_norm_weight, Tensor k_norm_bias, Tensor? rope_freqs, Tensor out, Tensor lse, int heads, "
      "int[] kernel_size, int[] dilation, float eps, float scale, bool allow_tf32) -> (Tensor, "
      "Tensor, Tensor, Tensor, Tensor)");
}

TORCH_LIBRARY_IMPL(surge_ops_C, CUDA, m) {
  m.impl("na2d_qknorm_rope_fwd", &surge::na2d::qknorm_rope_fwd);
  m.impl("na2d_qknorm_rope_bwd", &surge::na2d::qknorm_rope_bwd);
}
