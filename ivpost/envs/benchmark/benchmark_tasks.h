// The simulators of three tasks of the simulation-based inference benchmark
// (Lueckmann et al. 2021, "Benchmarking Simulation-Based Inference", AISTATS,
// Appendix T; sbibm, sbibm/tasks/<task>/task.py): tasks whose posterior can be
// sampled exactly or by a validated MCMC (envs/benchmark/reference.h), for the
// estimator ablation of docs/estimators.md. Every draw is a counter-based
// function of (batch seed, global row), so x does not depend on the batch
// split or the worker count (as linear_gaussian.h).
#pragma once

#include <string>

#include "ivpost/inference/simulator.h"

namespace ivpost::envs {

/// Two moons (sbibm two_moons, Appendix T.8), D = 2, C = 2: a ~ U(-pi/2, pi/2),
/// r ~ N(0.1, 0.01^2), p = (r cos a + 0.25, r sin a), and
/// x = p + (-|theta1 + theta2| / sqrt2, (-theta1 + theta2) / sqrt2).
/// sbibm's prior is U(-1, 1)^2.
class TwoMoonsSimulator : public inference::Simulator {
 public:
  at::Tensor simulate(const at::Tensor& theta, const inference::BatchInfo& batch) override;
  int64_t output_dim() const override { return 2; }
  std::string name() const override { return "two_moons"; }
  bool x_is_reward() const override { return false; }
};

/// SLCP, "simple likelihood, complex posterior" (sbibm slcp, Appendix T.4;
/// Papamakarios et al. 2019, "Sequential Neural Likelihood", Sec. 5.2), D = 5,
/// C = 8: m = (theta1, theta2), s1 = theta3^2, s2 = theta4^2, rho = tanh(theta5),
/// x = 4 iid draws of N(m, S), S = [[s1^2, rho s1 s2], [rho s1 s2, s2^2]] + 1e-6 I
/// (sbibm's jitter), flattened draw by draw (x1_1, x1_2, x2_1, ...).
/// sbibm's prior is U(-3, 3)^5.
class SlcpSimulator : public inference::Simulator {
 public:
  static constexpr int kDraws = 4;
  at::Tensor simulate(const at::Tensor& theta, const inference::BatchInfo& batch) override;
  int64_t output_dim() const override { return 2 * kDraws; }
  std::string name() const override { return "slcp"; }
  bool x_is_reward() const override { return false; }
};

/// SLCP's log-likelihood log p(x | theta) (theta [5], x [8], both plain
/// arrays): the sum of the 4 bivariate normal log-densities, with the same S
/// as the simulator.
double SlcpLogLikelihood(const double* theta, const double* x);

/// Two moons' log-likelihood log p(x | theta) (theta [2], x [2]): the density of
/// p = x - (-|z0|, z1) under the noise, N(r; 0.1, 0.01^2) / (pi r) with r, a the
/// polar coordinates of p - (0.25, 0), and -inf where cos a <= 0.
double TwoMoonsLogLikelihood(const double* theta, const double* x);

/// The constants of sbibm's two moons.
struct TwoMoonsConstants {
  static constexpr double kBaseOffset = 0.25;
  static constexpr double kRadiusMean = 0.1;
  static constexpr double kRadiusStd = 0.01;
};

/// The variance of gaussian_linear_uniform's noise: sbibm's simulator_scale,
/// which its task.py uses as the covariance (precision_matrix =
/// inverse(0.1 I)), though its docstring calls it a standard deviation.
inline constexpr double kGaussianLinearUniformVariance = 0.1;

}  // namespace ivpost::envs
