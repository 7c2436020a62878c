// x = A theta + b + noise_std * eps, eps ~ N(0, I): a task whose posterior is
// known in closed form (under a box prior wide enough, the Gaussian
// N(mu, S) with S = noise_std^2 (A^T A)^-1, mu = S A^T (x_o - b) / noise_std^2),
// used to test inference against an oracle.
#pragma once

#include "ivpost/envs/analytic/linear_gaussian_options.h"
#include "ivpost/inference/simulator.h"

namespace ivpost::envs {

class LinearGaussianSimulator : public inference::Simulator {
 public:
  /// Throws std::invalid_argument when A is not [C, D] or b not [C].
  LinearGaussianSimulator(const LinearGaussianSpec& spec, int64_t parameter_dim);
  at::Tensor simulate(const at::Tensor& theta, const inference::BatchInfo& batch) override;
  int64_t output_dim() const override { return matrix_.size(0); }
  std::string name() const override { return "linear_gaussian"; }
  bool x_is_reward() const override { return false; }

  const at::Tensor& matrix() const { return matrix_; }  ///< A, float64 [C, D]
  const at::Tensor& offset() const { return offset_; }  ///< b, float64 [C]
  double noise_std() const { return noise_std_; }

 private:
  at::Tensor matrix_, offset_;
  double noise_std_;
};

}  // namespace ivpost::envs
