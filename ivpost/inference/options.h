// Plain option structs for the inference module. Defaults follow sbi's NPE_C
// (sbi inference/trainers/npe/npe_c.py NPE_C.train, inference/posteriors/
// direct_posterior.py); the spec parser (experiment/spec.h)
// fills them from YAML and validates them once.
#pragma once

#include <cstdint>
#include <limits>
#include <string>
#include <vector>

namespace ivpost::inference {

/// APT / SNPE-C training of the flow on the pooled dataset (one call per round).
struct TrainingOptions {
  int64_t batch_size = 200;       ///< sbi >= 0.23 default (50 before, §1.4)
  double learning_rate = 5.0e-4;  ///< Adam, other settings torch defaults
  double validation_fraction = 0.1;
  int64_t patience = 20;  ///< epochs without improvement before stopping
  int64_t max_epochs = std::numeric_limits<int32_t>::max();  ///< sbi: 2**31 - 1
  double clip_norm = 5.0;      ///< total grad-norm clip; <= 0 disables
  int64_t atoms = 10;          ///< M, clamped to [2, batch] with a warning
  bool combined_loss = false;  ///< add plain NLL on prior-round rows (sbi use_combined_loss)
  bool discard_prior_samples = false;  ///< drop round-0 rows from rounds >= 1
  bool retrain_from_scratch = false;   ///< rebuild the flow every round instead of warm start
};

/// How r* (the context the next proposal conditions on) is chosen from the data.
struct ConditionRule {
  enum class Kind { kMaxReward, kQuantile, kFixed };
  Kind kind = Kind::kMaxReward;
  double quantile = 0.9;      ///< for kQuantile, in (0, 1]
  std::vector<double> value;  ///< for kFixed, one entry per context column
};

/// Rejection sampling of q(theta | x) restricted to the prior's support (§1.6).
struct PosteriorSamplingOptions {
  int64_t max_batch = 10000;          ///< sbi's batch cap
  double warn_acceptance = 0.01;      ///< one warning below this acceptance
  int64_t max_proposals = 100000000;  ///< flow draws before giving up with an error
  double max_seconds = 600.0;         ///< wall-clock limit before giving up; <= 0 disables
};

/// The sequential loop (paper Algorithm 1).
struct SequentialOptions {
  int64_t rounds = 10;
  int64_t simulations_per_round = 300;
  ConditionRule condition;
  TrainingOptions training;
  PosteriorSamplingOptions sampling;
  uint64_t seed = 1;
};

}  // namespace ivpost::inference
