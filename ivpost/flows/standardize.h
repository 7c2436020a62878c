// The z-score statistics every estimator keeps as buffers (MAF, NSF, MDN: the
// theta side after the box logit, and the context), computed one way.
#pragma once

#include <ATen/core/Tensor.h>

#include <utility>

namespace ivpost::flows {

/// Per-dimension mean and unbiased standard deviation of x [N, D] over its
/// rows, computed in float64 and returned as float32 [D] tensors; the std is
/// floored at `min_std` (a constant column is not divided by zero), and is 1
/// for a single row.
std::pair<at::Tensor, at::Tensor> MeanStd(const at::Tensor& x, double min_std);

}  // namespace ivpost::flows
