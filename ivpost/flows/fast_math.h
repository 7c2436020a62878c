// Vectorised elementwise kernels for the flow's hot loop. LibTorch 1.13's CPU
// tanh costs ~2.4 ns per float here (bench: `ivpost bench apt`), which made
// tanh the largest single cost of an atomic APT step; these kernels are AVX2
// when the CPU has it (checked at run time) and plain loops otherwise.
#pragma once

#include <ATen/ATen.h>

namespace ivpost::flows {

/// y = tanh(x), float32 contiguous; differentiable (backward g * (1 - y^2)).
/// Max abs error vs std::tanh below 3e-7 on the AVX2 path (tested).
at::Tensor FastTanh(const at::Tensor& x);

/// True when the AVX2 kernels are in use.
bool FastMathUsesAvx2();

namespace detail {
/// Raw kernels, exposed for tests and benchmarks.
void TanhKernel(const float* x, float* y, int64_t n);
void TanhBackwardKernel(const float* g, const float* y, float* gx, int64_t n);
}  // namespace detail

}  // namespace ivpost::flows
