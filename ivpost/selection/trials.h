// The paper's task-selection protocol over one parameter subset (issue 6):
// per trial, a belief centre c is drawn in unit space from N(centre_mean,
// centre_std^2) per dimension and clipped to [0, 1]; the true object u* is
// drawn from the belief N(c, width^2) truncated to [0, 1]; the selectors see
// only belief samples (the same law as u*), rescaled to the parameter ranges.
// This is our reading of the paper's "N(mu = 0.5, Sigma = 0.7, diagonal) in
// unit space, rescaled" (docs/selection.md); every number is configurable.
//
// Every policy is rolled out once on every true object, so each method's
// reward in a trial is a lookup: the selectors (log-prob, expected success),
// random, always policy i, and the oracle (the best policy on the true object,
// the upper bound).
//
// The oracle sees the true object; the selectors see only the belief. The
// optional belief_rollouts reference measures what is attainable from the
// belief alone: it rolls every policy out on `rollouts` fresh draws of the
// belief and picks the one with the higher mean reward. Because the true
// object is drawn from that same belief, this is a Monte Carlo estimate of
// the Bayes-optimal belief-level choice, the ceiling of any selector that,
// like the certificates, does not see the object (it costs trials x rollouts
// x policies simulations; the certificates cost none).
#pragma once

#include <cmath>
#include <cstdint>
#include <string>
#include <utility>
#include <vector>

#include "ivpost/inference/simulator.h"
#include "ivpost/selection/selection.h"

namespace ivpost::selection {

struct BeliefProtocol {
  double centre_mean = 0.5;  ///< unit space (the paper's mu)
  double centre_std = 0.7;   ///< the paper's Sigma, per dimension
  double width = 0.1;        ///< std of the belief around its centre, unit space
  int64_t samples = 1000;    ///< belief draws per selection
  int64_t rollouts =
      0;  ///< belief_rollouts reference: draws rolled out per policy and trial (0 = off)
};

struct MethodResult {
  std::string method;  ///< logprob, success, random, always_<policy>, belief_rollouts, oracle
  double mean = 0;     ///< mean reward over trials
  double se = 0;       ///< standard error of that mean
};

/// A selector against a baseline on the same trials: the mean of the per-trial
/// reward differences and its standard error. Pairing removes the trial-to-trial
/// variance the methods share (the same true objects, the same rollouts), so
/// this SE is the one to judge "beats the baseline" by.
struct Comparison {
  std::string method, baseline;
  double difference = 0, se = 0;
  double z() const { return se > 0 ? difference / se : (difference > 0 ? INFINITY : 0.0); }
};

struct TrialsResult {
  std::vector<MethodResult> methods;
  /// Each selector (logprob, success) against random, every always_<policy>
  /// and, when it ran, belief_rollouts; then belief_rollouts against random
  /// and every always_<policy>.
  std::vector<Comparison> comparisons;
  /// Per selector, then belief_rollouts when it ran: the share of the gap
  /// between the best fixed policy and the oracle that it closes, (selector -
  /// best always) / (oracle - best always); NaN when the oracle does no better
  /// than the best fixed policy.
  std::vector<std::pair<std::string, double>> gap_closed;
  /// The same share of the attainable gap, (selector - best always) /
  /// (belief_rollouts - best always); empty when belief_rollouts did not run,
  /// NaN when it does no better than the best fixed policy.
  std::vector<std::pair<std::string, double>> attainable_gap_closed;
  at::Tensor rewards;  ///< [trials, policies] float32: each policy on each true object
  at::Tensor truths;   ///< [trials, D] the true objects, simulator units
  std::vector<int64_t> chosen_logprob, chosen_success, chosen_rollouts;
  /// [trials, policies] float32: each certificate's estimate of P(success |
  /// belief) (the success criterion's score); NaN where it has no calibration.
  at::Tensor predicted_success;
  /// [trials, policies] float32: belief_rollouts' mean reward of each policy
  /// on its draws, an unbiased estimate of the same quantity; undefined when off.
  at::Tensor rollout_estimates;
  /// belief_rollouts judged on the first half of its draws only: when it is
  /// close to belief_rollouts, the reference has converged in the draw count.
  /// `method` is empty when the reference is off or has fewer than 2 draws.
  MethodResult rollouts_half;
  int64_t failed_rollouts = 0;  ///< NaN rewards, counted as 0
};

/// Runs `trials` trials. `candidates[i]` and `simulators[i]` are the same
/// policy; every certificate must have the parameters `names` with the same
/// box (std::invalid_argument otherwise). The expected-success selector runs
/// only when every certificate is calibrated (otherwise it is left out).
TrialsResult RunSelectionTrials(const std::vector<Candidate>& candidates,
                                const std::vector<inference::Simulator*>& simulators,
                                const std::vector<std::string>& names, int64_t trials,
                                const BeliefProtocol& protocol, uint64_t seed);

}  // namespace ivpost::selection
