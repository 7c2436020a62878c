// Conditional MADE (Germain et al. 2015) in nflows' feed-forward form, as sbi's
// build_maf configures it (nflows transforms/made.py; sbi
// neural_nets/net_builders/flow.py::build_maf):
//   h0 = tanh((W0 . M0) theta + b0 + tanh(Wc c + bc))      context enters once
//   hk = tanh((Wk . Mk) h(k-1) + bk),  k = 1..blocks
//   [a, t] = (Wf . Mf) h + bf                               a: unconstrained scale, t: shift
// Input degrees are 1..D, hidden degrees (k mod max(1, D-1)) + min(1, D-1),
// hidden masks deg_out >= deg_in, output masks deg_out > deg_in, so output i
// depends only on theta_1..theta_(i-1). The output layer stores all scales
// first, then all shifts (nflows interleaves them; the function is the same).
#pragma once

#include <torch/nn/cloneable.h>
#include <torch/nn/modules/batchnorm.h>
#include <torch/nn/modules/linear.h>
#include <torch/nn/pimpl.h>

#include <utility>
#include <vector>

#include "ivpost/flows/fused_flow.h"
#include "ivpost/flows/maf_options.h"

namespace ivpost::flows {

/// One conditional MADE with an affine autoregressive output.
class MadeImpl : public torch::nn::Cloneable<MadeImpl> {
 public:
  explicit MadeImpl(MafOptions options);
  void reset() override;

  /// The context term tanh(Wc c + bc) [N, H] of this MADE, computed once per
  /// distinct context and gathered to the rows that use it.
  at::Tensor ContextTerm(const at::Tensor& context) const;

  /// Unconstrained scale a [N, D] and shift t [N, D] for inputs theta [N, D]
  /// and a precomputed context term [N, H] (see ContextTerm).
  std::pair<at::Tensor, at::Tensor> ScaleShift(const at::Tensor& theta,
                                               const at::Tensor& context_term) const;

  /// Re-draws every weight with torch's default initialisation (retrain_from_scratch).
  void ResetParameters();

  /// The masks, for tests: hidden-layer masks then the output mask, each [out, in].
  std::vector<at::Tensor> Masks() const;

  /// Weights, biases and masks (the module's own tensors, not copies), for the
  /// fused flow pass (fused_flow.h).
  MadeTensors Tensors() const;

  const MafOptions& options() const { return options_; }

 private:
  MafOptions options_;
  torch::nn::Linear input_layer_{nullptr};
  torch::nn::Linear context_layer_{nullptr};
  std::vector<torch::nn::Linear> hidden_layers_;
  // BatchNorm updates its running statistics in forward (a cache, hence mutable).
  mutable std::vector<torch::nn::BatchNorm1d> batch_norms_;
  torch::nn::Linear output_layer_{nullptr};
  at::Tensor input_mask_;
  std::vector<at::Tensor> hidden_masks_;
  at::Tensor output_mask_;
};
TORCH_MODULE(Made);

}  // namespace ivpost::flows
