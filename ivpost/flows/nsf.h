// Conditional neural spline flow (Durkan et al. 2019, "Neural Spline Flows",
// NeurIPS), laid out as sbi's build_nsf (sbi neural_nets/net_builders/flow.py)
// on nflows' parts (transforms/coupling.py PiecewiseRationalQuadraticCouplingTransform,
// transforms/lu.py LULinear, nn/nets/resnet.py ResidualNet):
//   [box logit] -> [z-score theta] -> transforms x [RQ-spline coupling layer,
//   LU linear layer (D >= 2)] -> standard normal base (ignores the context).
// Direction contract as MAF (maf.h): Forward maps data -> noise and returns
// log|det J|; Inverse maps noise -> data (one pass per layer: coupling layers
// invert in closed form).
//
// Coupling layer k (D >= 2): mask_k is nflows' alternating binary mask,
// even k: dimensions 0, 2, 4, ... are transformed, odd k: 1, 3, 5, ...; the
// others pass unchanged and, with the z-scored context, feed the conditioner,
// whose output gives each transformed dimension its 3K - 1 spline parameters
// (spline.h; widths and heights divided by sqrt(hidden) as nflows does).
// Conditioner = nflows ResidualNet: h = W_in [y_identity, c] + b, then
// `blocks` x { t = W2 relu(W1 relu(h) + b1) + b2; h += t * sigmoid(W_c c + b_c) }
// (the context gates each block through a GLU), then W_out h + b_out; the
// second linear layer of every block starts at U(-1e-3, 1e-3), so that each
// block starts near the identity.
// LU layer (nflows LULinear): z = L U y + bias, L unit lower triangular,
// U upper triangular with diagonal softplus(u) + 1e-3, log|det| = sum log U_ii;
// starts at the identity (L = U = I, bias 0), learned with the rest.
// D = 1 (sbi's special case): no dimension is left to condition on, so each
// layer transforms theta with spline parameters from the context alone
// (sbi ContextSplineMap: Linear(C, H), ReLU, context_layers x [Linear(H, H),
// ReLU], Linear(H, 3K - 1)), and there is no LU layer; the flow is then a
// composition of context-dependent monotone splines, a full 1-D density.
// Z-scoring as MAF (kThetaMinStd, kContextMinStd from maf.h), box support by
// the same functions (box_support.h).
#pragma once

#include <ATen/core/Generator.h>
#include <torch/nn/cloneable.h>
#include <torch/nn/modules/linear.h>
#include <torch/nn/pimpl.h>

#include <utility>
#include <vector>

#include "ivpost/flows/nsf_options.h"

namespace ivpost::flows {

/// The spline conditioner of one coupling layer: nflows ResidualNet on
/// [identity dimensions, context], or sbi's ContextSplineMap on the context
/// alone when no dimension is an identity one (D = 1).
class SplineConditionerImpl : public torch::nn::Cloneable<SplineConditionerImpl> {
 public:
  SplineConditionerImpl(NsfOptions options, int64_t in_features, int64_t out_features);
  void reset() override;
  /// Spline parameters [N, out] from identity dimensions [N, in] (ignored when
  /// in = 0) and the z-scored context [N, C].
  at::Tensor Forward(const at::Tensor& identity, const at::Tensor& context) const;
  /// Re-draws every weight (torch default init, global torch RNG), then the
  /// nflows near-zero init of each block's last layer.
  void ResetParameters();
  /// As ResetParameters, every draw from `generator` (a pure function of its seed).
  void ResetParameters(at::Generator generator);

 private:
  NsfOptions options_;
  int64_t in_features_ = 0, out_features_ = 0;
  torch::nn::Linear input_layer_{nullptr};
  std::vector<torch::nn::Linear> first_layers_, second_layers_, gate_layers_;  // residual blocks
  std::vector<torch::nn::Linear> hidden_layers_;                               // context-only
  torch::nn::Linear output_layer_{nullptr};
};
TORCH_MODULE(SplineConditioner);

class NsfImpl : public torch::nn::Cloneable<NsfImpl> {
 public:
  explicit NsfImpl(NsfOptions options);
  void reset() override;

  /// Sets the z-score statistics from data (per-dimension mean and unbiased
  /// std, floored), as MafImpl::FitStandardization. theta [N, D], context [N, C], N >= 1.
  void FitStandardization(const at::Tensor& theta, const at::Tensor& context);

  /// Re-draws all conditioner weights (global torch RNG) and sets the LU layers
  /// back to the identity; keeps the masks and the z-score statistics.
  void ResetParameters();
  /// As ResetParameters, with every Linear layer drawn from torch's default law
  /// U(-1/sqrt(fan_in), 1/sqrt(fan_in)) and the near-zero block layers from
  /// `generator` instead of the global torch RNG (inference::InitializeFlowParameters).
  void ResetParameters(at::Generator generator);

  /// log q(theta | context) [N] (nats). theta [N, D]; context [N, C] or [1, C] / [C].
  at::Tensor LogProb(const at::Tensor& theta, const at::Tensor& context) const;

  /// log q(theta[theta_index[n]] | context[context_index[n]]) for n < N, the
  /// shape of the atomic APT loss. theta [Nt, D], context [Nc, C], indices int64 [N].
  /// Gathers the rows and runs LogProb (no per-context caching yet).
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

  const NsfOptions& options() const { return options_; }
  const at::Tensor& theta_mean() const { return theta_mean_; }
  const at::Tensor& theta_std() const { return theta_std_; }
  const at::Tensor& context_mean() const { return context_mean_; }
  const at::Tensor& context_std() const { return context_std_; }
  /// Box support: low and high [D] (float32); undefined for an unbounded flow.
  const at::Tensor& support_low() const { return support_low_; }
  const at::Tensor& support_high() const { return support_high_; }
  /// The dimensions coupling layer k transforms (int64, ascending).
  const at::Tensor& transform_features(int64_t k) const { return transform_features_[k]; }
  const SplineConditioner& conditioner(int64_t k) const { return conditioners_[k]; }

 private:
  // Each LU layer back to the identity (zero off-diagonals and bias, a unit
  // diagonal of U), as sbi builds them (LULinear with identity_init).
  void ResetLuLayers();
  at::Tensor CheckTheta(const at::Tensor& theta, const char* what) const;
  at::Tensor CheckContext(const at::Tensor& context, int64_t rows, const char* what) const;
  std::pair<at::Tensor, at::Tensor> ToUnbounded(const at::Tensor& theta) const;
  // One coupling layer on standardised rows y [N, D] with the z-scored context [N, C].
  std::pair<at::Tensor, at::Tensor> Coupling(int64_t k, const at::Tensor& y,
                                             const at::Tensor& context, bool inverse) const;
  // L and U of LU layer k.
  std::pair<at::Tensor, at::Tensor> LowerUpper(int64_t k) const;
  at::Tensor LuLogDet(int64_t k) const;
  bool HasLu() const { return options_.lu_linear() && options_.features() > 1; }

  NsfOptions options_;
  std::vector<SplineConditioner> conditioners_;
  std::vector<at::Tensor> identity_features_, transform_features_;
  // LU layer k: strictly lower / strictly upper parts (full [D, D] storage,
  // the other entries unused), unconstrained diagonal [D], bias [D].
  std::vector<at::Tensor> lu_lower_, lu_upper_, lu_diag_, lu_bias_;
  at::Tensor theta_mean_, theta_std_, context_mean_, context_std_;
  at::Tensor support_low_, support_high_;  // box support only
};
TORCH_MODULE(Nsf);

}  // namespace ivpost::flows
