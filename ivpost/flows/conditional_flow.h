// The conditional density estimator the inference layer trains and samples,
// whichever flow it is: MAF (maf.h), NSF (nsf.h) or MDN (mdn.h: a mixture
// rather than a flow, with the same interface except Forward / Inverse, which
// it refuses with std::logic_error). The modules keep their own classes,
// options and code paths (MAF's fused CPU pass stays inside MafImpl); this
// header only names what they share, so that AptTrainer, Posterior,
// SequentialInference, checkpoints and certificates hold one handle and never
// branch on the type except where the file layout or the initialisation
// differs. The interface is not a torch Module (MafImpl, NsfImpl and MdnImpl
// already derive from one each); `module()` gives the underlying Module for
// parameters, train/eval and serialisation.
#pragma once

#include <ATen/core/Generator.h>
#include <ATen/core/Tensor.h>
#include <torch/nn/module.h>

#include <cstdint>
#include <memory>
#include <string>
#include <utility>

#include "ivpost/flows/flow_options.h"
#include "ivpost/flows/maf.h"
#include "ivpost/flows/mdn.h"
#include "ivpost/flows/nsf.h"

namespace ivpost::flows {

class Flow;

/// What every estimator offers; the semantics (shapes, units, the box support)
/// are MafImpl's, documented in maf.h, and NsfImpl's and MdnImpl's are the same.
class ConditionalFlow {
 public:
  virtual ~ConditionalFlow() = default;

  virtual FlowType type() const = 0;
  /// This flow's options, its type included.
  virtual FlowOptions flow_options() const = 0;
  int64_t features() const { return flow_options().features(); }
  int64_t context_features() const { return flow_options().context_features(); }
  bool bounded() const { return flow_options().bounded(); }

  /// z-score statistics from theta [N, D] and context [N, C].
  virtual void FitStandardization(const at::Tensor& theta, const at::Tensor& context) = 0;
  /// Re-draws the weights from the global torch RNG (see each flow).
  virtual void ResetParameters() = 0;
  /// log q(theta | context) [N] (nats).
  virtual at::Tensor LogProb(const at::Tensor& theta, const at::Tensor& context) const = 0;
  /// log q(theta[theta_index[n]] | context[context_index[n]]) [N], the atomic loss's shape.
  virtual at::Tensor LogProbPairs(const at::Tensor& theta, const at::Tensor& context,
                                  const at::Tensor& theta_index,
                                  const at::Tensor& context_index) const = 0;
  /// n draws [n, D] from q(. | context); no gradient.
  virtual at::Tensor Sample(int64_t n, const at::Tensor& context,
                            at::Generator generator) const = 0;
  /// Data -> noise: {z [N, D], log|det dz/dtheta| [N]}. MDN: throws
  /// std::logic_error (a mixture is not a bijection).
  virtual std::pair<at::Tensor, at::Tensor> Forward(const at::Tensor& theta,
                                                    const at::Tensor& context) const = 0;
  /// Noise -> data; no gradient. MDN: throws std::logic_error.
  virtual at::Tensor Inverse(const at::Tensor& z, const at::Tensor& context) const = 0;
  /// Box support bounds [D] (float32); undefined for an unbounded flow.
  virtual const at::Tensor& support_low() const = 0;
  virtual const at::Tensor& support_high() const = 0;

  /// The torch Module behind the flow: parameters, buffers, train/eval, save/load, to(device).
  virtual torch::nn::Module& module() = 0;
  virtual const torch::nn::Module& module() const = 0;
  /// A deep copy (weights and buffers), independent of this one.
  virtual Flow Clone() const = 0;

  // Module conveniences, so that a handle reads as a module holder does.
  std::vector<at::Tensor> parameters() const { return module().parameters(); }
  torch::OrderedDict<std::string, at::Tensor> named_parameters() const {
    return module().named_parameters();
  }
  std::vector<at::Tensor> buffers() const { return module().buffers(); }
  torch::OrderedDict<std::string, at::Tensor> named_buffers() const {
    return module().named_buffers();
  }
  void train(bool on = true) { module().train(on); }
  void eval() { module().eval(); }
  bool is_training() const { return module().is_training(); }
  void save(torch::serialize::OutputArchive& archive) const { module().save(archive); }
  void load(torch::serialize::InputArchive& archive) { module().load(archive); }
  void to(c10::Device device) { module().to(device); }
};

/// A shared handle to a ConditionalFlow, as a TORCH_MODULE holder is to its
/// Impl: copies share the flow. Implicit from Maf, Nsf and Mdn (sharing their Impl),
/// so that code written for a Maf passes it unchanged.
class Flow {
 public:
  Flow() = default;
  Flow(std::nullptr_t) {}  // NOLINT: as a module holder
  Flow(Maf flow);          // NOLINT: the same MafImpl, shared
  Flow(Nsf flow);          // NOLINT: the same NsfImpl, shared
  Flow(Mdn flow);          // NOLINT: the same MdnImpl, shared
  explicit Flow(std::shared_ptr<ConditionalFlow> impl) : impl_(std::move(impl)) {}

  ConditionalFlow* operator->() const { return impl_.get(); }
  ConditionalFlow& operator*() const { return *impl_; }
  explicit operator bool() const { return impl_ != nullptr; }
  const std::shared_ptr<ConditionalFlow>& ptr() const { return impl_; }

  /// The MAF behind a maf handle (a holder sharing it), null for any other type
  /// or an empty handle: for what only MAF has (export-cert's TorchScript).
  Maf maf() const;
  /// The NSF behind an nsf handle, null otherwise.
  Nsf nsf() const;
  /// The MDN behind an mdn handle, null otherwise.
  Mdn mdn() const;

 private:
  std::shared_ptr<ConditionalFlow> impl_;
};

/// A new flow of `options.type` with `options` (torch's default initialisation;
/// InitializeFlowParameters in inference/apt_trainer.h makes it seeded).
Flow MakeFlow(const FlowOptions& options);

}  // namespace ivpost::flows
