// The estimator's type and options, apart from the modules (conditional_flow.h),
// so that the spec layer names them without LibTorch's module headers.
#pragma once

#include <cstdint>
#include <stdexcept>
#include <string>
#include <string_view>
#include <utility>
#include <vector>

#include "ivpost/flows/maf_options.h"
#include "ivpost/flows/mdn_options.h"
#include "ivpost/flows/nsf_options.h"

namespace ivpost::flows {

/// Which estimator: the spec's inference.flow.type, a certificate's flow.type.
enum class FlowType { kMaf, kNsf, kMdn };

/// "maf", "nsf" or "mdn": the spelling of the spec and the certificate metadata.
inline const char* FlowTypeName(FlowType type) {
  switch (type) {
    case FlowType::kMaf:
      return "maf";
    case FlowType::kNsf:
      return "nsf";
    case FlowType::kMdn:
      return "mdn";
  }
  return "?";
}

/// Every type, in enum order: what FlowTypeFromName and a command's `--flow` accept.
inline constexpr FlowType kFlowTypes[] = {FlowType::kMaf, FlowType::kNsf, FlowType::kMdn};

/// The type whose FlowTypeName is `name`; false (and *type untouched) for none.
inline bool FlowTypeFromName(std::string_view name, FlowType* type) {
  for (const FlowType t : kFlowTypes) {
    if (name == FlowTypeName(t)) {
      *type = t;
      return true;
    }
  }
  return false;
}

/// The options of any estimator: the type, and the options of that type (the
/// other members keep their defaults and are not used). Implicit from each
/// options struct, so that MAF call sites keep passing MafOptions.
struct FlowOptions {
  FlowOptions() = default;
  FlowOptions(MafOptions options) : type(FlowType::kMaf), maf(std::move(options)) {}  // NOLINT
  FlowOptions(NsfOptions options) : type(FlowType::kNsf), nsf(std::move(options)) {}  // NOLINT
  FlowOptions(MdnOptions options) : type(FlowType::kMdn), mdn(std::move(options)) {}  // NOLINT
  FlowType type = FlowType::kMaf;
  MafOptions maf;  ///< type maf only
  NsfOptions nsf;  ///< type nsf only
  MdnOptions mdn;  ///< type mdn only

  int64_t features() const {
    return type == FlowType::kMaf   ? maf.features()
           : type == FlowType::kNsf ? nsf.features()
                                    : mdn.features();
  }
  int64_t context_features() const {
    return type == FlowType::kMaf   ? maf.context_features()
           : type == FlowType::kNsf ? nsf.context_features()
                                    : mdn.context_features();
  }
  bool bounded() const {
    return type == FlowType::kMaf   ? maf.bounded()
           : type == FlowType::kNsf ? nsf.bounded()
                                    : mdn.bounded();
  }
};

/// `type`'s default options for D = features, C = context_features, with the
/// flow seed and the box support [low, high] (both empty: unbounded).
inline FlowOptions DefaultFlowOptions(FlowType type, int64_t features, int64_t context_features,
                                      uint64_t seed, const std::vector<double>& low = {},
                                      const std::vector<double>& high = {}) {
  switch (type) {  // no default: a new type must add its case here (-Wswitch)
    case FlowType::kMaf:
      return MafOptions(features, context_features).seed(seed).support_low(low).support_high(high);
    case FlowType::kNsf:
      return NsfOptions(features, context_features).seed(seed).support_low(low).support_high(high);
    case FlowType::kMdn:
      return MdnOptions(features, context_features).seed(seed).support_low(low).support_high(high);
  }
  throw std::invalid_argument(std::string("DefaultFlowOptions: no options for flow type ") +
                              FlowTypeName(type));
}

}  // namespace ivpost::flows
