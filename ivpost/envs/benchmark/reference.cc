#include "ivpost/envs/benchmark/reference.h"

#include <ATen/ATen.h>

#include <algorithm>
#include <cmath>
#include <limits>
#include <numeric>
#include <stdexcept>

#include "ivpost/envs/benchmark/benchmark_tasks.h"
#include "ivpost/util/random.h"

namespace ivpost::envs {
namespace {

constexpr double kPi = 3.141592653589793;
constexpr double kSqrtHalf = 0.7071067811865476;

/// Sequential counter-based draws: uniform i is CounterUniform(seed', i) of one
/// stream, normal i CounterNormal(seed'', i) of another, so the two never share
/// counters.
class Draws {
 public:
  explicit Draws(uint64_t seed)
      : uniform_seed_(util::Mix64(seed ^ 0x75)), normal_seed_(util::Mix64(seed ^ 0x6e)) {}
  double Uniform() { return util::CounterUniform(uniform_seed_, uniform_++); }
  double Normal() { return util::CounterNormal(normal_seed_, normal_++); }

 private:
  uint64_t uniform_seed_, normal_seed_;
  uint64_t uniform_ = 0, normal_ = 0;
};

std::vector<double> Values(const at::Tensor& x, int64_t expected, const std::string& what) {
  const at::Tensor flat = x.to(at::kCPU, at::kDouble).contiguous().reshape({-1});
  if (flat.numel() != expected) {
    throw std::invalid_argument(what + ": expected x_o with " + std::to_string(expected) +
                                " values, got " + std::to_string(flat.numel()));
  }
  const double* p = flat.data_ptr<double>();
  return std::vector<double>(p, p + expected);
}

void CheckBox(const Box& box, size_t d, const std::string& what) {
  if (box.low.size() != d || box.high.size() != d) {
    throw std::invalid_argument(what + ": the box must have " + std::to_string(d) + " dimensions");
  }
  for (size_t j = 0; j < d; ++j) {
    if (!(box.low[j] < box.high[j])) throw std::invalid_argument(what + ": box low >= high");
  }
}

bool Inside(const Box& box, const double* theta) {
  for (size_t j = 0; j < box.low.size(); ++j) {
    if (!(theta[j] >= box.low[j] && theta[j] <= box.high[j])) return false;
  }
  return true;
}

}  // namespace

at::Tensor SliceSample(const LogDensity& log_density, const Box& box, int64_t n, uint64_t seed,
                       const SliceOptions& o) {
  const size_t d = box.low.size();
  CheckBox(box, d, "SliceSample");
  if (n < 1 || o.chains < 1 || o.thin < 1 || o.burn_in < 0 || o.init_draws < o.chains) {
    throw std::invalid_argument("SliceSample: bad options");
  }
  Draws draws(seed);
  // Inits: the `chains` best of `init_draws` prior draws (sampling importance
  // resampling would do as well; burn-in removes what the choice biases).
  std::vector<double> candidates(static_cast<size_t>(o.init_draws) * d);
  std::vector<double> score(static_cast<size_t>(o.init_draws));
  for (int64_t i = 0; i < o.init_draws; ++i) {
    double* t = &candidates[static_cast<size_t>(i) * d];
    for (size_t j = 0; j < d; ++j) t[j] = box.low[j] + (box.high[j] - box.low[j]) * draws.Uniform();
    score[static_cast<size_t>(i)] = log_density(t);
  }
  std::vector<int64_t> order(static_cast<size_t>(o.init_draws));
  std::iota(order.begin(), order.end(), 0);
  std::partial_sort(order.begin(), order.begin() + o.chains, order.end(),
                    [&](int64_t a, int64_t b) { return score[a] > score[b]; });
  if (!std::isfinite(score[static_cast<size_t>(order[static_cast<size_t>(o.chains - 1)])])) {
    throw std::runtime_error("SliceSample: fewer than " + std::to_string(o.chains) + " of " +
                             std::to_string(o.init_draws) +
                             " prior draws have a finite density; no chain can start");
  }

  const int64_t per_chain = (n + o.chains - 1) / o.chains;
  at::Tensor out = at::empty({n, static_cast<int64_t>(d)}, at::kDouble);
  auto acc = out.accessor<double, 2>();
  std::vector<double> x(d), probe(d);
  for (int64_t c = 0; c < o.chains; ++c) {
    const double* init = &candidates[static_cast<size_t>(order[static_cast<size_t>(c)]) * d];
    std::copy(init, init + d, x.begin());
    double fx = log_density(x.data());
    const int64_t sweeps = o.burn_in + per_chain * o.thin;
    for (int64_t s = 1; s <= sweeps; ++s) {
      for (size_t j = 0; j < d; ++j) {
        // The slice {t: log f(t) > y} along coordinate j, y = log f(x) - Exp(1).
        const double y = fx + std::log(draws.Uniform());
        const double w = o.width * (box.high[j] - box.low[j]);
        probe = x;
        const auto f_at = [&](double v) {
          probe[j] = v;
          return log_density(probe.data());
        };
        // Stepping out (Neal's Fig. 3), at most max_steps_out widths in all,
        // never past the box, where the density is zero.
        double left = x[j] - w * draws.Uniform();
        double right = left + w;
        int64_t steps_left = static_cast<int64_t>(std::floor(o.max_steps_out * draws.Uniform()));
        int64_t steps_right = o.max_steps_out - 1 - steps_left;
        while (steps_left > 0 && left > box.low[j] && f_at(left) > y) {
          left -= w;
          --steps_left;
        }
        while (steps_right > 0 && right < box.high[j] && f_at(right) > y) {
          right += w;
          --steps_right;
        }
        left = std::max(left, box.low[j]);
        right = std::min(right, box.high[j]);
        // Shrinkage (Fig. 5): x[j] is in the slice, so this ends.
        while (true) {
          const double v = left + (right - left) * draws.Uniform();
          const double fv = f_at(v);
          if (fv > y) {
            x[j] = v;
            fx = fv;
            break;
          }
          if (v < x[j]) {
            left = v;
          } else {
            right = v;
          }
          if (!(right - left > 0)) break;  // floating point: keep x
        }
      }
      if (s > o.burn_in && (s - o.burn_in) % o.thin == 0) {
        const int64_t k = (s - o.burn_in) / o.thin - 1;  // this chain's draw k
        const int64_t row = k * o.chains + c;
        if (row < n) {
          for (size_t j = 0; j < d; ++j) acc[row][static_cast<int64_t>(j)] = x[j];
        }
      }
    }
  }
  return out;
}

// Two moons, exactly. The simulator is x = p + f(theta) with p the noise
// point (r cos a + 0.25, r sin a) and f(theta) = (-|z0|, z1), z = R theta the
// rotation z0 = (theta1 + theta2) / sqrt2, z1 = (-theta1 + theta2) / sqrt2.
// So p(x_o | theta) = q(x_o - f(theta)), q the density of p (in polar
// coordinates about (0.25, 0): N(r; 0.1, 0.01^2) (1 / pi) (1 / r), the 1 / r
// being the polar Jacobian, for cos a > 0; zero elsewhere).
// The sampler draws p ~ q, a sign s = +-1 with probability 1/2 each, and sets
// z0 = s (p0 - x_o0), z1 = x_o1 - p1, theta = R^T z; it rejects p0 < x_o0
// (no theta has |z0| < 0) and theta outside the box. For fixed s the map
// p -> theta is a rotation composed with reflections and a shift, so
// |det| = 1, and it sends p onto the theta with sign(z0) = s and
// x_o - f(theta) = p. Each theta is reached by exactly one s, so an accepted
// theta has density (1/2) q(x_o - f(theta)) 1[theta in box], which is
// proportional to the posterior under the uniform prior: the draws are exact.
// (sbibm's two_moons _sample_reference_posterior does the same, without the
// p0 >= x_o0 rejection; the two differ only when a proposal has p0 < x_o0.)
at::Tensor TwoMoonsReference(const at::Tensor& x_o, const Box& box, int64_t n, uint64_t seed) {
  const std::vector<double> x = Values(x_o, 2, "TwoMoonsReference");
  CheckBox(box, 2, "TwoMoonsReference");
  using K = TwoMoonsConstants;
  Draws draws(seed);
  at::Tensor out = at::empty({n, 2}, at::kDouble);
  auto acc = out.accessor<double, 2>();
  const int64_t max_proposals = std::max<int64_t>(100000, 100000 * n);
  int64_t accepted = 0;
  for (int64_t tries = 0; accepted < n; ++tries) {
    if (tries >= max_proposals) {
      throw std::runtime_error("TwoMoonsReference: fewer than 1 in 10^5 proposals fall in the box");
    }
    const double a = -0.5 * kPi + kPi * draws.Uniform();
    const double r = K::kRadiusMean + K::kRadiusStd * draws.Normal();
    const double sign = draws.Uniform() < 0.5 ? -1.0 : 1.0;
    const double p0 = r * std::cos(a) + K::kBaseOffset;
    const double p1 = r * std::sin(a);
    if (p0 < x[0]) continue;
    const double z0 = sign * (p0 - x[0]);
    const double z1 = x[1] - p1;
    const double theta[2] = {(z0 - z1) * kSqrtHalf, (z0 + z1) * kSqrtHalf};
    if (!Inside(box, theta)) continue;
    acc[accepted][0] = theta[0];
    acc[accepted][1] = theta[1];
    ++accepted;
  }
  return out;
}

at::Tensor GaussianLinearUniformReference(const at::Tensor& x_o, const Box& box, int64_t n,
                                          uint64_t seed) {
  const auto d = static_cast<int64_t>(box.low.size());
  const std::vector<double> x = Values(x_o, d, "GaussianLinearUniformReference");
  CheckBox(box, static_cast<size_t>(d), "GaussianLinearUniformReference");
  // Under a uniform prior the posterior is N(x_o, 0.1 I) restricted to the
  // box, which factorises over dimensions; sbibm rejects whole vectors, the
  // same law.
  const double sd = std::sqrt(kGaussianLinearUniformVariance);
  Draws draws(seed);
  at::Tensor out = at::empty({n, d}, at::kDouble);
  auto acc = out.accessor<double, 2>();
  for (int64_t i = 0; i < n; ++i) {
    for (int64_t j = 0; j < d; ++j) {
      for (int64_t tries = 0;; ++tries) {
        if (tries > 10000000) {
          throw std::runtime_error(
              "GaussianLinearUniformReference: x_o is too far outside the box");
        }
        const double v = x[static_cast<size_t>(j)] + sd * draws.Normal();
        if (v >= box.low[static_cast<size_t>(j)] && v <= box.high[static_cast<size_t>(j)]) {
          acc[i][j] = v;
          break;
        }
      }
    }
  }
  return out;
}

at::Tensor SlcpReference(const at::Tensor& x_o, const Box& box, int64_t n, uint64_t seed,
                         const SliceOptions& options) {
  const std::vector<double> x = Values(x_o, 2 * SlcpSimulator::kDraws, "SlcpReference");
  CheckBox(box, 5, "SlcpReference");
  for (size_t j : {2, 3}) {
    if (box.low[j] != -box.high[j]) {
      throw std::invalid_argument(
          "SlcpReference: theta3 and theta4 need a box symmetric about 0 (low = -high)");
    }
  }
  // p(x | theta) depends on theta3, theta4 only through s1 = theta3^2 and
  // s2 = theta4^2, and the box is symmetric in them, so the posterior is
  // invariant under each sign flip: sampling the quarter theta3, theta4 >= 0
  // and giving each sign a fair coin is exact, and the chains need not cross
  // between the four mirror modes.
  Box half = box;
  half.low[2] = 0;
  half.low[3] = 0;
  at::Tensor out =
      SliceSample([&x](const double* theta) { return SlcpLogLikelihood(theta, x.data()); }, half, n,
                  seed, options);
  Draws signs(util::Mix64(seed ^ 0x5349474e));
  auto acc = out.accessor<double, 2>();
  for (int64_t i = 0; i < n; ++i) {
    for (int64_t j : {2, 3}) {
      if (signs.Uniform() < 0.5) acc[i][j] = -acc[i][j];
    }
  }
  return out;
}

at::Tensor ReferencePosterior(const std::string& task, const at::Tensor& x_o, const Box& box,
                              int64_t n, uint64_t seed) {
  if (task == "two_moons") return TwoMoonsReference(x_o, box, n, seed);
  if (task == "gaussian_linear_uniform") return GaussianLinearUniformReference(x_o, box, n, seed);
  if (task == "slcp") return SlcpReference(x_o, box, n, seed);
  throw std::invalid_argument("no reference posterior for task '" + task +
                              "' (known: two_moons, gaussian_linear_uniform, slcp)");
}

}  // namespace ivpost::envs
