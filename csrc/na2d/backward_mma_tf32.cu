// Tensor-core backward for fp32 inputs on TF32 (see backward_mma.cuh); only when the caller allows TF32.
#include "na2d/backward_mma.cuh"

namespace surge::na2d {

void launch_backward_mma_tf32(const Problem& p, const BackwardViews& v) { mma::launch_backward<float>(p, v); }

}  // namespace surge::na2d
