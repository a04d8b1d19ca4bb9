// The na2d ops of torch.ops.surge_ops_C: argument checks, output allocation, kernel choice.
#include <torch/library.h>

#include "na2d/na2d_host.h"

namespace surge::na2d {

namespace {

void check_token_tensor(const at::Tensor& t, const char* name) {
  SURGE_CHECK_CUDA_TENSOR(t);
  TORCH_CHECK(t.dim() == 5, name, " must be [batch, X, Y, heads, head_dim], got ", t.sizes());
  TORCH_CHECK(t.stride(4) == 1, name, " must have a contiguous head dim (stride 1), got strides ", t.strides());
  const int64_t element = t.element_size();
  bool aligned = reinterpret_cast<uintptr_t>(t.data_ptr()) % limits::kAlignmentBytes == 0;
  for (int d = 0; d < 4; ++d) aligned = aligned && (t.stride(d) * element) % limits::kAlignmentBytes == 0;
  TORCH_CHECK(aligned, name, " must be 16-byte aligned with 16-byte multiple strides, got strides ", t.strides());
}

}  // namespace

at::Tensor new_output(at::IntArrayRef sizes, const at::TensorOptions& options) {
  // Uninitialised. The tests NaN-fill every allocation (torch's fill_uninitialized_memory under its
  // deterministic mode, which at::empty honours), so an element a kernel fails to write reads as NaN.
  return at::empty(sizes, options);
}

TokenView token_view(const at::Tensor& t) {
  return TokenView{t.data_ptr(), t.stride(0), t.stride(1), t.stride(2), t.stride(3)};
}

MutableTokenView mutable_token_view(at::Tensor& t) {
  return MutableTokenView{t.data_ptr(), t.stride(0), t.stride(1), t.stride(2), t.stride(3)};
}

RowStats row_stats(const at::Tensor& stats) {
  TORCH_CHECK(stats.dim() == 4 && stats.stride(3) == 1 && stats.scalar_type() == at::kFloat,
              "lse must be a float32 [batch, X, Y, heads] tensor with a contiguous heads dim");
  return RowStats{stats.stride(0), stats.stride(1), stats.stride(2)};
}

Problem make_problem(const at::Tensor& q, const at::Tensor& k, at::IntArrayRef kernel_size, at::IntArrayRef stride,
                     at::IntArrayRef dilation, double scale, bool allow_tf32) {
  TORCH_CHECK(kernel_size.size() == 2 && stride.size() == 2 && dilation.size() == 2,
              "kernel_size, stride and dilation must be pairs");
  Problem p;
  Geometry& g = p.g;
  g.batch = static_cast<int>(q.size(0));
  g.X = static_cast<int>(q.size(1));
  g.Y = static_cast<int>(q.size(2));
  g.heads = static_cast<int>(q.size(3));
  g.kv_heads = static_cast<int>(k.size(3));
  g.kx = static_cast<int>(kernel_size[0]);
  g.ky = static_cast<int>(kernel_size[1]);
  g.dx = static_cast<int>(dilation[0]);
  g.dy = static_cast<int>(dilation[1]);
  g.sx = static_cast<int>(stride[0]);
  g.sy = static_cast<int>(stride[1]);
  TORCH_CHECK(g.kx >= 2 && g.ky >= 2 && g.kx <= kMaxKernel && g.ky <= kMaxKernel,
              "na2d (cuda): kernel_size must be in [2, ", kMaxKernel, "], got ", kernel_size);
  TORCH_CHECK(g.dx >= 1 && g.dy >= 1 && g.kx * g.dx <= g.X && g.ky * g.dy <= g.Y,
              "na2d (cuda): kernel_size * dilation must fit the map, got kernel_size ", kernel_size, ", dilation ",
              dilation, " for a ", g.X, " x ", g.Y, " map");
  TORCH_CHECK(g.sx >= 1 && g.sy >= 1 && g.sx <= g.kx && g.sy <= g.ky,
              "na2d (cuda): stride must be in [1, kernel_size], got stride ", stride, ", kernel_size ", kernel_size);
  TORCH_CHECK(g.heads % g.kv_heads == 0, "na2d (cuda): kv heads must divide query heads");
  TORCH_CHECK(g.batch <= limits::kMaxGrid && g.heads <= limits::kMaxGrid, "na2d (cuda): batch and heads must be <= ",
              limits::kMaxGrid);
  g.tiles_x = ceil_div(group_length(g.X, g.dx, 0), kTile);
  g.tiles_y = ceil_div(group_length(g.Y, g.dy, 0), kTile);
  g.scale = static_cast<float>(scale);
  g.scale_log2 = static_cast<float>(scale) * kLog2e;
  p.head_dim = static_cast<int>(q.size(4));
  p.dtype = q.scalar_type();
  p.simt = p.dtype == at::kFloat && !allow_tf32;  // fp32: exact FMA unless TF32 tensor cores are allowed
  p.max_group_y = group_length(g.Y, g.dy, 0);
  p.stream = current_stream(q.device());
  return p;
}

void check_inputs(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v) {
  check_token_tensor(q, "query");
  check_token_tensor(k, "key");
  check_token_tensor(v, "value");
  TORCH_CHECK(k.sizes() == v.sizes(), "key and value must have the same shape");
  TORCH_CHECK(q.scalar_type() == k.scalar_type() && q.scalar_type() == v.scalar_type(),
              "query, key and value must share a dtype");
  TORCH_CHECK(q.size(0) == k.size(0) && q.size(1) == k.size(1) && q.size(2) == k.size(2) && q.size(4) == k.size(4),
              "key must match query in batch, X, Y and head_dim");
}

std::tuple<at::Tensor, at::Tensor> forward_into_new(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
                                                    const Problem& p) {
  at::Tensor out = new_output(q.sizes(), q.options());
  at::Tensor lse = new_output({q.size(0), q.size(1), q.size(2), q.size(3)}, q.options().dtype(at::kFloat));
  const ForwardViews views{token_view(q), token_view(k), token_view(v), mutable_token_view(out),
                           lse.data_ptr<float>(), row_stats(lse)};
  launch_forward(p, views);
  return {out, lse};
}

void backward_into(const at::Tensor& grad_out, const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
                   const at::Tensor& out, const at::Tensor& lse, at::Tensor& dq, at::Tensor& dk, at::Tensor& dv,
                   const Problem& p) {
  at::Tensor delta = new_output(lse.sizes(), lse.options());
  const bool fp32_grads = dq.scalar_type() == at::kFloat;
  TORCH_CHECK(dk.scalar_type() == dq.scalar_type() && dv.scalar_type() == q.scalar_type(),
              "na2d backward: dq/dk must share a dtype (input or fp32), dv must have the input dtype");
  BackwardViews views{token_view(q),   token_view(k),          token_view(v),        token_view(out),
                      token_view(grad_out), lse.data_ptr<float>(), delta.data_ptr<float>(), row_stats(lse),
                      mutable_token_view(dq), mutable_token_view(dk), mutable_token_view(dv), fp32_grads};
  launch_delta(p, views);
  switch (p.dtype) {
    case at::kFloat: p.simt ? launch_backward_simt(p, views) : launch_backward_mma_tf32(p, views); break;
    case at::kBFloat16: launch_backward_mma_bf16(p, views); break;
    case at::kHalf: launch_backward_mma_fp16(p, views); break;
    default: TORCH_CHECK(false, "na2d backward (cuda): unsupported dtype ", p.dtype);
  }
}

namespace {

std::tuple<at::Tensor, at::Tensor> na2d_fwd(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
                                            at::IntArrayRef kernel_size, at::IntArrayRef stride,
                                            at::IntArrayRef dilation, double scale, bool allow_tf32) {
  check_inputs(q, k, v);
  const c10::DeviceGuard guard(q.device());
  const Problem p = make_problem(q, k, kernel_size, stride, dilation, scale, allow_tf32);
  return forward_into_new(q, k, v, p);
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> na2d_bwd(const at::Tensor& grad_out, const at::Tensor& q,
                                                        const at::Tensor& k, const at::Tensor& v,
                                                        const at::Tensor& out, const at::Tensor& lse,
                                                        at::IntArrayRef kernel_size, at::IntArrayRef stride,
                                                        at::IntArrayRef dilation, double scale, bool allow_tf32) {
  check_inputs(q, k, v);
  check_token_tensor(out, "out");
  check_token_tensor(grad_out, "grad_out");
  TORCH_CHECK(grad_out.sizes() == q.sizes() && out.sizes() == q.sizes(), "grad_out and out must match query");
  const c10::DeviceGuard guard(q.device());
  const Problem p = make_problem(q, k, kernel_size, stride, dilation, scale, allow_tf32);
  at::Tensor dq = new_output(q.sizes(), q.options());
  at::Tensor dk = new_output(k.sizes(), k.options());
  at::Tensor dv = new_output(v.sizes(), v.options());
  backward_into(grad_out, q, k, v, out, lse.contiguous(), dq, dk, dv, p);
  return {dq, dk, dv};
}

}  // namespace

}  // namespace surge::na2d

TORCH_LIBRARY_FRAGMENT(surge_ops_C, m) {
  m.def(
      "na2d_fwd(Tensor query, Tensor key, Tensor value, int[] kernel_size, int[] stride, int[] dilation, "
      "float scale, bool allow_tf32) -> (Tensor, Tensor)");
  m.def(
      "na2d_bwd(Tensor grad_out, Tensor query, Tensor key, Tensor value, Tensor out, Tensor lse, int[] kernel_size, "
      "int[] stride, int[] dilation, float scale, bool allow_tf32) -> (Tensor, Tensor, Tensor)");
}

TORCH_LIBRARY_IMPL(surge_ops_C, CUDA, m) {
  m.impl("na2d_fwd", &surge::na2d::na2d_fwd);
  m.impl("na2d_bwd", &surge::na2d::na2d_bwd);
}
