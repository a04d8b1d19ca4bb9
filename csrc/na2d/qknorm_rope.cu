// The fused NAD attention core (QK-LayerNorm + 2-D RoPE + na2d), forward and backward.
//
// Forward, bf16/fp16, three ways (`forward_norm`, compared in benchmarks/bench_na2d.py):
//   "staged":      the tensor-core kernel reads q, k and v straight out of the packed qkv through its
//                  strides and normalises + rotates the query tile and each staged key row in shared
//                  memory (qk_norm.cuh): the normalised q and k never reach global memory, but each key
//                  is normalised by every tile whose halo holds it, on the critical path of a row step;
//   "key-prepass": a row pass writes the normalised + rotated k once; the kernel normalises only its
//                  query tile, in its prologue;
//   "prepass":     a row pass writes the normalised + rotated q and k, then the plain na2d kernel.
// fp32 (the exact FMA kernels and TF32) always takes "prepass".
// Backward: the normalised q/k are materialised by that pass, the na2d backward writes dv into dqkv's
// v slot and fp32 gradients of the normalised q/k, and one more pass inverts the rotation and the
// LayerNorm, writing dqkv's q/k slots and per-warp partial sums of the parameter gradients (summed in a
// fixed order: deterministic).
//
// The forward's row pass is qk_norm.cuh's normalize_tokens (D / 8 threads a row). The gradient pass
// comes two ways (`norm_backward`, timed against each other in benchmarks/bench_na2d.py):
//   "warp-rows":  one warp per (token, head) row: lane l holds channels [l E, l E + E), E = D / 32 (for
//                 D = 32 a rotation pair spans two lanes); per-warp parameter partials;
//   "group-rows": D / 8 threads a row, 8 channels (4 rotation pairs, one sincos each) per thread, 16-byte
//                 accesses, int32 indexing, as normalize_tokens; per-block partials reduced in shared
//                 memory in a fixed order.
// Both fix their row-to-worker split by the row count alone, so the summation order, hence the result, is
// the same from run to run. Rounding is the reference's (see qk_norm.cuh).
#include <torch/library.h>

#include "na2d/na2d_host.h"

