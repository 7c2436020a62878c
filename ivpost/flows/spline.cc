#include "ivpost/flows/spline.h"

#include <ATen/ATen.h>

#include <stdexcept>
#include <string>

namespace ivpost::flows {
namespace {

// Knot positions [..., K + 1] on [-B, B] from softmax logits [..., K].
// Sizes: softmax, then mixed with a uniform floor, size = m + (1 - m K) softmax,
// so that every bin keeps at least the fraction m of the interval (a bin of
// width 0 would make s_k = h_k / w_k blow up) and the sizes still sum to 1.
// The two end knots are pinned to exactly -B and B rather than taken from
// the cumulative sum (whose last entry is 1 only up to rounding): the spline
// then meets the identity tails exactly, and the inverse's bin search over
// the y knots covers the same interval as the forward's over the x knots.
at::Tensor Knots(const at::Tensor& unnormalized, double min_size, double bound) {
  const int64_t k = unnormalized.size(-1);
  const at::Tensor sizes = min_size + (1.0 - min_size * k) * at::softmax(unnormalized, -1);
  const at::Tensor interior = 2.0 * bound * at::cumsum(sizes, -1).narrow(-1, 0, k - 1) - bound;
  auto edge_shape = sizes.sizes().vec();
  edge_shape.back() = 1;
  return at::cat({at::full(edge_shape, -bound, sizes.options()), interior,
                  at::full(edge_shape, bound, sizes.options())},
                 -1);
}

// The bin of each value [...] among the knots [..., K + 1], in 0..K-1. Only the
// K - 1 interior knots are compared: a value equal to the right edge B counts
// all of them and lands in the last bin, a value at -B in the first. (nflows
// instead compares with all K + 1 knots after adding an eps of 1e-6 to the
// last, for the same purpose: without it x = B would get the index K, one
// past the last bin.) The clamp guards values an inverse pass computes a hair
// outside [-B, B].
at::Tensor BinIndex(const at::Tensor& knots, const at::Tensor& values) {
  const int64_t k = knots.size(-1) - 1;
  const at::Tensor interior = knots.narrow(-1, 1, k - 1);
  return (values.unsqueeze(-1) >= interior).sum(-1).clamp(0, k - 1);
}

at::Tensor Pick(const at::Tensor& t, const at::Tensor& index) {
  return t.gather(-1, index.unsqueeze(-1)).squeeze(-1);
}

}  // namespace

std::pair<at::Tensor, at::Tensor> RationalQuadraticSpline(
    const at::Tensor& inputs, const at::Tensor& unnormalized_widths,
    const at::Tensor& unnormalized_heights, const at::Tensor& unnormalized_derivatives,
    double tail_bound, bool inverse) {
  const int64_t num_bins = unnormalized_widths.size(-1);
  if (num_bins < 1 || unnormalized_heights.size(-1) != num_bins ||
      unnormalized_derivatives.size(-1) != num_bins - 1) {
    throw std::invalid_argument(
        "rational-quadratic spline: expected K widths, K heights and K - 1 derivatives, got " +
        std::to_string(unnormalized_widths.size(-1)) + ", " +
        std::to_string(unnormalized_heights.size(-1)) + " and " +
        std::to_string(unnormalized_derivatives.size(-1)));
  }
  if (!(tail_bound > 0.0) || kMinBinWidth * num_bins >= 1.0 || kMinBinHeight * num_bins >= 1.0) {
    throw std::invalid_argument(
        "rational-quadratic spline: need tail_bound > 0 and bins < 1000, got " +
        std::to_string(tail_bound) + " and " + std::to_string(num_bins));
  }
  const double bound = tail_bound;
  // Elements outside [-B, B] (and NaN, which fails both comparisons) take the
  // identity tail. The spline branch is still evaluated for them, at 0, so
  // that no infinity or NaN enters it: at::where passes a zero gradient to
  // the unselected branch, and 0 times a non-finite partial would still be NaN.
  const at::Tensor inside = (inputs >= -bound) & (inputs <= bound);
  const at::Tensor v = at::where(inside, inputs, at::zeros_like(inputs));

  const at::Tensor x_knots = Knots(unnormalized_widths, kMinBinWidth, bound);
  const at::Tensor y_knots = Knots(unnormalized_heights, kMinBinHeight, bound);
  // Bin sizes recomputed from the pinned knots, so that the bins tile [-B, B].
  const at::Tensor widths = x_knots.narrow(-1, 1, num_bins) - x_knots.narrow(-1, 0, num_bins);
  const at::Tensor heights = y_knots.narrow(-1, 1, num_bins) - y_knots.narrow(-1, 0, num_bins);
  // Knot derivatives d^k = m + softplus(u_k) > m > 0 keep the spline strictly
  // monotone (Sec. 3.1: positive derivatives and increasing knots suffice).
  // The boundary derivatives are 1, the slope of the identity tails, so that
  // g is C^1 at +-B (nflows gets 1 from softplus(log(e^(1 - m) - 1)) + m).
  auto edge_shape = unnormalized_derivatives.sizes().vec();
  edge_shape.back() = 1;
  const at::Tensor one = at::ones(edge_shape, unnormalized_derivatives.options());
  const at::Tensor derivatives =
      at::cat({one, kMinDerivative + at::softplus(unnormalized_derivatives), one}, -1);

  const at::Tensor bin = BinIndex(inverse ? y_knots : x_knots, v);
  const at::Tensor x_k = Pick(x_knots, bin), w_k = Pick(widths, bin);
  const at::Tensor y_k = Pick(y_knots, bin), h_k = Pick(heights, bin);
  const at::Tensor d_k = Pick(derivatives, bin), d_k1 = Pick(derivatives, bin + 1);
  const at::Tensor s_k = h_k / w_k;  // the bin's mean slope s_k = (y^{k+1} - y^k) / (x^{k+1} - x^k)
  const at::Tensor curvature = d_k1 + d_k - 2.0 * s_k;

  at::Tensor xi;  // xi = (x - x^k) / w_k in [0, 1]
  at::Tensor outputs;
  if (!inverse) {
    // The clamp only absorbs rounding of (x - x^k) / w_k at the bin edges.
    xi = ((v - x_k) / w_k).clamp(0.0, 1.0);
    // Sec. 3.1, the ratio alpha(xi) / beta(xi):
    //   g(x) = y^k + h_k [s_k xi^2 + d^k xi (1 - xi)]
    //                / [s_k + (d^{k+1} + d^k - 2 s_k) xi (1 - xi)].
    const at::Tensor xi_1m = xi * (1.0 - xi);
    outputs = y_k + h_k * (s_k * xi.square() + d_k * xi_1m) / (s_k + curvature * xi_1m);
  } else {
    // Appendix A: g(x) = y is the quadratic a xi^2 + b xi + c = 0 with
    //   a = h_k (s_k - d^k) + (y - y^k) (d^{k+1} + d^k - 2 s_k),
    //   b = h_k d^k - (y - y^k) (d^{k+1} + d^k - 2 s_k),
    //   c = -s_k (y - y^k),
    // whose root in [0, 1] is xi = 2c / (-b - sqrt(b^2 - 4ac)). This form has no
    // cancellation: c <= 0 and the denominator is -b - sqrt(...) < 0, while
    // the textbook (-b + sqrt(...)) / 2a loses digits when 4ac << b^2 and
    // divides by a, which is 0 wherever the bin's spline is linear
    // (d^k = d^{k+1} = s_k). The discriminant is >= 0 in exact arithmetic
    // (monotone g has exactly one root in the bin); the clamp stops rounding
    // from turning a near-zero one into a NaN through sqrt.
    const at::Tensor dy = v - y_k;
    const at::Tensor a = h_k * (s_k - d_k) + dy * curvature;
    const at::Tensor b = h_k * d_k - dy * curvature;
    const at::Tensor c = -s_k * dy;
    const at::Tensor discriminant = (b.square() - 4.0 * a * c).clamp_min(0.0);
    xi = (2.0 * c / (-b - at::sqrt(discriminant))).clamp(0.0, 1.0);
    outputs = x_k + xi * w_k;
  }
  // Sec. 3.1, its derivative (both brackets > 0):
  //   g'(x) = s_k^2 [d^{k+1} xi^2 + 2 s_k xi (1 - xi) + d^k (1 - xi)^2]
  //           / [s_k + (d^{k+1} + d^k - 2 s_k) xi (1 - xi)]^2.
  const at::Tensor xi_1m = xi * (1.0 - xi);
  const at::Tensor numerator =
      s_k.square() * (d_k1 * xi.square() + 2.0 * s_k * xi_1m + d_k * (1.0 - xi).square());
  const at::Tensor denominator = s_k + curvature * xi_1m;
  at::Tensor logdet = at::log(numerator) - 2.0 * at::log(denominator);
  if (inverse) logdet = -logdet;
  return {at::where(inside, outputs, inputs), at::where(inside, logdet, at::zeros_like(logdet))};
}

}  // namespace ivpost::flows
