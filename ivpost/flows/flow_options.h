// The estimator's type and options, apart from the modules (conditional_flow.h),
// so that the spec layer names them without LibTorch's module headers.
#pragma once

#include <cstdint>
#include <utility>

#include "ivpost/flows/maf_options.h"
#include "ivpost/flows/nsf_options.h"

namespace ivpost::flows {

/// Which estimator: the spec's inference.flow.type, a certificate's flow.type.
enum class FlowType { kMaf, kNsf };

/// "maf" or "nsf": the spelling of the spec and the certificate metadata.
inline const char* FlowTypeName(FlowType type) { return type == FlowType::kMaf ? "maf" : "nsf"; }

/// The options of either flow: the type, and the options of that type (the
/// other member keeps its defaults and is not used). Implicit from either
/// options struct, so that MAF call sites keep passing MafOptions.
struct FlowOptions {
  FlowOptions() = default;
  FlowOptions(MafOptions options) : type(FlowType::kMaf), maf(std::move(options)) {}  // NOLINT
  FlowOptions(NsfOptions options) : type(FlowType::kNsf), nsf(std::move(options)) {}  // NOLINT
  FlowType type = FlowType::kMaf;
  MafOptions maf;  ///< type maf only
  NsfOptions nsf;  ///< type nsf only

  int64_t features() const { return type == FlowType::kMaf ? maf.features() : nsf.features(); }
  int64_t context_features() const {
    return type == FlowType::kMaf ? maf.context_features() : nsf.context_features();
  }
  bool bounded() const { return type == FlowType::kMaf ? maf.bounded() : nsf.bounded(); }
};

}  // namespace ivpost::flows
