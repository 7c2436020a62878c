// q(theta | x) restricted to the prior's support (sbi
// inference/posteriors/direct_posterior.py, samplers/rejection/rejection.py).
// Multi-round APT can leak mass outside the prior box (sbi issues #287, #1334);
// samples are therefore drawn by rejection against the support, and log_prob is
// -inf outside it, optionally minus log of the accepted fraction (the leakage
// correction) so that it integrates to 1 over the box.
#pragma once

#include <functional>
#include <map>
#include <mutex>
#include <stdexcept>
#include <vector>

#include "ivpost/flows/conditional_flow.h"
#include "ivpost/inference/options.h"
#include "ivpost/inference/parameter_space.h"

namespace ivpost::inference {

/// Rejection sampling could not produce the requested samples within its limits.
class SamplingError : public std::runtime_error {
 public:
  using std::runtime_error::runtime_error;
};

class Posterior {
 public:
  Posterior(flows::Flow flow, BoxUniform prior, PosteriorSamplingOptions options = {});

  /// n samples [n, D] of q(. | context) inside the prior support. context [C]
  /// or [1, C]. Batches grow with the observed acceptance (sbi: min(10000,
  /// max(1.5 remaining / acceptance, 100))); warns once below
  /// options.warn_acceptance; throws SamplingError past max_proposals draws or
  /// max_seconds instead of hanging.
  at::Tensor Sample(int64_t n, const at::Tensor& context, at::Generator generator) const;

  /// Sample's draws, handed to `emit` as they are accepted instead of kept: the
  /// same rows in the same order for the same (n, context, generator), so that
  /// memory stays flat in n (one proposal batch, at most options.max_batch
  /// rows, at a time). Each call gets [k, D] with k >= 1; the k sum to n.
  void SampleEach(int64_t n, const at::Tensor& context, at::Generator generator,
                  const std::function<void(const at::Tensor&)>& emit) const;

  /// log q(theta | context) [N], -inf outside the support. With normalize, minus
  /// log(acceptance), the acceptance estimated from `normalizer_samples` flow
  /// draws and cached per context.
  at::Tensor LogProb(const at::Tensor& theta, const at::Tensor& context, bool normalize = false,
                     int64_t normalizer_samples = 10000) const;

  /// Fraction of flow draws for `context` that land in the support, from n draws
  /// (deterministic: its own generator seeded from the context values).
  double Acceptance(const at::Tensor& context, int64_t n = 10000) const;

  const flows::Flow& flow() const { return flow_; }
  const BoxUniform& prior() const { return prior_; }
  const PosteriorSamplingOptions& options() const { return options_; }

 private:
  flows::Flow flow_;
  BoxUniform prior_;
  PosteriorSamplingOptions options_;
  mutable std::mutex cache_mutex_;
  mutable std::map<std::vector<float>, double> acceptance_cache_;
};

}  // namespace ivpost::inference
