// Conditional mixture density network (Bishop 1994, "Mixture Density
// Networks", NCRG/94/004), laid out as sbi's build_mdn
// (sbi neural_nets/net_builders/mdn.py) on pyknos' MultivariateGaussianMDN
// (pyknos mdn/mdn.py; sbi neural_nets/estimators/mixture_density_estimator.py):
//   [box logit] -> [z-score theta] -> y;  q(y | c) = sum_k w_k(c) N(y; mu_k(c), Sigma_k(c)),
// the mixture's parameters from the z-scored context c through
//   h = relu(W2 relu(W1 c + b1) + b2)                      (width `hidden`, both layers)
//   logits = W_l h + b_l [K], means = W_m h + b_m [K, D],
//   A_k = upper triangular, diagonal softplus(W_d h + b_d) + kMdnMinDiagonal [K, D],
//         strictly upper part W_u h + b_u [K, D (D - 1) / 2] (row-major, D >= 2 only),
// with w = softmax(logits) and the precision Sigma_k^-1 = A_k^T A_k (A_k is the
// upper Cholesky-type factor of the precision, pyknos' "precision factor"), so
//   log N(y; mu_k, Sigma_k) = -D/2 log(2 pi) + sum_i log A_k,ii - |A_k (y - mu_k)|^2 / 2.
// log q(theta | c) = logsumexp_k [log w_k + log N_k] - sum_i log sigma_i + box log-det,
// the last two terms as in MAF (maf.h), with the same z-score floors
// (kThetaMinStd, kContextMinStd) and box support functions (box_support.h).
// Sampling draws the component k ~ w, then y = mu_k + A_k^-1 e, e ~ N(0, I)
// (cov = A^-1 A^-T = Sigma_k), then undoes the z-score and the logit.
//
// Not a bijection: there is no noise variable that theta maps to one to one,
// so an MDN has no Forward / Inverse (the ConditionalFlow adapter throws
// std::logic_error for them); everything ivpost does with an estimator goes
// through LogProb, LogProbPairs and Sample.
#pragma once

#include <ATen/core/Generator.h>
#include <torch/nn/cloneable.h>
#include <torch/nn/modules/linear.h>
#include <torch/nn/pimpl.h>

#include <utility>

#include "ivpost/flows/mdn_options.h"

namespace ivpost::flows {

/// Smallest diagonal entry of each precision factor A_k (standardised units),
/// as pyknos' MultivariateGaussianMDN (softplus + epsilon, epsilon 1e-2 in
/// pyknos mdn/mdn.py before it moved the epsilon onto the precision). It caps
/// each component's conditional standard deviation at 1 / kMdnMinDiagonal =
/// 100 standardised units and keeps A_k well conditioned for the triangular
/// solve of Sample; being on the factor, it is in the log-det exactly.
constexpr double kMdnMinDiagonal = 1e-2;
/// sbi's custom initialisation (MultivariateGaussianMDN._initialize, epsilon
/// 1e-4): the logit and precision-factor heads start at N(0, 1e-4^2) weights,
/// so that the weights start near uniform and every A_k near the identity.
constexpr double kMdnInitStd = 1e-4;

/// One mixture per row, in the standardised (z-scored, and with box support
/// logit) coordinates y: log weights [N, K] (normalised: logsumexp = 0),
/// means [N, K, D], precision factors A [N, K, D, D] (upper triangular,
/// positive diagonal) and sum_i log A_ii [N, K].
struct MdnMixture {
  at::Tensor log_weights, means, factors, log_diagonal;
};

class MdnImpl : public torch::nn::Cloneable<MdnImpl> {
 public:
  explicit MdnImpl(MdnOptions options);
  void reset() override;

  /// Sets the z-score statistics from data (per-dimension mean and unbiased
  /// std, floored), as MafImpl::FitStandardization. theta [N, D], context [N, C], N >= 1.
  void FitStandardization(const at::Tensor& theta, const at::Tensor& context);

  /// Re-draws the weights from the global torch RNG: torch's default law for
  /// the hidden layers and the means head, sbi's initialisation for the logit
  /// and precision-factor heads (near-uniform weights, A_k near the identity).
  /// Keeps the z-score statistics.
  void ResetParameters();
  /// As ResetParameters, every draw from `generator` (a pure function of its
  /// seed; inference::InitializeFlowParameters).
  void ResetParameters(at::Generator generator);

  /// log q(theta | context) [N] (nats). theta [N, D]; context [N, C] or [1, C] / [C]
  /// (one context for all rows: its mixture is computed once).
  at::Tensor LogProb(const at::Tensor& theta, const at::Tensor& context) const;

  /// log q(theta[theta_index[n]] | context[context_index[n]]) for n < N, the
  /// shape of the atomic APT loss: each distinct theta is standardised, and each
  /// context's mixture computed, once; rows are gathered.
  /// theta [Nt, D], context [Nc, C], indices int64 [N].
  at::Tensor LogProbPairs(const at::Tensor& theta, const at::Tensor& context,
                          const at::Tensor& theta_index, const at::Tensor& context_index) const;

  /// n draws [n, D] from q(. | context), context [C] or [1, C]; no gradient.
  /// From `generator`: first the n components, then the n x D normal draws.
  at::Tensor Sample(int64_t n, const at::Tensor& context, at::Generator generator) const;

  /// The mixture at each row of `context` ([N, C] or [C]; raw, not z-scored),
  /// in standardised coordinates (MdnMixture).
  MdnMixture Mixture(const at::Tensor& context) const;

  const MdnOptions& options() const { return options_; }
  const at::Tensor& theta_mean() const { return theta_mean_; }
  const at::Tensor& theta_std() const { return theta_std_; }
  const at::Tensor& context_mean() const { return context_mean_; }
  const at::Tensor& context_std() const { return context_std_; }
  /// Box support: low and high [D] (float32); undefined for an unbounded flow.
  const at::Tensor& support_low() const { return support_low_; }
  const at::Tensor& support_high() const { return support_high_; }

 private:
  // sbi's initial values of the logit and precision-factor heads; `generator`
  // undefined: the global torch RNG.
  void InitializeHeads(const at::Generator& generator);
  at::Tensor CheckTheta(const at::Tensor& theta, const char* what) const;
  at::Tensor CheckContext(const at::Tensor& context, const char* what) const;
  // theta [N, D] -> {y [N, D], log|dy / dtheta| [N]}: box logit and z-score.
  std::pair<at::Tensor, at::Tensor> Standardize(const at::Tensor& theta) const;
  // The mixture of already z-scored context rows [N, C].
  MdnMixture MixtureStandardized(const at::Tensor& context) const;

  MdnOptions options_;
  torch::nn::Linear hidden_first_{nullptr}, hidden_second_{nullptr};
  torch::nn::Linear logits_layer_{nullptr}, means_layer_{nullptr}, diagonal_layer_{nullptr},
      upper_layer_{nullptr};  // upper: D >= 2 only
  // Flat positions in a row-major [D, D] of the diagonal then the strictly
  // upper entries (numpy triu_indices(D, 1) order, as pyknos fills them).
  at::Tensor factor_index_;
  at::Tensor theta_mean_, theta_std_, context_mean_, context_std_;
  at::Tensor support_low_, support_high_;  // box support only
};
TORCH_MODULE(Mdn);

}  // namespace ivpost::flows
