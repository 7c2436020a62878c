// `simulator.linear_gaussian`'s options (docs/specs.md).
#pragma once

#include <vector>

namespace ivpost::envs {

/// `simulator.linear_gaussian`: x = A theta + b + N(0, noise_std^2 I), an analytic test task.
struct LinearGaussianSpec {
  std::vector<std::vector<double>> matrix;  ///< A [C, D]; empty = identity (C = D)
  std::vector<double> offset;               ///< b [C]; empty = zeros
  double noise_std = 0.1;
};

struct EnvType;
/// The registry entry of type `linear_gaussian` (keys, reader, factory).
EnvType LinearGaussianEnvType();

}  // namespace ivpost::envs
