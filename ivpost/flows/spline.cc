#include "ivpost/flows/spline.h"

#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/csrc/autograd/custom_function.h>

#include <algorithm>
#include <cmath>
#include <stdexcept>
#include <string>
#include <vector>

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

void CheckSplineArguments(const at::Tensor& unnormalized_widths,
                          const at::Tensor& unnormalized_heights,
                          const at::Tensor& unnormalized_derivatives, double tail_bound) {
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
}

}  // namespace

std::pair<at::Tensor, at::Tensor> RationalQuadraticSplinePlain(
    const at::Tensor& inputs, const at::Tensor& unnormalized_widths,
    const at::Tensor& unnormalized_heights, const at::Tensor& unnormalized_derivatives,
    double tail_bound, bool inverse) {
  CheckSplineArguments(unnormalized_widths, unnormalized_heights, unnormalized_derivatives,
                       tail_bound);
  const int64_t num_bins = unnormalized_widths.size(-1);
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
    // whose root in [0, 1] is xi = 2c / (-b - sqrt(b^2 - 4ac)) (nflows' form).
    // It has no cancellation for b >= 0 (c <= 0 and the denominator is
    // -b - sqrt(...) < 0), while the textbook (-b + sqrt(...)) / 2a loses
    // digits there when 4ac << b^2 and divides by a, which is 0 wherever the
    // bin's spline is linear (d^k = d^{k+1} = s_k). For b < 0 it is the other
    // way round: -b - sqrt(...) cancels (near the top of a bin whose mean
    // slope s_k is far below d^{k+1}, xi comes out wrong by ~1e-4 in float32),
    // and since a + b = h_k s_k, b < 0 gives a > h_k s_k > 0, so the textbook
    // root, whose two terms then add, is exact to a few ulps. Each branch's
    // denominator is made harmless where it is not taken (at::where passes
    // that branch a zero gradient, and 0 / 0 would still be NaN). The
    // discriminant is >= 0 in exact arithmetic (monotone g has exactly one
    // root in the bin); the clamp stops rounding from turning a near-zero one
    // into a NaN through sqrt.
    const at::Tensor dy = v - y_k;
    const at::Tensor a = h_k * (s_k - d_k) + dy * curvature;
    const at::Tensor b = h_k * d_k - dy * curvature;
    const at::Tensor c = -s_k * dy;
    const at::Tensor root = at::sqrt((b.square() - 4.0 * a * c).clamp_min(0.0));
    const at::Tensor b_nonnegative = b >= 0.0;
    const at::Tensor small_root_den = at::where(b_nonnegative, -b - root, -at::ones_like(b));
    const at::Tensor large_root_den = at::where(b_nonnegative, at::ones_like(a), 2.0 * a);
    xi = at::where(b_nonnegative, 2.0 * c / small_root_den, (-b + root) / large_root_den)
             .clamp(0.0, 1.0);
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

// --- The fused CPU pass ---------------------------------------------------
//
// Three autograd nodes for the whole spline instead of about 40 ops, each
// with its own pass over the elements and its own backward node: ATen's
// softmax of the width and height logits, then one node that walks the
// elements once, forming each element's knots and K + 1 derivatives (the
// softplus fused), finding its bin and evaluating the spline and its
// log-derivative, with the backward pass written out by hand below. The
// softmax stays ATen's because narrow bins are ill-conditioned: a bin of
// the minimum width 1e-3 (2B) is the difference of two knots of size ~B, so
// a one-ulp change of the softmax moves its width by ~1e-4 relative, and the
// fused pass would drift from the plain one by that much. With ATen's
// softmax, the float32 arithmetic follows RationalQuadraticSplinePlain
// operation for operation (the knot cumsum accumulated in double, as ATen's
// CPU cumsum does), so the knots are the plain pass's bit for bit and the
// outputs agree to a few ulps; the backward works in double and agrees with
// autograd's float32 chain to float round-off (tests/test_spline_kernel.cc).
namespace {

// softplus(u) = log(1 + e^u), with ATen's threshold (beta 1, threshold 20).
float Softplus(float u) { return u > 20.0f ? u : std::log1p(std::exp(u)); }
// d softplus / du = sigmoid(u), as ATen's softplus backward computes it.
double SoftplusGrad(float u) {
  if (u > 20.0f) return 1.0;
  const double z = std::exp(static_cast<double>(u));
  return z / (z + 1.0);
}

// One element's normalised spline: the K + 1 knots in x and in y, and the
// derivative logits (only the two knot derivatives of the element's bin are
// formed: the bin search needs none of them).
struct SplineParams {
  int64_t bins = 0;
  float* x_knots = nullptr;                  // [K + 1]
  float* y_knots = nullptr;                  // [K + 1]
  const float* derivative_logits = nullptr;  // [K - 1]

  /// d^j = m + softplus(u_{j-1}) for the interior knots, 1 at the two ends.
  float Derivative(int64_t j) const {
    if (j == 0 || j == bins) return 1.0f;
    return static_cast<float>(kMinDerivative) + Softplus(derivative_logits[j - 1]);
  }
};

// Knots() on one element from p = softmax(u): sizes m + (1 - m K) p, knots
// -B, 2B cumsum(sizes) - B (interior), B.
void ElementKnots(const float* p, int64_t k, float min_size, float bound, float* knots) {
  const float scale = static_cast<float>(1.0 - static_cast<double>(min_size) * k);
  const float two_bound = 2.0f * bound;
  double acc = 0.0;
  knots[0] = -bound;
  for (int64_t i = 0; i + 1 < k; ++i) {
    acc += static_cast<double>(min_size + scale * p[i]);
    knots[i + 1] = two_bound * static_cast<float>(acc) - bound;
  }
  knots[k] = bound;
}

void ElementParams(const float* pw, const float* ph, const float* ud, float bound,
                   SplineParams* sp) {
  const int64_t k = sp->bins;
  ElementKnots(pw, k, static_cast<float>(kMinBinWidth), bound, sp->x_knots);
  ElementKnots(ph, k, static_cast<float>(kMinBinHeight), bound, sp->y_knots);
  sp->derivative_logits = ud;
}

// BinIndex() on one element: the number of interior knots <= v, in 0..K-1.
int64_t ElementBin(const float* knots, int64_t k, float v) {
  int64_t bin = 0;
  for (int64_t j = 1; j < k; ++j) bin += v >= knots[j] ? 1 : 0;
  return bin;
}

// One element's bin quantities, as the plain pass names them.
struct Local {
  int64_t bin = 0;
  float x_k = 0, w_k = 0, y_k = 0, h_k = 0, d_k = 0, d_k1 = 0, s_k = 0, xi = 0;
  bool xi_free = true;  // xi was not clamped (autograd's clamp passes no gradient otherwise)
  float out = 0, logdet = 0;
};

// The plain pass's arithmetic on one element inside [-B, B].
Local ElementSpline(const SplineParams& sp, float v, bool inverse) {
  Local l;
  const int64_t k = sp.bins;
  l.bin = ElementBin(inverse ? sp.y_knots : sp.x_knots, k, v);
  const int64_t b = l.bin;
  l.x_k = sp.x_knots[b];
  l.w_k = sp.x_knots[b + 1] - sp.x_knots[b];
  l.y_k = sp.y_knots[b];
  l.h_k = sp.y_knots[b + 1] - sp.y_knots[b];
  l.d_k = sp.Derivative(b);
  l.d_k1 = sp.Derivative(b + 1);
  l.s_k = l.h_k / l.w_k;
  const float curvature = l.d_k1 + l.d_k - 2.0f * l.s_k;
  float raw;
  if (!inverse) {
    raw = (v - l.x_k) / l.w_k;
  } else {
    // Appendix A's root, the form without cancellation for the sign of b
    // (see the plain pass).
    const float dy = v - l.y_k;
    const float a = l.h_k * (l.s_k - l.d_k) + dy * curvature;
    const float bq = l.h_k * l.d_k - dy * curvature;
    const float c = -l.s_k * dy;
    const float root = std::sqrt(std::max(bq * bq - 4.0f * a * c, 0.0f));
    raw = bq >= 0.0f ? 2.0f * c / (-bq - root) : (-bq + root) / (2.0f * a);
  }
  l.xi_free = raw >= 0.0f && raw <= 1.0f;
  l.xi = std::min(std::max(raw, 0.0f), 1.0f);
  const float xi = l.xi;
  const float xi_1m = xi * (1.0f - xi);
  const float denominator = l.s_k + curvature * xi_1m;
  if (!inverse) {
    l.out = l.y_k + l.h_k * (l.s_k * (xi * xi) + l.d_k * xi_1m) / denominator;
  } else {
    l.out = l.x_k + xi * l.w_k;
  }
  const float one_m = 1.0f - xi;
  const float numerator =
      (l.s_k * l.s_k) * (l.d_k1 * (xi * xi) + 2.0f * l.s_k * xi_1m + l.d_k * (one_m * one_m));
  const float logdet = std::log(numerator) - 2.0f * std::log(denominator);
  l.logdet = inverse ? -logdet : logdet;
  return l;
}

// Gradients of a Y + b LD with respect to the bin quantities, where
// Y(x) = g(x) and LD(x) = log g'(x) are the forward spline and its
// log-derivative at x = x^k + xi w_k (Sec. 3.1):
//   t = xi (1 - xi), c = d^{k+1} + d^k - 2 s,
//   Y = y^k + h R, R = [s xi^2 + d^k t] / [s + c t] = Num / Den,
//   LD = log(s^2 Q) - 2 log Den, Q = d^{k+1} xi^2 + 2 s t + d^k (1 - xi)^2,
// with xi = (x - x^k) / w and s = h / w. Partials (dt/dxi = 1 - 2 xi):
//   dNum/dxi = 2 s xi + d^k (1 - 2 xi), dNum/ds = xi^2, dNum/dd^k = t;
//   dDen/dxi = c (1 - 2 xi), dDen/ds = 1 - 2 t, dDen/dd^k = dDen/dd^{k+1} = t;
//   dR/dv = (dNum/dv - R dDen/dv) / Den;
//   dLD/dxi = [2 d^{k+1} xi + 2 s (1 - 2 xi) - 2 d^k (1 - xi)] / Q - 2 c (1 - 2 xi) / Den,
//   dLD/ds = 2 / s + 2 t / Q - 2 (1 - 2 t) / Den,
//   dLD/dd^k = (1 - xi)^2 / Q - 2 t / Den, dLD/dd^{k+1} = xi^2 / Q - 2 t / Den;
// then the chain through xi and s: d/dx = (d/dxi) / w, d/dx^k = -(d/dxi) / w,
// d/dw = -(d/dxi) xi / w - (d/ds) s / w, d/dh = R a + (d/ds) / w, d/dy^k = a.
// xi_free = false: xi is a constant (clamped), as autograd's clamp has it.
struct LocalGrad {
  double x = 0, x_k = 0, w_k = 0, y_k = 0, h_k = 0, d_k = 0, d_k1 = 0;
  double ld_x = 0;   // dLD/dx alone (the inverse needs it)
  double slope = 0;  // g'(x) = e^LD
};

LocalGrad ElementGrad(const Local& l, double a, double b) {
  LocalGrad g;
  const double xi = l.xi, s = l.s_k, h = l.h_k, w = l.w_k, dk = l.d_k, dk1 = l.d_k1;
  const double t = xi * (1.0 - xi), dt = 1.0 - 2.0 * xi, c = dk1 + dk - 2.0 * s;
  const double num = s * xi * xi + dk * t, den = s + c * t, r = num / den;
  const double q = dk1 * xi * xi + 2.0 * s * t + dk * (1.0 - xi) * (1.0 - xi);
  const double dr_dxi = (2.0 * s * xi + dk * dt - r * c * dt) / den;
  const double dr_ds = (xi * xi - r * (1.0 - 2.0 * t)) / den;
  const double dr_ddk = (t - r * t) / den;
  const double dr_ddk1 = (-r * t) / den;
  const double dld_dxi =
      (2.0 * dk1 * xi + 2.0 * s * dt - 2.0 * dk * (1.0 - xi)) / q - 2.0 * c * dt / den;
  const double dld_ds = 2.0 / s + 2.0 * t / q - 2.0 * (1.0 - 2.0 * t) / den;
  const double dld_ddk = (1.0 - xi) * (1.0 - xi) / q - 2.0 * t / den;
  const double dld_ddk1 = xi * xi / q - 2.0 * t / den;
  const double g_xi = l.xi_free ? a * h * dr_dxi + b * dld_dxi : 0.0;
  const double g_s = a * h * dr_ds + b * dld_ds;
  g.d_k = a * h * dr_ddk + b * dld_ddk;
  g.d_k1 = a * h * dr_ddk1 + b * dld_ddk1;
  g.h_k = a * r + g_s / w;
  g.y_k = a;
  g.w_k = -g_xi * xi / w - g_s * s / w;
  g.x_k = -g_xi / w;
  g.x = g_xi / w;
  g.ld_x = l.xi_free ? dld_dxi / w : 0.0;
  g.slope = s * s * q / (den * den);
  return g;
}

// The gradient with respect to the softmax p [K] of one knot vector, from
// the gradients of knots `bin` and `bin + 1` (g_left, g_right): interior
// knot j = 2B C_{j-1} - B with C the cumsum of the sizes m + (1 - m K) p, so
// dL/dp_i = 2B (1 - m K) sum over the interior knots j > i of dL/dknot_j
// (the pinned end knots -B and B take no gradient). ATen's softmax node
// carries it on to the logits.
void KnotSoftmaxGrad(int64_t k, int64_t bin, double g_left, double g_right, double min_size,
                     double bound, float* grad_p) {
  const double scale = 2.0 * bound * (1.0 - min_size * static_cast<double>(k));
  const double left = bin >= 1 ? g_left : 0.0;            // knot `bin` interior?
  const double right = bin + 1 <= k - 1 ? g_right : 0.0;  // knot `bin + 1` interior?
  for (int64_t i = 0; i < k; ++i) {
    const double g = i < bin ? left + right : (i == bin ? right : 0.0);
    grad_p[i] = static_cast<float>(scale * g);
  }
}

// Per-element scratch for one chunk of elements.
struct Scratch {
  explicit Scratch(int64_t k) : buffer(static_cast<size_t>(2 * (k + 1))) {
    sp.bins = k;
    sp.x_knots = buffer.data();
    sp.y_knots = buffer.data() + (k + 1);
  }
  std::vector<float> buffer;
  SplineParams sp;
};

constexpr int64_t kSplineGrain = 512;  // elements per parallel chunk

// The forward pass over m elements (all float32 contiguous): uw, uh [m, K]
// are the softmaxes of the width and height logits, ud [m, K - 1] the
// derivative logits.
void SplineForwardKernel(const float* x, const float* uw, const float* uh, const float* ud,
                         int64_t m, int64_t k, float bound, bool inverse, float* out,
                         float* logdet) {
  at::parallel_for(0, m, kSplineGrain, [&](int64_t begin, int64_t end) {
    Scratch scratch(k);
    for (int64_t e = begin; e < end; ++e) {
      const float v = x[e];
      if (!(v >= -bound && v <= bound)) {
        out[e] = v;
        logdet[e] = 0.0f;
        continue;
      }
      ElementParams(uw + e * k, uh + e * k, ud + e * (k - 1), bound, &scratch.sp);
      const Local l = ElementSpline(scratch.sp, v, inverse);
      out[e] = l.out;
      logdet[e] = l.logdet;
    }
  });
}

// The backward pass: upstream gradients g_out, g_logdet [m] (either may be
// null: zero), into grad_x [m], grad_uw, grad_uh [m, K] (with respect to the
// softmaxes uw, uh), grad_ud [m, K - 1].
void SplineBackwardKernel(const float* x, const float* uw, const float* uh, const float* ud,
                          int64_t m, int64_t k, float bound, bool inverse, const float* g_out,
                          const float* g_logdet, float* grad_x, float* grad_uw, float* grad_uh,
                          float* grad_ud) {
  at::parallel_for(0, m, kSplineGrain, [&](int64_t begin, int64_t end) {
    Scratch scratch(k);
    for (int64_t e = begin; e < end; ++e) {
      const float v = x[e];
      const double go = g_out != nullptr ? g_out[e] : 0.0;
      const double gl = g_logdet != nullptr ? g_logdet[e] : 0.0;
      float* gw = grad_uw + e * k;
      float* gh = grad_uh + e * k;
      float* gd = grad_ud + e * (k - 1);
      if (!(v >= -bound && v <= bound)) {
        // The identity tail: dout/dx = 1, no dependence on the parameters.
        grad_x[e] = static_cast<float>(go);
        std::fill(gw, gw + k, 0.0f);
        std::fill(gh, gh + k, 0.0f);
        std::fill(gd, gd + (k - 1), 0.0f);
        continue;
      }
      ElementParams(uw + e * k, uh + e * k, ud + e * (k - 1), bound, &scratch.sp);
      const Local l = ElementSpline(scratch.sp, v, inverse);
      LocalGrad g;
      if (!inverse) {
        g = ElementGrad(l, go, gl);
        grad_x[e] = static_cast<float>(g.x);
      } else if (l.xi_free) {
        // The inverse x(y) solves g(x) = y, so dx/dy = 1 / g'(x) and
        // dx/dtheta = -(dg/dtheta) / g'(x) (implicit function theorem), and
        // its log-derivative is -LD(x). For L = go x - gl LD(x):
        //   dL/dy = e / g', dL/dtheta = -(e / g') dY/dtheta - gl dLD/dtheta,
        // with e = go - gl dLD/dx: the forward gradients with a = -e / g', b = -gl.
        const LocalGrad at_x = ElementGrad(l, 0.0, 1.0);
        const double e_coef = go - gl * at_x.ld_x;
        g = ElementGrad(l, -e_coef / at_x.slope, -gl);
        grad_x[e] = static_cast<float>(e_coef / at_x.slope);
      } else {
        // Clamped root (rounding at a bin edge): x = x^k + xi w_k with xi a
        // constant, as autograd differentiates the plain pass.
        g = ElementGrad(l, 0.0, -gl);
        g.x_k += go;
        g.w_k += go * l.xi;
        grad_x[e] = 0.0f;
      }
      KnotSoftmaxGrad(k, l.bin, g.x_k - g.w_k, g.w_k, kMinBinWidth, bound, gw);
      KnotSoftmaxGrad(k, l.bin, g.y_k - g.h_k, g.h_k, kMinBinHeight, bound, gh);
      std::fill(gd, gd + (k - 1), 0.0f);
      // d^j = m + softplus(u_{j-1}) for the interior knots j = 1..K-1.
      if (l.bin >= 1)
        gd[l.bin - 1] += static_cast<float>(g.d_k * SoftplusGrad(ud[e * (k - 1) + l.bin - 1]));
      if (l.bin + 1 <= k - 1)
        gd[l.bin] += static_cast<float>(g.d_k1 * SoftplusGrad(ud[e * (k - 1) + l.bin]));
    }
  });
}

using torch::autograd::AutogradContext;
using torch::autograd::variable_list;

struct SplineFunction : public torch::autograd::Function<SplineFunction> {
  static variable_list forward(AutogradContext* ctx, const at::Tensor& inputs, const at::Tensor& uw,
                               const at::Tensor& uh, const at::Tensor& ud, double bound,
                               bool inverse) {
    const at::Tensor x = inputs.contiguous(), w = uw.contiguous(), h = uh.contiguous(),
                     d = ud.contiguous();
    at::Tensor out = at::empty_like(x), logdet = at::empty_like(x);
    SplineForwardKernel(x.data_ptr<float>(), w.data_ptr<float>(), h.data_ptr<float>(),
                        d.data_ptr<float>(), x.numel(), w.size(-1), static_cast<float>(bound),
                        inverse, out.data_ptr<float>(), logdet.data_ptr<float>());
    ctx->save_for_backward({x, w, h, d});
    ctx->saved_data["bound"] = bound;
    ctx->saved_data["inverse"] = inverse;
    return {out, logdet};
  }

  static variable_list backward(AutogradContext* ctx, variable_list grads) {
    const auto saved = ctx->get_saved_variables();
    const at::Tensor &x = saved[0], &w = saved[1], &h = saved[2], &d = saved[3];
    const double bound = ctx->saved_data["bound"].toDouble();
    const bool inverse = ctx->saved_data["inverse"].toBool();
    const at::Tensor g_out = grads[0].defined() ? grads[0].contiguous() : at::Tensor();
    const at::Tensor g_logdet = grads[1].defined() ? grads[1].contiguous() : at::Tensor();
    at::Tensor grad_x = at::empty_like(x), grad_w = at::empty_like(w), grad_h = at::empty_like(h),
               grad_d = at::empty_like(d);
    SplineBackwardKernel(x.data_ptr<float>(), w.data_ptr<float>(), h.data_ptr<float>(),
                         d.data_ptr<float>(), x.numel(), w.size(-1), static_cast<float>(bound),
                         inverse, g_out.defined() ? g_out.data_ptr<float>() : nullptr,
                         g_logdet.defined() ? g_logdet.data_ptr<float>() : nullptr,
                         grad_x.data_ptr<float>(), grad_w.data_ptr<float>(),
                         grad_h.data_ptr<float>(), grad_d.data_ptr<float>());
    return {grad_x, grad_w, grad_h, grad_d, at::Tensor(), at::Tensor()};
  }
};

bool fused_spline_enabled = true;

bool FusedSplineApplies(const at::Tensor& inputs, const at::Tensor& uw, const at::Tensor& uh,
                        const at::Tensor& ud) {
  if (!fused_spline_enabled) return false;
  for (const at::Tensor* t : {&inputs, &uw, &uh, &ud}) {
    if (!t->device().is_cpu() || t->scalar_type() != at::kFloat) return false;
  }
  return inputs.sizes() == uw.sizes().slice(0, uw.dim() - 1) && uw.sizes() == uh.sizes() &&
         ud.sizes().slice(0, ud.dim() - 1) == inputs.sizes();
}

}  // namespace

std::pair<at::Tensor, at::Tensor> RationalQuadraticSpline(
    const at::Tensor& inputs, const at::Tensor& unnormalized_widths,
    const at::Tensor& unnormalized_heights, const at::Tensor& unnormalized_derivatives,
    double tail_bound, bool inverse) {
  CheckSplineArguments(unnormalized_widths, unnormalized_heights, unnormalized_derivatives,
                       tail_bound);
  if (!FusedSplineApplies(inputs, unnormalized_widths, unnormalized_heights,
                          unnormalized_derivatives)) {
    return RationalQuadraticSplinePlain(inputs, unnormalized_widths, unnormalized_heights,
                                        unnormalized_derivatives, tail_bound, inverse);
  }
  auto outputs = SplineFunction::apply(inputs, at::softmax(unnormalized_widths, -1),
                                       at::softmax(unnormalized_heights, -1),
                                       unnormalized_derivatives, tail_bound, inverse);
  return {outputs[0], outputs[1]};
}

namespace detail {
bool FusedSplineEnabled() { return fused_spline_enabled; }
void SetFusedSplineEnabled(bool enabled) { fused_spline_enabled = enabled; }
}  // namespace detail

}  // namespace ivpost::flows
