// Conditional Masked Autoregressive Flow, nflows/sbi flavour
// (sbi neural_nets/net_builders/flow.py::build_maf, nflows transforms/autoregressive.py):
//   [z-score theta] -> transforms x [conditional MADE affine, fixed random permutation]
//   -> standard normal base (ignores the context).
// Direction contract as in nflows: Forward maps data -> noise and returns
// log|det J|; Inverse maps noise -> data and takes D MADE passes per transform.
// Affine step (data -> noise): z_i = s_i theta_i + t_i, s_i = softplus(a_i) + 1e-3.
// log q(theta | c) = log N(z; 0, I) + sum_layers sum_i log s_i - sum_i log sigma_i.
// The context is z-scored ((c - mu_c) / sigma_c) before it reaches any MADE.
// With box support (MafOptions::support_low/high) a fixed elementwise logit
// comes first: u = (theta - low) / (high - low), theta' = log u - log(1 - u),
// and log q gains sum_i -log(high_i - low_i) - log u_i - log(1 - u_i); the
// z-scoring, the MADEs and the statistics then act on theta'. Outside the box
// log q = -inf; samples always lie inside.
#pragma once

#include <ATen/core/Generator.h>
#include <torch/nn/cloneable.h>
#include <torch/nn/modules/container/modulelist.h>
#include <torch/nn/pimpl.h>

#include <utility>

#include "ivpost/flows/box_support.h"  // kSupportEpsilon
#include "ivpost/flows/made.h"
#include "ivpost/flows/maf_options.h"

namespace ivpost::flows {

/// sbi's z-score floors (§1.5): theta std >= 1e-14, context std >= 1e-7.
constexpr double kThetaMinStd = 1e-14;
constexpr double kContextMinStd = 1e-7;
/// nflows MaskedAffineAutoregressiveTransform: scale = softplus(a) + 1e-3.
constexpr double kScaleEpsilon = 1e-3;

class MafImpl : public torch::nn::Cloneable<MafImpl> {
 public:
  explicit MafImpl(MafOptions options);
  void reset() override;

  /// Sets the z-score statistics from data (per-dimension mean and unbiased
  /// std, floored), as sbi does once from the first round's training split.
  /// theta [N, D], context [N, C], N >= 1 (N = 1 gives std 1).
  void FitStandardization(const at::Tensor& theta, const at::Tensor& context);

  /// Re-draws all MADE weights (torch default init, global torch RNG); keeps
  /// the permutations and the z-score statistics.
  void ResetParameters();

  /// log q(theta | context) [N]. theta [N, D]; context [N, C] or [1, C] / [C]
  /// (one context for all rows).
  at::Tensor LogProb(const at::Tensor& theta, const at::Tensor& context) const;

  /// log q(theta[theta_index[n]] | context[context_index[n]]) for n < N, the
  /// shape of the atomic APT loss: each distinct theta and context is
  /// standardised, and each context term computed, once; rows are gathered.
  /// theta [Nt, D], context [Nc, C], indices int64 [N].
  at::Tensor LogProbPairs(const at::Tensor& theta, const at::Tensor& context,
                          const at::Tensor& theta_index, const at::Tensor& context_index) const;

  /// n draws from q(. | context), context [C] or [1, C]; no gradient.
  at::Tensor Sample(int64_t n, const at::Tensor& context, at::Generator generator) const;

  /// Data -> noise: {z [N, D], log|det dz/dtheta| [N]}, context [N, C] or [1, C]
  /// (with box support the logit's Jacobian is included; -inf outside the box).
  std::pair<at::Tensor, at::Tensor> Forward(const at::Tensor& theta,
                                            const at::Tensor& context) const;

  /// Noise -> data, context [N, C] or [1, C]; no gradient.
  at::Tensor Inverse(const at::Tensor& z, const at::Tensor& context) const;

  const MafOptions& options() const { return options_; }
  const at::Tensor& theta_mean() const { return theta_mean_; }
  const at::Tensor& theta_std() const { return theta_std_; }
  const at::Tensor& context_mean() const { return context_mean_; }
  const at::Tensor& context_std() const { return context_std_; }
  /// Box support: low and high [D] (float32); undefined for an unbounded flow.
  const at::Tensor& support_low() const { return support_low_; }
  const at::Tensor& support_high() const { return support_high_; }
  /// The fixed permutation after transform k (column j of the output is column perm[j] of the
  /// input).
  const at::Tensor& permutation(int64_t k) const { return permutations_[k]; }
  const Made& made(int64_t k) const { return mades_[k]; }

 private:
  at::Tensor CheckTheta(const at::Tensor& theta, const char* what) const;
  at::Tensor CheckContext(const at::Tensor& context, const char* what) const;
  // theta -> {theta', log|d theta' / d theta| [N]} through the box logit;
  // unbounded: {theta, undefined}.
  std::pair<at::Tensor, at::Tensor> ToUnbounded(const at::Tensor& theta) const;
  // Forward over already-standardised theta rows. context_terms[k] [Nc, H];
  // context_index [N] picks each row's context (undefined: Nc == N row by row,
  // or Nc == 1 for all rows). Takes the fused CPU pass (fused_flow.h) when it
  // applies (float32 CPU, no batch norm), the plain autograd ops otherwise.
  std::pair<at::Tensor, at::Tensor> ForwardStandardized(at::Tensor y,
                                                        std::vector<at::Tensor> context_terms,
                                                        const at::Tensor& context_index) const;
  // True when the fused pass may run on these inputs.
  bool UseFused(const at::Tensor& y, const std::vector<at::Tensor>& context_terms,
                std::vector<MadeTensors>* tensors) const;
  std::vector<at::Tensor> ContextTerms(const at::Tensor& standardized_context) const;
  at::Tensor StandardizeContext(const at::Tensor& context) const;

  MafOptions options_;
  std::vector<Made> mades_;
  std::vector<at::Tensor> permutations_;
  std::vector<at::Tensor> inverse_permutations_;
  at::Tensor theta_mean_, theta_std_, context_mean_, context_std_;
  at::Tensor support_low_, support_high_;  // box support only
};
TORCH_MODULE(Maf);

/// Throws std::invalid_argument unless `t` is 2-D [rows, cols] (rows < 0: any),
/// naming `what`, the expected and the actual shape.
void CheckShape2d(const at::Tensor& t, int64_t rows, int64_t cols, const char* what);

}  // namespace ivpost::flows
