// Host helpers shared by the na2d ops and the fused qknorm_rope ops.
#pragma once

#include <tuple>

#include "na2d/launch.h"

namespace surge::na2d {

// at::empty (NaN-filled under the tests' poisoned_allocations: unwritten elements show up).
at::Tensor new_output(at::IntArrayRef sizes, const at::TensorOptions& options);

TokenView token_view(const at::Tensor& t);
MutableTokenView mutable_token_view(at::Tensor& t);
RowStats row_stats(const at::Tensor& stats);

// Validates kernel_size / stride / dilation against the map and fills the launch geometry.
Problem make_problem(const at::Tensor& q, const at::Tensor& k, at::IntArrayRef kernel_size, at::IntArrayRef stride,
                     at::IntArrayRef dilation, double scale, bool allow_tf32);

// Every query its own window (the fused NAD attention core).
inline constexpr int64_t kUnitStride[2] = {1, 1};
void check_inputs(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v);

// (out [B, X, Y, H, D] contiguous, lse [B, X, Y, H] fp32).
std::tuple<at::Tensor, at::Tensor> forward_into_new(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
                                                    const Problem& p);

// Writes dq, dk (input dtype or fp32) and dv (input dtype) through their strides.
void backward_into(const at::Tensor& grad_out, const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
                   const at::Tensor& out, const at::Tensor& lse, at::Tensor& dq, at::Tensor& dk, at::Tensor& dv,
                   const Problem& p);

}  // namespace surge::na2d
