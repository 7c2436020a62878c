#include "ivpost/envs/benchmark/benchmark_tasks.h"

#include <cmath>
#include <limits>
#include <stdexcept>

#include "ivpost/util/random.h"

namespace ivpost::envs {
namespace {

constexpr double kPi = 3.141592653589793;
constexpr double kSqrtHalf = 0.7071067811865476;

void CheckTheta(const at::Tensor& theta, int64_t d, const std::string& name) {
  if (theta.dim() != 2 || theta.size(1) != d) {
    throw std::invalid_argument(name + ": expected theta [B, " + std::to_string(d) + "]");
  }
}

/// SLCP's covariance S of one theta, as its Cholesky factor (l00, l10, l11).
struct Cholesky2 {
  double l00, l10, l11;
};

Cholesky2 SlcpCholesky(const double* theta) {
  // sbibm adds eps = 1e-6 to the diagonal "to ensure PSD".
  constexpr double kJitter = 1e-6;
  const double s1 = theta[2] * theta[2];
  const double s2 = theta[3] * theta[3];
  const double rho = std::tanh(theta[4]);
  const double s00 = s1 * s1 + kJitter;
  const double s01 = rho * s1 * s2;
  const double s11 = s2 * s2 + kJitter;
  const double l00 = std::sqrt(s00);
  const double l10 = s01 / l00;
  return {l00, l10, std::sqrt(std::max(s11 - l10 * l10, 0.0))};
}

}  // namespace

at::Tensor TwoMoonsSimulator::simulate(const at::Tensor& theta, const inference::BatchInfo& batch) {
  CheckTheta(theta, 2, "two_moons");
  const at::Tensor t = theta.to(at::kCPU, at::kDouble).contiguous();
  const auto in = t.accessor<double, 2>();
  const int64_t b = theta.size(0);
  at::Tensor x = at::empty({b, 2}, at::kDouble);
  auto out = x.accessor<double, 2>();
  using K = TwoMoonsConstants;
  for (int64_t i = 0; i < b; ++i) {
    const auto g = static_cast<uint64_t>(batch.first_row + i);
    // Row g's angle is uniform number 4g of the batch seed, its radius the
    // normal number 2g + 1 (uniforms 4g + 2 and 4g + 3): disjoint counters.
    const double a = -0.5 * kPi + kPi * util::CounterUniform(batch.seed, 4 * g);
    const double r = K::kRadiusMean + K::kRadiusStd * util::CounterNormal(batch.seed, 2 * g + 1);
    const double z0 = (in[i][0] + in[i][1]) * kSqrtHalf;
    const double z1 = (-in[i][0] + in[i][1]) * kSqrtHalf;
    out[i][0] = r * std::cos(a) + K::kBaseOffset - std::fabs(z0);
    out[i][1] = r * std::sin(a) + z1;
  }
  return x.to(at::kFloat);
}

double TwoMoonsLogLikelihood(const double* theta, const double* x) {
  using K = TwoMoonsConstants;
  const double z0 = (theta[0] + theta[1]) * kSqrtHalf;
  const double z1 = (-theta[0] + theta[1]) * kSqrtHalf;
  const double u = x[0] + std::fabs(z0) - K::kBaseOffset;  // r cos a
  const double v = x[1] - z1;                              // r sin a
  if (!(u > 0)) return -std::numeric_limits<double>::infinity();
  const double r = std::sqrt(u * u + v * v);
  const double e = (r - K::kRadiusMean) / K::kRadiusStd;
  // N(r; mu, sd) for the radius, 1 / pi for the angle, 1 / r the polar Jacobian.
  return -0.5 * e * e - std::log(K::kRadiusStd * std::sqrt(2 * kPi)) - std::log(kPi) - std::log(r);
}

at::Tensor SlcpSimulator::simulate(const at::Tensor& theta, const inference::BatchInfo& batch) {
  CheckTheta(theta, 5, "slcp");
  const at::Tensor t = theta.to(at::kCPU, at::kDouble).contiguous();
  const auto in = t.accessor<double, 2>();
  const int64_t b = theta.size(0);
  at::Tensor x = at::empty({b, 2 * kDraws}, at::kDouble);
  auto out = x.accessor<double, 2>();
  for (int64_t i = 0; i < b; ++i) {
    const double* th = in[i].data();
    const Cholesky2 l = SlcpCholesky(th);
    const auto g = static_cast<uint64_t>(batch.first_row + i);
    for (int k = 0; k < kDraws; ++k) {
      // Normal number 8g + j of the batch seed for column j of row g.
      const double e0 = util::CounterNormal(batch.seed, 8 * g + 2 * k);
      const double e1 = util::CounterNormal(batch.seed, 8 * g + 2 * k + 1);
      out[i][2 * k] = th[0] + l.l00 * e0;
      out[i][2 * k + 1] = th[1] + l.l10 * e0 + l.l11 * e1;
    }
  }
  return x.to(at::kFloat);
}

double SlcpLogLikelihood(const double* theta, const double* x) {
  constexpr double kLogTwoPi = 1.8378770664093453;
  const Cholesky2 l = SlcpCholesky(theta);
  if (!(l.l00 > 0) || !(l.l11 > 0)) return -std::numeric_limits<double>::infinity();
  double sum = 0;
  for (int k = 0; k < SlcpSimulator::kDraws; ++k) {
    const double d0 = x[2 * k] - theta[0];
    const double d1 = x[2 * k + 1] - theta[1];
    const double e0 = d0 / l.l00;  // L^-1 d, forward substitution
    const double e1 = (d1 - l.l10 * e0) / l.l11;
    sum += -0.5 * (e0 * e0 + e1 * e1) - std::log(l.l00) - std::log(l.l11) - kLogTwoPi;
  }
  return sum;
}

}  // namespace ivpost::envs
