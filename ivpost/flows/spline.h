// Monotonic rational-quadratic spline with linear (identity) tails, the
// elementwise bijection of a neural spline flow (Durkan, Bekasov, Murray and
// Papamakarios 2019, "Neural Spline Flows", NeurIPS, Sec. 3.1 and Appendix A;
// the parameterisation of nflows transforms/splines/rational_quadratic.py,
// unconstrained_rational_quadratic_spline with tails = "linear").
//
// On [-B, B] the spline has K bins with knots (x^k, y^k), k = 0..K, pinned at
// (-B, -B) and (B, B), and positive knot derivatives d^k with d^0 = d^K = 1.
// Outside [-B, B] it is the identity, so the map and its derivative are
// continuous at +-B.
#pragma once

#include <ATen/core/Tensor.h>

#include <utility>

namespace ivpost::flows {

/// nflows DEFAULT_MIN_BIN_WIDTH / _HEIGHT / _DERIVATIVE (rational_quadratic.py).
constexpr double kMinBinWidth = 1e-3;
constexpr double kMinBinHeight = 1e-3;
constexpr double kMinDerivative = 1e-3;

/// The spline of each element of `inputs` [...] with its own parameters:
/// unnormalized_widths and unnormalized_heights [..., K] (softmax logits of the
/// bin sizes), unnormalized_derivatives [..., K - 1] (softplus arguments of the
/// interior knot derivatives), tail_bound B > 0.
/// inverse = false: {y = g(x), log g'(x)}; inverse = true: {x = g^-1(y),
/// log (g^-1)'(y) = -log g'(x)}; both elementwise, the shape of `inputs`.
/// Elements outside [-B, B] (and non-finite ones) pass through unchanged with
/// log-derivative 0. Differentiable in the inputs and all parameters (first
/// order). On CPU float32 tensors this is one fused autograd node (a pass
/// over the elements, a hand-written backward); otherwise it is
/// RationalQuadraticSplinePlain.
std::pair<at::Tensor, at::Tensor> RationalQuadraticSpline(
    const at::Tensor& inputs, const at::Tensor& unnormalized_widths,
    const at::Tensor& unnormalized_heights, const at::Tensor& unnormalized_derivatives,
    double tail_bound, bool inverse);

/// The same spline from plain ATen ops (about 40, differentiated by autograd,
/// any device and dtype, any order of derivative): the reference the fused
/// pass is tested against.
std::pair<at::Tensor, at::Tensor> RationalQuadraticSplinePlain(
    const at::Tensor& inputs, const at::Tensor& unnormalized_widths,
    const at::Tensor& unnormalized_heights, const at::Tensor& unnormalized_derivatives,
    double tail_bound, bool inverse);

namespace detail {
/// Whether RationalQuadraticSpline takes the fused CPU pass where it applies
/// (default true; tests and timings turn it off to compare; not thread-safe).
bool FusedSplineEnabled();
void SetFusedSplineEnabled(bool enabled);
}  // namespace detail

}  // namespace ivpost::flows
