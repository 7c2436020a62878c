#include "ivpost/flows/fast_math.h"

#include <ATen/Parallel.h>
#include <torch/csrc/autograd/custom_function.h>

#include <cmath>
#include <cstring>

#include "ivpost/flows/simd_kernels.h"

namespace ivpost::flows {
namespace {

using namespace simd;  // NOLINT: the AVX2 primitives (simd_kernels.h)

// Elementwise work is split in chunks of at least this many floats, so that
// small tensors never pay thread start-up.
constexpr int64_t kGrain = 16384;

struct FastTanhFunction : public torch::autograd::Function<FastTanhFunction> {
  static at::Tensor forward(torch::autograd::AutogradContext* ctx, const at::Tensor& x) {
    at::Tensor y = at::empty_like(x);
    detail::TanhKernel(x.data_ptr<float>(), y.data_ptr<float>(), x.numel());
    ctx->save_for_backward({y});
    return y;
  }
  static torch::autograd::variable_list backward(torch::autograd::AutogradContext* ctx,
                                                 torch::autograd::variable_list grads) {
    const at::Tensor y = ctx->get_saved_variables()[0];
    const at::Tensor g = grads[0].contiguous();
    at::Tensor gx = at::empty_like(y);
    detail::TanhBackwardKernel(g.data_ptr<float>(), y.data_ptr<float>(), gx.data_ptr<float>(),
                               y.numel());
    return {gx};
  }
};

}  // namespace

bool FastMathUsesAvx2() { return kUseAvx2; }

namespace detail {

void TanhKernel(const float* x, float* y, int64_t n) {
#ifdef IVPOST_HAVE_X86_DISPATCH
  if (kUseAvx2) {
    at::parallel_for(0, n, kGrain, [&](int64_t b, int64_t e) { TanhAvx2(x + b, y + b, e - b); });
    return;
  }
#endif
  at::parallel_for(0, n, kGrain, [&](int64_t b, int64_t e) {
    for (int64_t i = b; i < e; ++i) y[i] = std::tanh(x[i]);
  });
}

void TanhBackwardKernel(const float* g, const float* y, float* gx, int64_t n) {
#ifdef IVPOST_HAVE_X86_DISPATCH
  if (kUseAvx2) {
    at::parallel_for(0, n, kGrain,
                     [&](int64_t b, int64_t e) { TanhBackwardAvx2(g + b, y + b, gx + b, e - b); });
    return;
  }
#endif
  at::parallel_for(0, n, kGrain, [&](int64_t b, int64_t e) {
    for (int64_t i = b; i < e; ++i) gx[i] = g[i] * (1.0f - y[i] * y[i]);
  });
}

}  // namespace detail

at::Tensor FastTanh(const at::Tensor& x) {
  // Only float32 contiguous CPU tensors take the fast path; everything else
  // (double precision checks, other devices) uses torch's own tanh.
  if (x.scalar_type() != at::kFloat || !x.is_contiguous() || !x.device().is_cpu()) {
    return at::tanh(x);
  }
  return FastTanhFunction::apply(x);
}

}  // namespace ivpost::flows
