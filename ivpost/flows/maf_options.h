#pragma once

#include <torch/arg.h>

#include <cstdint>
#include <vector>

namespace ivpost::flows {

/// Conditional MAF options; defaults are sbi's build_maf
/// (sbi neural_nets/net_builders/flow.py, MAFConfig).
struct MafOptions {
  MafOptions(int64_t features, int64_t context_features)
      : features_(features), context_features_(context_features) {}
  MafOptions() = default;
  TORCH_ARG(int64_t, features) = 1;          ///< D_theta >= 1
  TORCH_ARG(int64_t, context_features) = 1;  ///< D_x >= 1
  TORCH_ARG(int64_t, hidden) = 50;
  TORCH_ARG(int64_t, transforms) = 5;
  TORCH_ARG(int64_t, blocks) = 2;       ///< masked hidden layers after the first (3 in all)
  TORCH_ARG(bool, batch_norm) = false;  ///< sbi HEAD: off; sbi <= 0.17: on
  TORCH_ARG(uint64_t, seed) = 0;        ///< draws the fixed random permutations
  /// Empty (the default, sbi's MAF): the flow lives on R^D and can leak mass
  /// out of a bounded prior. Both given (D values each, low < high): the flow
  /// lives on the box [low, high]^D, through an elementwise logit before the
  /// z-scoring (docs/certificates.md, "Box support"): no leakage, and a density that
  /// can stay high right up to a face of the box.
  TORCH_ARG(std::vector<double>, support_low);
  TORCH_ARG(std::vector<double>, support_high);

 public:
  bool bounded() const { return !support_low_.empty(); }
};

}  // namespace ivpost::flows
