#pragma once

#include <torch/arg.h>

#include <cstdint>
#include <vector>

namespace ivpost::flows {

/// Conditional neural spline flow options; defaults are sbi's build_nsf
/// (sbi neural_nets/net_builders/flow.py). Mirrors MafOptions field by field
/// where the two share a meaning.
struct NsfOptions {
  NsfOptions(int64_t features, int64_t context_features)
      : features_(features), context_features_(context_features) {}
  NsfOptions() = default;
  TORCH_ARG(int64_t, features) = 1;          ///< D_theta >= 1
  TORCH_ARG(int64_t, context_features) = 1;  ///< D_x >= 1
  TORCH_ARG(int64_t, hidden) = 50;           ///< width of every conditioner layer
  TORCH_ARG(int64_t, transforms) = 5;        ///< spline coupling layers
  TORCH_ARG(int64_t, bins) = 10;             ///< spline bins K on [-tail_bound, tail_bound]
  TORCH_ARG(double, tail_bound) = 3.0;       ///< B (standardised units); identity outside
  TORCH_ARG(int64_t, blocks) = 2;            ///< residual blocks of each conditioner (D >= 2)
  /// D = 1 only: hidden layers of the context-only spline net
  /// (sbi hidden_layers_spline_context, ContextSplineMap).
  TORCH_ARG(int64_t, context_layers) = 1;
  /// sbi: a learned LU-parameterised linear layer (nflows LULinear, identity
  /// initialised) after each coupling layer when D >= 2. Off: coupling layers only.
  TORCH_ARG(bool, lu_linear) = true;
  /// Kept so that the options mirror MafOptions (the spec sets both from one
  /// place). sbi's NSF draws no random permutation (alternating masks and the
  /// LU layer mix the dimensions), so nothing in the flow depends on it today.
  TORCH_ARG(uint64_t, seed) = 0;
  /// Box support as in MafOptions: empty = R^D; both given (D values each,
  /// low < high) = the box [low, high]^D through an elementwise logit before
  /// the z-scoring.
  TORCH_ARG(std::vector<double>, support_low);
  TORCH_ARG(std::vector<double>, support_high);

 public:
  bool bounded() const { return !support_low_.empty(); }
};

}  // namespace ivpost::flows