namespace surge::na2d {
namespace {

constexpr int kRowWarps = 8;  // warps per block of the row passes

struct RowPassArgs {
  const void* qkv;  // [B, X, Y, 3, H, D] contiguous
  NormArgs norm;
  int X, Y, heads;
  int64_t rows;     // B * X * Y * H
};

struct PrologueArgs {
  RowPassArgs r;
  void* q_out;  // [B, X, Y, H, D] contiguous; nullptr: k only
  void* k_out;
};

struct GradArgs {
  RowPassArgs r;
  const float* dq_normed;  // [B, X, Y, H, D] fp32
  const float* dk_normed;
  void* dqkv;              // [B, X, Y, 3, H, D]
  float* partials;         // [workers, 2 (q, k), 2 (weight, bias), D]; a worker is a warp or a block
  int rows_per_worker;
};

// The channel paired with element e of this lane (same lane for D >= 64, the neighbour lane for D = 32).
template <int D>
__device__ __forceinline__ float partner(const float (&v)[D / 32], int e) {
  if constexpr (D / 32 == 1) return __shfl_xor_sync(0xffffffffu, v[0], 1);
  else return v[e ^ 1];
}

template <typename T, int D>
__device__ __forceinline__ void load_row(const T* src, float (&v)[D / 32]) {
  const int lane = threadIdx.x % 32;
#pragma unroll
  for (int e = 0; e < D / 32; ++e) v[e] = to_float(src[lane * (D / 32) + e]);
}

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

struct RowCoords {
  int64_t token;
  int head, x, y;
};

__device__ __forceinline__ RowCoords row_coords(const RowPassArgs& a, int64_t row) {
  RowCoords c;
  c.head = static_cast<int>(row % a.heads);
  c.token = row / a.heads;
  c.y = static_cast<int>(c.token % a.Y);
  c.x = static_cast<int>(c.token / a.Y % a.X);
  return c;
}

// The forward's row pass: D / 8 threads per (token, head) row with 16-byte loads and stores, through
// the very code that normalises staged tokens in the tensor-core forward (qk_norm.cuh), so both round
// alike. Block (x, y): rows [x R, x R + R) of q (y = 0, when written) or k.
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

template <typename T, int D>
__global__ void __launch_bounds__(32 * kRowWarps) grad_kernel(GradArgs a) {
  const int warp = (blockIdx.x * blockDim.x + threadIdx.x) / 32;
  const int lane = threadIdx.x % 32;
  const int which = blockIdx.y;
  const int64_t first = static_cast<int64_t>(warp) * a.rows_per_worker;
  const int64_t last = min(first + a.rows_per_worker, a.r.rows);
  const int HD = a.r.heads * D;
  const float* weight = a.r.norm.params + (2 * which) * D;
  const float* grads = which ? a.dk_normed : a.dq_normed;
  float dweight[D / 32], dbias[D / 32];
#pragma unroll
  for (int e = 0; e < D / 32; ++e) dweight[e] = dbias[e] = 0.f;

  for (int64_t row = first; row < last; ++row) {
    const RowCoords c = row_coords(a.r, row);
    float g[D / 32], x[D / 32];
    load_row<float, D>(grads + row * D, g);
    load_row<T, D>(static_cast<const T*>(a.r.qkv) + c.token * 3 * HD + which * HD + c.head * D, x);
    if (a.r.norm.freqs != nullptr) {  // the rotation's transpose: rotate by -angle
      float rotated[D / 32];
#pragma unroll
      for (int e = 0; e < D / 32; ++e) {
        const int ch = lane * (D / 32) + e;
        float s, co;
        sincosf(rope_angle<D>(a.r.norm.freqs, ch, c.x, c.y), &s, &co);
        const float other = partner<D>(g, e);
        rotated[e] = ch % 2 == 0 ? g[e] * co + other * s : g[e] * co - other * s;
      }
#pragma unroll
      for (int e = 0; e < D / 32; ++e) g[e] = rotated[e];
    }
    float dx[D / 32];
    layer_norm_backward<32, D>(x, g, weight + lane * (D / 32), a.r.norm.eps, dx, dweight, dbias);
    T* dst = static_cast<T*>(a.dqkv) + c.token * 3 * HD + which * HD + c.head * D;
#pragma unroll
    for (int e = 0; e < D / 32; ++e) dst[lane * (D / 32) + e] = from_float<T>(dx[e]);
  }
  float* out = a.partials + (static_cast<int64_t>(warp) * 2 + which) * 2 * D;
#pragma unroll
  for (int e = 0; e < D / 32; ++e) {
    out[lane * (D / 32) + e] = dweight[e];
    out[D + lane * (D / 32) + e] = dbias[e];
  }
}

constexpr int kGradThreads = 256;

// "group-rows": block (b, which) owns rows [b R, b R + R) of q (which = 0) or k; R is a multiple of the
// rows one step of the block covers, so every thread runs the same steps (full-warp shuffles).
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

// (normalised + rotated q, k), each [B, X, Y, H, D] in qkv's dtype; q is left undefined unless `with_q`.
std::pair<at::Tensor, at::Tensor> normalize_and_rotate(const Fused& f, bool with_q = true) {
  at::Tensor kn = new_output({f.B, f.X, f.Y, f.heads, f.D}, f.qkv.options());
  at::Tensor qn = with_q ? new_output(kn.sizes(), kn.options()) : at::Tensor();
  const PrologueArgs args{row_pass_args(f), with_q ? qn.data_ptr() : nullptr, kn.data_ptr()};
  TORCH_CHECK(args.r.rows < (int64_t{1} << 31), "na2d_qknorm_rope: batch * X * Y * heads must be < 2^31");
  const cudaStream_t stream = current_stream(f.qkv.device());
  dispatch_row_pass(f.qkv.scalar_type(), static_cast<int>(f.D), [&](auto tag, auto dim) {
    constexpr int kRowsPerBlock = kPrologueThreads / (decltype(dim)::value / 8);
    const dim3 grid(static_cast<unsigned>((args.r.rows + kRowsPerBlock - 1) / kRowsPerBlock), with_q ? 2 : 1);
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
                                                   double scale, bool allow_tf32, c10::string_view forward_norm) {
  TORCH_CHECK(forward_norm == "staged" || forward_norm == "key-prepass" || forward_norm == "prepass",
              "na2d_qknorm_rope_fwd: forward_norm must be 'staged', 'key-prepass' or 'prepass', got '", forward_norm,
              "'");
  const c10::DeviceGuard guard(qkv.device());
  const Fused f = make_fused(qkv, qw, qb, kw, kb, freqs, heads, eps);
  const at::Tensor v = slot(f.qkv, f, 2);
  // Only the 16-bit tensor-core kernel normalises in shared memory (see the top of this file).
  const bool in_kernel = forward_norm != "prepass" && f.qkv.scalar_type() != at::kFloat;
  const bool keys_in_kernel = in_kernel && forward_norm == "staged";
  at::Tensor q = slot(f.qkv, f, 0), k = slot(f.qkv, f, 1);
  if (!keys_in_kernel) {
    auto [qn, kn] = normalize_and_rotate(f, /*with_q=*/!in_kernel);
    k = kn;
    if (!in_kernel) q = qn;
  }
  NormArgs norm = in_kernel ? norm_args(f) : NormArgs{};
  norm.keys = keys_in_kernel;
  const Problem p = make_problem(q, k, kernel_size, dilation, scale, allow_tf32);
  auto [out, lse] = forward_into_new(q, k, v, p, norm);
  return {out.view({f.B, f.X, f.Y, f.heads * f.D}), lse};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor> qknorm_rope_bwd(
    const at::Tensor& grad_out, const at::Tensor& qkv, const at::Tensor& qw, const at::Tensor& qb,
    const at::Tensor& kw, const at::Tensor& kb, const c10::optional<at::Tensor>& freqs, const at::Tensor& out,
    const at::Tensor& lse, int64_t heads, at::IntArrayRef kernel_size, at::IntArrayRef dilation, double eps,
    double scale, bool allow_tf32, c10::string_view norm_backward) {
  TORCH_CHECK(norm_backward == "warp-rows" || norm_backward == "group-rows",
              "na2d_qknorm_rope_bwd: norm_backward must be 'warp-rows' or 'group-rows', got '", norm_backward, "'");
  const c10::DeviceGuard guard(qkv.device());
  const Fused f = make_fused(qkv, qw, qb, kw, kb, freqs, heads, eps);
  auto [qn, kn] = normalize_and_rotate(f);
  const at::Tensor v = slot(f.qkv, f, 2);
  const Problem p = make_problem(qn, kn, kernel_size, dilation, scale, allow_tf32);

  at::Tensor dqkv = new_output(f.qkv.sizes(), f.qkv.options());
  at::Tensor dq_normed = new_output({f.B, f.X, f.Y, f.heads, f.D}, f.qkv.options().dtype(at::kFloat));
  at::Tensor dk_normed = new_output(dq_normed.sizes(), dq_normed.options());
  at::Tensor dv = slot(dqkv, f, 2);
  const at::Tensor grad5 = grad_out.contiguous().view({f.B, f.X, f.Y, f.heads, f.D});
  const at::Tensor out5 = out.contiguous().view({f.B, f.X, f.Y, f.heads, f.D});
  backward_into(grad5, qn, kn, v, out5, lse.contiguous(), dq_normed, dk_normed, dv, p);

  GradArgs args{row_pass_args(f), dq_normed.data_ptr<float>(), dk_normed.data_ptr<float>(), dqkv.data_ptr(),
                nullptr, 0};
  const bool groups = norm_backward == "group-rows";
  // Workers (warps or blocks) enough to fill the GPU; their number is fixed, so the summation order is too.
  const int64_t target_workers = groups ? 1024 : 4096;
  const int64_t rows_per_step = groups ? kGradThreads / (f.D / 8) : 1;
  const int64_t per_worker = std::max<int64_t>(1, (args.r.rows + target_workers - 1) / target_workers);
  args.rows_per_worker = static_cast<int>((per_worker + rows_per_step - 1) / rows_per_step * rows_per_step);
  const int64_t workers = (args.r.rows + args.rows_per_worker - 1) / args.rows_per_worker;
  const int64_t blocks = groups ? workers : (workers + kRowWarps - 1) / kRowWarps;
  // Every worker of the grid writes its slot (zeros when it has no rows), so no zero-fill is needed.
  at::Tensor partials =
      new_output({groups ? blocks : blocks * kRowWarps, 2, 2, f.D}, f.qkv.options().dtype(at::kFloat));
  args.partials = partials.data_ptr<float>();
  const cudaStream_t stream = current_stream(f.qkv.device());
  const dim3 grid(static_cast<unsigned>(blocks), 2);
  dispatch_row_pass(f.qkv.scalar_type(), static_cast<int>(f.D), [&](auto tag, auto dim) {
    if (groups)
      grad_groups_kernel<decltype(tag), decltype(dim)::value><<<grid, kGradThreads, 0, stream>>>(args);
    else
      grad_kernel<decltype(tag), decltype(dim)::value><<<grid, 32 * kRowWarps, 0, stream>>>(args);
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
      "bool allow_tf32, str forward_norm) -> (Tensor, Tensor)");
  m.def(
      "na2d_qknorm_rope_bwd(Tensor grad_out, Tensor qkv, Tensor q_norm_weight, Tensor q_norm_bias, "
      "Tensor k_norm_weight, Tensor k_norm_bias, Tensor? rope_freqs, Tensor out, Tensor lse, int heads, "
      "int[] kernel_size, int[] dilation, float eps, float scale, bool allow_tf32, str norm_backward) -> (Tensor, "
      "Tensor, Tensor, Tensor, Tensor)");
}

TORCH_LIBRARY_IMPL(surge_ops_C, CUDA, m) {
  m.impl("na2d_qknorm_rope_fwd", &surge::na2d::qknorm_rope_fwd);
  m.impl("na2d_qknorm_rope_bwd", &surge::na2d::qknorm_rope_bwd);
}
