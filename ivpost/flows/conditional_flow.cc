#include "ivpost/flows/conditional_flow.h"

#include <stdexcept>
#include <string>
#include <type_traits>

namespace ivpost::flows {
namespace {

template <typename Holder>
struct FlowTraits;
template <>
struct FlowTraits<Maf> {
  using Impl = MafImpl;
  static constexpr FlowType kType = FlowType::kMaf;
};
template <>
struct FlowTraits<Nsf> {
  using Impl = NsfImpl;
  static constexpr FlowType kType = FlowType::kNsf;
};
template <>
struct FlowTraits<Mdn> {
  using Impl = MdnImpl;
  static constexpr FlowType kType = FlowType::kMdn;
};

// An MDN is a mixture, not a change of variables: no noise variable
// corresponds to theta one to one, so Forward and Inverse have no meaning for
// it. Refused loudly rather than answered with something that looks like a
// flow's (ivpost calls neither through the handle; mdn.h).
[[noreturn]] void NotABijection(const char* what) {
  throw std::logic_error(std::string("MDN: ") + what +
                         " has no meaning for a mixture density network (it is not a "
                         "bijection); use LogProb and Sample");
}

// Forwards every call to the module holder's Impl: MafImpl and NsfImpl keep
// their own classes and code paths, unchanged (no virtual call inside them).
template <typename Holder>
class FlowAdapter final : public ConditionalFlow {
 public:
  explicit FlowAdapter(Holder flow) : flow_(std::move(flow)) {}

  FlowType type() const override { return FlowTraits<Holder>::kType; }
  FlowOptions flow_options() const override { return FlowOptions(flow_->options()); }
  void FitStandardization(const at::Tensor& theta, const at::Tensor& context) override {
    flow_->FitStandardization(theta, context);
  }
  void ResetParameters() override { flow_->ResetParameters(); }
  at::Tensor LogProb(const at::Tensor& theta, const at::Tensor& context) const override {
    return flow_->LogProb(theta, context);
  }
  at::Tensor LogProbPairs(const at::Tensor& theta, const at::Tensor& context,
                          const at::Tensor& theta_index,
                          const at::Tensor& context_index) const override {
    return flow_->LogProbPairs(theta, context, theta_index, context_index);
  }
  at::Tensor Sample(int64_t n, const at::Tensor& context, at::Generator generator) const override {
    return flow_->Sample(n, context, std::move(generator));
  }
  std::pair<at::Tensor, at::Tensor> Forward(const at::Tensor& theta,
                                            const at::Tensor& context) const override {
    if constexpr (std::is_same_v<Holder, Mdn>) {
      NotABijection("Forward (data -> noise)");
    } else {
      return flow_->Forward(theta, context);
    }
  }
  at::Tensor Inverse(const at::Tensor& z, const at::Tensor& context) const override {
    if constexpr (std::is_same_v<Holder, Mdn>) {
      NotABijection("Inverse (noise -> data)");
    } else {
      return flow_->Inverse(z, context);
    }
  }
  const at::Tensor& support_low() const override { return flow_->support_low(); }
  const at::Tensor& support_high() const override { return flow_->support_high(); }
  torch::nn::Module& module() override { return *flow_; }
  const torch::nn::Module& module() const override { return *flow_; }
  Flow Clone() const override {
    auto copy = std::dynamic_pointer_cast<typename FlowTraits<Holder>::Impl>(flow_->clone());
    return Flow(Holder(std::move(copy)));
  }

  const Holder& holder() const { return flow_; }

 private:
  Holder flow_;
};

}  // namespace

Flow::Flow(Maf flow)
    : impl_(flow ? std::make_shared<FlowAdapter<Maf>>(std::move(flow)) : nullptr) {}

Flow::Flow(Nsf flow)
    : impl_(flow ? std::make_shared<FlowAdapter<Nsf>>(std::move(flow)) : nullptr) {}

Flow::Flow(Mdn flow)
    : impl_(flow ? std::make_shared<FlowAdapter<Mdn>>(std::move(flow)) : nullptr) {}

Maf Flow::maf() const {
  const auto* adapter = dynamic_cast<const FlowAdapter<Maf>*>(impl_.get());
  return adapter != nullptr ? adapter->holder() : Maf(nullptr);
}

Nsf Flow::nsf() const {
  const auto* adapter = dynamic_cast<const FlowAdapter<Nsf>*>(impl_.get());
  return adapter != nullptr ? adapter->holder() : Nsf(nullptr);
}

Mdn Flow::mdn() const {
  const auto* adapter = dynamic_cast<const FlowAdapter<Mdn>*>(impl_.get());
  return adapter != nullptr ? adapter->holder() : Mdn(nullptr);
}

Flow MakeFlow(const FlowOptions& options) {
  switch (options.type) {
    case FlowType::kMaf:
      return Flow(Maf(options.maf));
    case FlowType::kNsf:
      return Flow(Nsf(options.nsf));
    case FlowType::kMdn:
      return Flow(Mdn(options.mdn));
  }
  throw std::logic_error("MakeFlow: unknown flow type");
}

}  // namespace ivpost::flows
