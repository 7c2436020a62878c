#pragma once

#include <torch/arg.h>

#include <cstdint>
#include <vector>

namespace ivpost::flows {

/// Conditional mixture density network options; defaults are sbi's build_mdn
/// (sbi neural_nets/net_builders/mdn.py: hidden_features 50, num_components 10).
/// Mirrors MafOptions and NsfOptions field by field where they share a meaning.
struct MdnOptions {
  MdnOptions(int64_t features, int64_t context_features)
      : features_(features), context_features_(context_features) {}
  MdnOptions() = default;
  TORCH_ARG(int64_t, features) = 1;          ///< D_theta >= 1
  TORCH_ARG(int64_t, context_features) = 1;  ///< D_x >= 1
  TORCH_ARG(int64_t, hidden) = 50;           ///< width of both hidden layers
  TORCH_ARG(int64_t, components) = 10;       ///< K, full-covariance Gaussians in the mixture
  /// Kept so that the options mirror MafOptions (the spec sets all from one
  /// place). An MDN has no random permutation; nothing depends on it today.
  TORCH_ARG(uint64_t, seed) = 0;
  /// Box support as in MafOptions: empty = R^D; both given (D values each,
  /// low < high) = the box [low, high]^D through an elementwise logit before
  /// the z-scoring, so that the mixture lives on the logit scale.
  TORCH_ARG(std::vector<double>, support_low);
  TORCH_ARG(std::vector<double>, support_high);

 public:
  bool bounded() const { return !support_low_.empty(); }
};

}  // namespace ivpost::flows
