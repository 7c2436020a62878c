// Automatic Posterior Transformation (Greenberg et al. 2019), atomic SNPE-C,
// with sbi's training loop (sbi inference/trainers/npe/npe_c.py and npe_base.py).
//
// Round 0 (data from the prior): maximum likelihood, loss = -mean log q(theta | x).
// Later rounds: data came from proposals p~_k, and
//   q~(theta | x) = q(theta | x) p~(theta) / (p(theta) Z(x))
// is the density the data follows if q is the true posterior. With p~ uniform
// over a discrete atom set {theta_i0 = theta_i, theta_i1..theta_i(M-1)} drawn
// from the same minibatch (without replacement, excluding i), Z is a sum over
// atoms and
//   log q~_i = l_i0 - logsumexp_j l_ij,   l_ij = log q(theta_ij | x_i) - log p(theta_ij),
// where p is the prior. The loss -mean_i log q~_i is minimised by q = posterior
// under the prior whatever the proposals were, so all pooled rounds train
// together. Constant terms of log q (the z-score Jacobian) cancel in the softmax.
#pragma once

#include <c10/core/Device.h>

#include <functional>
#include <vector>

#include "ivpost/flows/conditional_flow.h"
#include "ivpost/inference/dataset.h"
#include "ivpost/inference/options.h"
#include "ivpost/inference/parameter_space.h"

// Named by pointer below; a declaration keeps the header self-contained (an
// installed header is compiled without the tree's precompiled header).
namespace torch::optim {
class Optimizer;
}  // namespace torch::optim

namespace ivpost::inference {

struct EpochRecord {
  int64_t epoch = 0;
  double train_loss = 0.0;
  double validation_loss = 0.0;
  double seconds = 0.0;
};

struct TrainResult {
  int64_t round = 0;
  bool atomic = false;  ///< atomic APT loss (round > 0) or plain NLL
  int64_t atoms = 0;    ///< M actually used
  int64_t train_rows = 0;
  int64_t validation_rows = 0;
  int64_t invalid_rows = 0;  ///< pooled rows excluded for non-finite x
  int64_t epochs = 0;
  int64_t best_epoch = 0;
  double best_validation_loss = 0.0;
  double seconds = 0.0;
  std::vector<EpochRecord> history;
};

/// Called after every epoch (progress, TensorBoard); must not modify the flow.
using EpochCallback = std::function<void(const EpochRecord&)>;

/// One minibatch's APT loss, exposed for tests and the benchmark.
/// theta [B, D], x [B, C]; `atom_index` [B, M] int64 with column 0 = 0..B-1;
/// `prior_row` [B] bool marks round-0 rows for the combined loss (may be undefined).
at::Tensor AtomicLoss(const flows::Flow& flow, const BoxUniform& prior, const at::Tensor& theta,
                      const at::Tensor& x, const at::Tensor& atom_index,
                      const at::Tensor& prior_row, bool combined_loss);

/// -mean log q(theta | x) over the batch.
at::Tensor MaximumLikelihoodLoss(const flows::Flow& flow, const at::Tensor& theta,
                                 const at::Tensor& x);

/// Atom indices [B, M]: row i is i followed by M-1 distinct other rows, drawn
/// uniformly without replacement (sbi: multinomial over (1 - I) / (B - 1)).
at::Tensor DrawAtoms(int64_t batch, int64_t atoms, at::Generator generator);

/// Draws every Linear layer's weights and biases from torch's default law,
/// U(-1/sqrt(fan_in), 1/sqrt(fan_in)), with `generator` instead of the global
/// torch RNG, so that initialisation is a pure function of the seed.
void InitializeFlowParameters(flows::MafImpl& flow, at::Generator generator);
/// NSF: the same law, then its own initial values where it has them (nflows'
/// near-zero last layer of each residual block, identity LU layers:
/// NsfImpl::ResetParameters(generator)).
void InitializeFlowParameters(flows::NsfImpl& flow, at::Generator generator);
/// MDN: the same law for the hidden layers and the means head, then sbi's
/// initial values for the logit and precision-factor heads (near-uniform
/// weights, factors near the identity), all from `generator`
/// (MdnImpl::ResetParameters(generator)).
void InitializeFlowParameters(flows::MdnImpl& flow, at::Generator generator);
/// One of the above, by the flow's type.
void InitializeFlowParameters(flows::ConditionalFlow& flow, at::Generator generator);

class AptTrainer {
 public:
  AptTrainer(flows::Flow flow, BoxUniform prior, TrainingOptions options,
             c10::Device device = c10::Device(c10::kCPU));

  /// Trains on the pooled valid rows for `round` (round 0: NLL; else atomic).
  /// Fits the z-score statistics on the first call (and every call with
  /// retrain_from_scratch). Deterministic given (seed, round).
  TrainResult Train(const Dataset& data, int64_t round, uint64_t seed,
                    const EpochCallback& on_epoch = nullptr);

  const flows::Flow& flow() const { return flow_; }
  /// Marks the standardisation as done (for a flow restored from a checkpoint).
  void set_standardized(bool v) { standardized_ = v; }
  bool standardized() const { return standardized_; }

 private:
  double RunEpoch(const at::Tensor& theta, const at::Tensor& x, const at::Tensor& prior_row,
                  const at::Tensor& rows, bool atomic, int64_t batch, int64_t atoms,
                  at::Generator gen, torch::optim::Optimizer* optimizer);

  flows::Flow flow_;
  BoxUniform prior_;
  TrainingOptions options_;
  c10::Device device_;
  bool standardized_ = false;
};

}  // namespace ivpost::inference
